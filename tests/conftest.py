"""Test set-up: import the packages from src/ (the colcon install serves the node processes)."""

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
for pkg in sorted((ROOT / "src").iterdir()):
    if (pkg / pkg.name / "__init__.py").exists():
        sys.path.insert(0, str(pkg))


import contextlib  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import threading  # noqa: E402

import pytest  # noqa: E402


def ems(*args, check=True, timeout=600):
    """The `ems` command in a subprocess (the installed nodes, this environment)."""
    proc = subprocess.run(
        [sys.executable, "-m", "ems_bringup.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", "")},
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"ems {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="session")
def small_model(tmp_path_factory):
    """A small real model (few trees) so the graph tests do not wait for the full training."""
    from ems_forecaster import store
    from ems_forecaster.model import NetLoadForecaster
    from ems_sim.dataset import EXOGENOUS_COLUMNS, load_phase

    data = load_phase("1")
    model = NetLoadForecaster(24, seed=0, n_estimators=20)
    model.fit(
        data.non_shiftable_load_kwh[:3000],
        data.solar_generation_kwh[:3000],
        data.exogenous[:3000],
        EXOGENOUS_COLUMNS,
        progress=False,
    )
    path = tmp_path_factory.mktemp("model") / f"small{store.SUFFIX}"
    store.save(model, path)
    return path


@contextlib.contextmanager
def spinning_node(name: str):
    """A node of this test process in its own rclpy context, spun in a thread (a rogue peer)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    context = rclpy.context.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stop = threading.Event()
    spinner = threading.Thread(
        target=lambda: [executor.spin_once(0.05) for _ in iter(stop.is_set, True)]
    )
    spinner.start()
    try:
        yield node
    finally:
        stop.set()
        spinner.join()
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()


@pytest.fixture
def ros_context():
    """An rclpy context of this test process in a DDS domain of its own
    (no graph of other tests)."""
    import rclpy

    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=200 + os.getpid() % 30)
    yield context
    context.try_shutdown()
