"""The closed loop as a ROS 2 graph: each node its own process, started, watched and stopped here.

The processes are the installed executables (what ``ros2 run <pkg> <exe>`` starts), all given the
run's params file, in the run's namespace (``/`` or e.g. ``/site_a``: the nodes' topic names are
relative, and ``/clock`` is remapped into the namespace, so several sites share one DDS domain).
``ems`` itself joins the graph only to follow the clock for the progress bar.
"""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import time

import yaml

NODES = (  # package, executable; the clock owner (community) last, so it finds its subscribers
    ("ems_forecaster", "forecaster_node"),
    ("ems_optimizer", "optimizer_node"),
    ("ems_metrics", "metrics_node"),
    ("ems_sim", "community_node"),
)


def observation_readers(nodes) -> int:
    """How many observation readers the clock owner (the last node) waits for before its first
    hour: every other node of the graph reads the observation (the live view too).
    """
    return len(nodes) - 1


class GraphError(RuntimeError):
    """The node graph cannot start or a node failed; the message says which and why."""


def executable(package: str, name: str) -> str:
    """The path of a package's installed executable; GraphError if it is missing."""
    from ament_index_python.packages import get_package_prefix

    path = pathlib.Path(get_package_prefix(package)) / "lib" / package / name
    if not path.exists():
        raise GraphError(f"{package}: executable {path} missing (run scripts/setup.sh)")
    return str(path)


