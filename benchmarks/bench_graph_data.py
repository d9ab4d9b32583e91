"""What a graph run's data weighs and when it arrives: bag size, memory, and message timing.

    source scripts/env.sh
    python benchmarks/bench_graph_data.py --set district=100 --set forecast=scenarios \
        --set hours=48 --out /tmp/graph_data
    python benchmarks/bench_graph_data.py --set district=1000 --set forecast=scenarios \
        --set hours=3 --out /tmp/graph_data_1000

Runs ``ems run --mode graph`` (the real nodes, in a namespace of its own) and, beside it, a probe
node in this process (the run's ``--extra-readers``: its first hour waits for the probe). The
probe subscribes to the observation, forecast and plan topics with the contract's QoS and notes
when each message arrives (wall clock) and how many bytes it has. A thread samples the resident
memory of the run's process tree every 0.5 s.

Prints, per topic: messages, MB per message, and for each step k the delay from observation k to
the forecast and the plan of origin k, as the probe sees them, and how many came within the
site's control step (the wall time a real site allows). With the lookahead (the default) forecast
k is made from the announcement the community publishes right after observation k - 1, so its
delay can be negative: it came before observation k. The community's own record says whether
each plan came in time for its hour: the hours its timeseries marks as a fallback
(``ems_core.status``) are the ones a plan missed. (The probe's order of two writers' messages is
not the community's, so "before observation k + 1" is not judged at the probe; and a writer can
see the probe matched before the probe sees the writer, so the probe may miss the very first
message.) Then the
bag's MB per controlled step (the first, uncontrolled hour has no forecast: it leans high) and
that times 8,760 (a year, extrapolated), and the peak memory:
the largest sum over the tree (shared pages counted once per process, so an upper bound) and the
largest single process. --json keeps every number with the arguments.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import threading
import time

import numpy as np

NAMESPACE = "/graph_data"


def tree_rss_mb(root: int) -> tuple[float, float, int]:
    """(sum, largest, count) of the resident MB of ``root`` and its descendants."""
    pids, stack = [], [root]
    while stack:
        pid = stack.pop()
        pids.append(pid)
        try:
            with open(f"/proc/{pid}/task/{pid}/children") as f:
                stack += [int(c) for c in f.read().split()]
        except OSError:
            pass
    sizes = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        sizes.append(int(line.split()[1]) / 1024)
        except OSError:
            pass
    return sum(sizes), max(sizes, default=0.0), len(sizes)


class MemorySampler(threading.Thread):
    """Peak memory of a process tree, sampled until stopped."""

    def __init__(self, pid: int, period_s: float = 0.5):
        super().__init__(daemon=True)
        self.pid, self.period_s = pid, period_s
        self.peak_sum = self.peak_one = 0.0
        self.peak_processes = 0
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.period_s):
            total, one, n = tree_rss_mb(self.pid)
            if total > self.peak_sum:
                self.peak_sum, self.peak_processes = total, n
            self.peak_one = max(self.peak_one, one)


class Probe:
    """A node that notes (step, wall ns, bytes) of every observation, forecast and plan."""

    def __init__(self, env: dict):
        os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
        import rclpy
        from rclpy.event_handler import SubscriptionEventCallbacks
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.serialization import deserialize_message

        from ems_core.contract import FORECAST, OBSERVATION, PLAN, subscription, topic

        self.context = rclpy.context.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(
            "graph_data_probe", namespace=NAMESPACE, context=self.context
        )
        self.arrivals = {name: [] for name in (OBSERVATION.name, FORECAST.name, PLAN.name)}
        step_field = {
            OBSERVATION.name: "step",
            FORECAST.name: "origin_step",
            PLAN.name: "origin_step",
        }

        def note(name):
            cls = topic(name).msg_class()

            def callback(raw: bytes) -> None:
                t = time.time_ns()
                msg = deserialize_message(raw, cls)
                if name == OBSERVATION.name and msg.done:
                    return
                self.arrivals[name].append((int(getattr(msg, step_field[name])), t, len(raw)))

            return callback

        # The run's first hour waits for this probe as an observation reader. A 4-hour run can be
        # over in a tenth of a second, so the probe reads observations only once its forecast and
        # plan readers have matched their writers: before, it could hear no forecast or plan.
        waiting = {FORECAST.name, PLAN.name}

        def matched(name):
            def callback(status) -> None:
                if status.current_count >= 1 and name in waiting:
                    waiting.discard(name)
                    if not waiting:
                        subscription(self.node, OBSERVATION.name, note(OBSERVATION.name), raw=True)

            return callback

        for name in waiting.copy():
            events = SubscriptionEventCallbacks(matched=matched(name))
            subscription(self.node, name, note(name), raw=True, event_callbacks=events)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def timing(arrivals: dict, step_s: float) -> dict:
    """Per topic: count, MB per message, the delay (s) from its observation, and how many came
    within ``step_s``."""
    from ems_core.contract import OBSERVATION

    obs = {}
    for step, t, _ in arrivals[OBSERVATION.name]:
        obs.setdefault(step, t)
    steps = sorted(obs)
    out = {}
    for name, rows in arrivals.items():
        sizes = [b for _, _, b in rows]
        row = dict(count=len(rows), mb_per_msg=float(np.mean(sizes)) / 1e6 if sizes else 0.0)
        if name != OBSERVATION.name:
            delays = [(t - obs[step]) / 1e9 for step, t, _ in rows if step in obs]
            row.update(
                delay_median_s=float(np.median(delays)) if delays else float("nan"),
                delay_max_s=float(np.max(delays)) if delays else float("nan"),
                within_step=int(sum(d < step_s for d in delays)),
                matched=len(delays),
            )
        out[name] = row
    gaps = np.diff([obs[s] for s in steps]) / 1e9 if len(steps) > 1 else np.array([])
    out["wall_s_per_step"] = float(np.median(gaps)) if gaps.size else float("nan")
    return out


def community_record(timeseries: pathlib.Path) -> dict:
    """The run's control step (minutes; its timeseries' ``step_minutes``, else 60) and how many
    of its hours acted on a plan, on a fallback, or were the uncontrolled first hour."""
    import pandas as pd

    from ems_core.status import Applied, is_fallback_text

    ts = pd.read_csv(timeseries)
    status = ts.groupby("step")["plan_status"].first().astype(str)
    minutes = float(ts["step_minutes"].iloc[0]) if "step_minutes" in ts else 60.0
    return dict(
        step_minutes=minutes,
        steps=int(len(status)),
        on_plan=int((status == Applied.PLAN.value).sum()),
        fallback=int(status.map(is_fallback_text).sum()),
    )


def bag_mb(out: pathlib.Path) -> float:
    return sum(f.stat().st_size for f in out.rglob("*.mcap")) / 1e6


def report(summary: dict) -> str:
    """The printed table of a summary (module docstring)."""
    t, per_step = summary["timing"], summary["bag_mb_per_step"]
    out = [
        f"{summary['steps']} steps in {summary['wall_s']:.0f} s "
        f"({t['wall_s_per_step']:.1f} s per step; the site's step is {summary['step_s']:.0f} s)",
        f"{'topic':<18} {'msgs':>5} {'MB/msg':>8} {'median s':>9} {'max s':>7} "
        f"{'within step':>12}",
    ]
    for name, row in t.items():
        if not isinstance(row, dict):
            continue
        line = f"{name:<18} {row['count']:>5} {row['mb_per_msg']:>8.3f}"
        if "matched" in row:
            n = row["matched"]
            line += (
                f" {row['delay_median_s']:>9.2f} {row['delay_max_s']:>7.2f}"
                f" {row['within_step']:>6}/{n:<5}"
            )
        out.append(line)
    c = summary["community"]
    out.append(
        f"the community acted on its plan in {c['on_plan']} of {c['steps']} hours "
        f"({c['fallback']} fallback hours; the rest uncontrolled first hours)"
    )
    out.append(
        f"bag {summary['bag_mb']:.1f} MB, {per_step:.2f} MB per step, "
        f"{per_step * 8760 / 1e3:.2f} GB per 8,760 steps (extrapolated)"
    )
    out.append(
        f"peak memory: {summary['peak_tree_rss_mb']:.0f} MB summed over "
        f"{summary['peak_tree_processes']} processes (an upper bound), "
        f"{summary['peak_process_rss_mb']:.0f} MB the largest one"
    )
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=pathlib.Path, required=True, help="the run's output folder")
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE for ems run")
    p.add_argument("--json", type=pathlib.Path, help="write every number here")
    args = p.parse_args(argv)

    from ems_bringup.graph import graph_env

    env = graph_env()
    probe = Probe(env)
    cmd = [sys.executable, "-m", "ems_bringup.cli", "run", "--mode", "graph", "--quiet"]
    cmd += ["--namespace", NAMESPACE, "--out", str(args.out), "--extra-readers", "1"]
    for s in args.set:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env)
    sampler = MemorySampler(proc.pid)
    sampler.start()
    code = proc.wait()
    wall = time.perf_counter() - t0
    sampler.stopped.set()
    time.sleep(0.5)  # the last messages' callbacks
    probe.close()
    if code != 0:
        print(f"bench_graph_data: ems run exited {code}", file=sys.stderr)
        return code

    record = community_record(args.out / "timeseries.csv")
    step_s = 60.0 * record["step_minutes"]
    t = timing(probe.arrivals, step_s)
    controlled = record["on_plan"] + record["fallback"]  # the community's count, not the probe's
    mb = bag_mb(args.out)
    summary = dict(
        args=vars(args) | {"out": str(args.out), "json": str(args.json) if args.json else None},
        wall_s=wall,
        steps=controlled,
        step_s=step_s,
        timing=t,
        community=record,
        bag_mb=mb,
        bag_mb_per_step=mb / max(controlled, 1),
        peak_tree_rss_mb=sampler.peak_sum,
        peak_tree_processes=sampler.peak_processes,
        peak_process_rss_mb=sampler.peak_one,
    )
    print(report(summary))
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
