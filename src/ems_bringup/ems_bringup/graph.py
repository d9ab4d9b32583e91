"""The closed loop as a ROS 2 graph: each node its own process, started, watched and stopped here.

The processes are the installed executables (what ``ros2 run <pkg> <exe>`` starts), all given the
run's params file. ``ems`` itself joins the graph only to follow /clock for the progress bar.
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


class GraphError(RuntimeError):
    pass


def executable(package: str, name: str) -> str:
    from ament_index_python.packages import get_package_prefix

    path = pathlib.Path(get_package_prefix(package)) / "lib" / package / name
    if not path.exists():
        raise GraphError(f"{package}: executable {path} missing (run scripts/setup.sh)")
    return str(path)


def graph_env() -> dict:
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if "ROS_DOMAIN_ID" not in os.environ:
        env["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)  # keep concurrent runs apart
    env["PYTHONUNBUFFERED"] = "1"
    return env


def write_node_params(out: pathlib.Path, params: dict) -> pathlib.Path:
    path = out / "node_params.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {**params, "use_sim_time": True}}}, sort_keys=False))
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


def run_graph_processes(params_file: pathlib.Path, log_dir: pathlib.Path, hours: int, start: int,
                        progress: bool = True, env: dict | None = None, nodes=NODES,
                        wrap: dict[str, list[str]] | None = None) -> dict:
    """Start the nodes (default: all four), follow /clock, return when the community has finished.

    ``wrap`` maps a node name to a command prefix it is started under, e.g.
    ``{"community_node": ["ip", "netns", "exec", "host1"]}`` to run it in a network namespace.
    """
    env = env or graph_env()
    log_dir.mkdir(parents=True, exist_ok=True)
    procs, logs = {}, {}
    t0 = time.perf_counter()
    try:
        for package, name in nodes:
            logs[name] = open(log_dir / f"{name}.log", "w")
            procs[name] = subprocess.Popen(
                [*(wrap or {}).get(name, []), executable(package, name), "--ros-args", "--params-file",
                 str(params_file)],
                env=env, stdout=logs[name], stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        owner = nodes[-1][1]  # the clock owner (community or bag player): the run ends with it
        with _ClockFollower(env, total=hours, start=start, enabled=progress) as follower:
            while procs[owner].poll() is None:
                dead = [n for n, p in procs.items() if p.poll() is not None and n != owner]
                if dead:
                    raise GraphError(f"{dead[0]} exited with code {procs[dead[0]].returncode} "
                                     f"(see {log_dir / (dead[0] + '.log')})")
                follower.poll(0.2)
        code = procs[owner].returncode
        if code != 0:
            raise GraphError(f"{owner} exited with code {code} (see {log_dir / (owner + '.log')})")
        return {"wall_s": time.perf_counter() - t0}
    finally:
        _stop(procs)
        for f in logs.values():
            f.close()


class _ClockFollower:
    """A tqdm bar driven by /clock, in a small rclpy context of this process."""

    def __init__(self, env: dict, total: int, start: int, enabled: bool):
        self.env, self.total, self.start, self.enabled = env, total, start, enabled

    def __enter__(self):
        from tqdm import tqdm

        self.bar = tqdm(total=self.total, desc="ems graph", unit="h", disable=not self.enabled, file=sys.stderr)
        self.node = None
        if not self.enabled:
            return self
        os.environ.update({k: self.env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
        import rclpy
        from rosgraph_msgs.msg import Clock

        self.context = rclpy.context.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("ems_progress", context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.node.create_subscription(Clock, "/clock", self._on_clock, 10)
        return self

    def _on_clock(self, msg) -> None:
        hour = msg.clock.sec // 3600 - self.start
        self.bar.update(max(0, hour - self.bar.n))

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