def graph_env() -> dict:
    """The node processes' environment: localhost discovery, Fast DDS, unbuffered output, and a
    DDS domain of the run's own unless one is set.
    """
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if "ROS_DOMAIN_ID" not in os.environ:
        env["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)  # keep concurrent runs apart
    env["PYTHONUNBUFFERED"] = "1"
    return env


def namespace_args(namespace: str) -> list[str]:
    """The ``--ros-args`` that put a node in ``namespace`` with its sim clock there too."""
    ns = "/" + namespace.strip("/")
    if (
        not all(part.isidentifier() for part in ns.strip("/").split("/") if part)
        or "//" in namespace
    ):
        raise GraphError(f"namespace: {namespace!r} is not a ROS namespace (e.g. /site_a)")
    return ["-r", f"__ns:={ns}", "-r", "/clock:=clock"]


def write_node_params(out: pathlib.Path, params: dict) -> pathlib.Path:
    """Write the nodes' params file (the run's params, on sim time) into ``out``; its path."""
    path = out / "node_params.yaml"
    path.write_text(
        yaml.safe_dump(
            {"/**": {"ros__parameters": {**params, "use_sim_time": True}}}, sort_keys=False
        )
    )
    return path


def _stop(procs: dict, timeout_s: float = 10.0) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for p in procs.values():
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_graph_processes(
    params_file: pathlib.Path,
    log_dir: pathlib.Path,
    hours: int,
    start: int,
    progress: bool = True,
    env: dict | None = None,
    nodes=NODES,
    wrap: dict[str, list[str]] | None = None,
    max_restarts: int = 3,
    resume_owner=None,
    namespace: str = "/",
) -> dict:
    """Start the nodes (default: all four), follow /clock, return when the clock owner (the last
    node) has finished.

    Supervision: a node other than the clock owner that exits is started again (its log goes on
    in the same file), up to ``max_restarts`` times per node; the restarts are returned with the
    sim hour they happened at. A transient-local forecast and plan let the new process pick up.
    The clock owner is restarted only if ``resume_owner(n)`` (n: its restarts so far) gives the
    extra ``--ros-args`` to resume it with (e.g. the bag to resume from); None ends the run.
    ``wrap`` maps a node name to a command prefix it is started under, e.g.
    ``{"community_node": ["ip", "netns", "exec", "host1"]}`` to run it in a network namespace.
    ``namespace``: the ROS namespace every node runs in.
    """
    ros_args = namespace_args(namespace)
    env = env or graph_env()
    log_dir.mkdir(parents=True, exist_ok=True)
    procs, logs, restarts = {}, {}, []
    t0 = time.perf_counter()

    def launch(package: str, name: str, extra: tuple = ()) -> None:
        procs[name] = subprocess.Popen(
            [
                *(wrap or {}).get(name, []),
                executable(package, name),
                "--ros-args",
                *ros_args,
                "--params-file",
                str(params_file),
                *extra,
            ],
            env=env,
            stdout=logs[name],
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )

    def restarted(package: str, name: str, code: int, extra: tuple = ()) -> None:
        restarts.append(
            {
                "node": name,
                "exit_code": code,
                "hour": follower.hour,
                "wall_s": round(time.perf_counter() - t0, 2),
            }
        )
        print(
            f"ems: {name} exited with code {code} at hour {follower.hour}: restarting it",
            file=sys.stderr,
        )
        logs[name].write(f"\n--- ems: exited with code {code}, restarted ---\n")
        logs[name].flush()
        launch(package, name, extra)

    try:
        for package, name in nodes:
            logs[name] = open(log_dir / f"{name}.log", "w")
            launch(package, name)
        owner_package, owner = nodes[
            -1
        ]  # the clock owner (community or bag player): the run ends with it
        with _ClockFollower(
            env, total=hours, start=start, enabled=True, show=progress, namespace=namespace
        ) as follower:
            while True:
                code = procs[owner].poll()
                if code is not None:
                    n = sum(r["node"] == owner for r in restarts)
                    extra = (
                        resume_owner(n)
                        if code != 0 and resume_owner and n < max_restarts
                        else None
                    )
                    if extra is None:
                        break
                    restarted(owner_package, owner, code, tuple(extra))
                for package, name in nodes[:-1]:
                    code = procs[name].poll()
                    if code is None:
                        continue
                    if sum(r["node"] == name for r in restarts) >= max_restarts:
                        raise GraphError(
                            f"{name} exited with code {code} {max_restarts + 1} times "
                            f"(see {log_dir / (name + '.log')})"
                        )
                    restarted(package, name, code)
                follower.poll(0.2)
        code = procs[owner].returncode
        if code != 0:
            raise GraphError(f"{owner} exited with code {code} (see {log_dir / (owner + '.log')})")
        return {"wall_s": time.perf_counter() - t0, "restarts": restarts}
    finally:
        _stop(procs)
        for f in logs.values():
            f.close()


class _ClockFollower:
    """Follows /clock in a small rclpy context of this process: the sim hour (for the supervisor's
    record) and, when ``show``, a tqdm bar.
    """

    def __init__(
        self,
        env: dict,
        total: int,
        start: int,
        enabled: bool,
        show: bool = True,
        namespace: str = "/",
    ):
        self.env, self.total, self.start, self.enabled = env, total, start, enabled
        self.namespace = "/" + namespace.strip("/")
        self.show = show
        self.hour = None  # the newest sim hour seen on /clock

    def __enter__(self):
        from tqdm import tqdm

        self.bar = tqdm(
            total=self.total, desc="ems graph", unit="h", disable=not self.show, file=sys.stderr
        )
        self.node = None
        if not self.enabled:
            return self
        os.environ.update(
            {k: self.env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
        )
        import rclpy
        from rosgraph_msgs.msg import Clock

        self.context = rclpy.context.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(
            "ems_progress", namespace=self.namespace, context=self.context
        )
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.node.create_subscription(Clock, "clock", self._on_clock, 10)
        return self

    def _on_clock(self, msg) -> None:
        self.hour = msg.clock.sec // 3600
        self.bar.update(max(0, self.hour - self.start - self.bar.n))

    def poll(self, timeout_s: float) -> None:
        if self.node is None:
            time.sleep(timeout_s)
        else:
            self.executor.spin_once(timeout_sec=timeout_s)

    def __exit__(self, *exc):
        self.bar.update(self.total - self.bar.n if exc[0] is None else 0)
        self.bar.close()
        if self.node is not None:
            self.executor.shutdown()
            self.node.destroy_node()
            self.context.try_shutdown()
        return False
