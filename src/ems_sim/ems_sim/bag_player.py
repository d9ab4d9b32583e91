"""The bag player node: republishes a bag's topics into a live graph on sim time, lock-stepped.

Hour by hour it publishes the bag's /clock and the chosen topics (default: the observations),
exactly as recorded, and waits for the nodes it feeds before the next hour: ``wait_for`` =
``forecast`` waits until a forecast covers the hour (a forecaster), ``plan`` until the plan of
each hour the recorded run re-planned (an optimiser). ``rate`` > 0 paces it at that many
simulated hours per wall second at most (0: full speed). It records what it publishes and what
the live nodes answer to ``bag_path``.
"""

from __future__ import annotations

import time

from rclpy.node import Node
from rclpy.serialization import deserialize_message

from ems_core.contract import CLOCK, FORECAST, METRICS, PLAN, SIM_TOPICS, publisher, subscription
from ems_core.node import run_clock_owner
from ems_msgs.msg import BatteryPlan, CommunityObservation, ScenarioForecast

from .bag import BagRecorder, bag_custom_data, read_bag
from .lockstep import LockStep, MetricsDrain, pace

HOUR_NS = 3_600_000_000_000
WAIT_FOR = ("forecast", "plan", "none")


class BagPlayerNode(Node, LockStep):
    """ROS node that replays a bag hour by hour, waiting for the live nodes it feeds."""

    def __init__(self):
        super().__init__("bag_player")
        p = self.declare_parameters(
            "",
            [
                ("bag", ""),
                ("topics", "/ems/observation"),
                ("wait_for", "forecast"),
                ("timeout_s", 30.0),
                ("rate", 0.0),
                ("bag_path", ""),
                ("expected_subscribers", 1),
                ("discovery_timeout_s", 30.0),
                ("metrics_drain_s", 30.0),
            ],
        )
        self.params = {x.name: x.value for x in p}
        topics = [t.strip() for t in str(self.params["topics"]).split(",") if t.strip()]
        unknown = [t for t in topics if t not in SIM_TOPICS or t == CLOCK.name]
        if unknown:
            raise ValueError(
                f"topics: cannot replay {unknown}; choose from {', '.join(SIM_TOPICS[1:])}"
            )
        if self.params["wait_for"] not in WAIT_FOR:
            raise ValueError(
                f"wait_for: expected one of {WAIT_FOR}, got {self.params['wait_for']!r}"
            )
        bag = str(self.params["bag"])
        self.hours = self._read(bag, topics)
        self.replan_steps = {
            int(deserialize_message(m.data, BatteryPlan).origin_step)
            for m in read_bag(bag, ["/ems/plan"])
        }
        self.init_lockstep()
        self.pubs = {t: self.counted_publisher(t) for t in topics}
        self.clock_pub = publisher(self, CLOCK.name)
        self.recorder = (
            BagRecorder(
                self.params["bag_path"],
                SIM_TOPICS,
                custom_data={**bag_custom_data(bag), "ems.replayed_from": bag},
            )
            if self.params["bag_path"]
            else None
        )
        self.covered_until = -1  # next_origin_step of the newest forecast heard
        self.plans_heard: set[int] = set()
        self.metrics = MetricsDrain(self.cv)
        self.now_ns = 0
        listen = {
            FORECAST.name: self.on_forecast,
            PLAN.name: self.on_plan,
            METRICS.name: self.on_metrics,
        }
        for topic, callback in listen.items():
            if topic not in topics:
                subscription(self, topic, callback, raw=True)

    @staticmethod
    def _read(bag: str, topics: list[str]) -> list[tuple[int, list]]:
        """[(hour, [(topic, cdr), ...])] in recorded order; the clock of each hour first."""
        by_hour: dict[int, list] = {}
        for m in read_bag(bag, ["/clock", *topics]):
            by_hour.setdefault(m.log_time_ns // HOUR_NS, []).append((m.topic, m.data))
        if not by_hour:
            raise ValueError(f"bag: {bag} has none of {topics}")
        return sorted(by_hour.items())

    def record(self, topic: str, raw: bytes) -> None:
        """Write a message to the replay's own bag, if there is one and it is still open."""
        if self.recorder and not self.recorder.closed:
            try:
                self.recorder.write(topic, self.now_ns, raw)
            except ValueError:
                pass

    def on_forecast(self, raw: bytes) -> None:
        """Record a live forecast and note the hours it covers."""
        self.record("/ems/forecast", raw)
        msg = deserialize_message(raw, ScenarioForecast)
        with self.cv:
            self.covered_until = max(self.covered_until, int(msg.next_origin_step))
            self.cv.notify_all()

    def on_plan(self, raw: bytes) -> None:
        """Record a live plan and note the hour it plans."""
        self.record("/ems/plan", raw)
        with self.cv:
            self.plans_heard.add(int(deserialize_message(raw, BatteryPlan).origin_step))
            self.cv.notify_all()

    def on_metrics(self, raw: bytes) -> None:
        """Record a live metrics report and note its hour."""
        self.record("/ems/metrics", raw)
        self.metrics.heard(raw)

    def run(self) -> None:
        """Publish the bag hour by hour, then wait for the metrics of the last hour."""
        want = int(self.params["expected_subscribers"])
        self.wait_for_subscribers(
            next(iter(self.pubs)), want, float(self.params["discovery_timeout_s"])
        )
        timeout, rate = float(self.params["timeout_s"]), float(self.params["rate"])
        last_step = None
        for hour, messages in self.hours:
            if self.stop_requested:
                break
            t0 = time.monotonic()
            self.now_ns = hour * HOUR_NS
            step = None
            for topic, raw in messages:
                (self.clock_pub if topic == "/clock" else self.pubs[topic]).publish(
                    raw
                )  # CDR as recorded
                if topic == "/ems/observation":
                    obs = deserialize_message(raw, CommunityObservation)
                    step = None if obs.done else int(obs.step)
                    last_step = int(obs.step)
                self.record(topic, raw)
            if step is not None:
                ok = True
                if self.params["wait_for"] == "forecast":
                    ok = self.wait_for(lambda: self.covered_until > step, timeout)
                elif self.params["wait_for"] == "plan" and step in self.replan_steps:
                    ok = self.wait_for(lambda: step in self.plans_heard, timeout)
                if not ok:
                    self.get_logger().warning(
                        f"hour {step}: no {self.params['wait_for']} within {timeout} s"
                    )
            pace(t0, rate)
        if last_step is not None and self.recorder:
            self.metrics.wait(
                last_step, float(self.params["metrics_drain_s"]), lambda: self.stop_requested
            )

    def finish(self) -> None:
        """Close the replay's bag, if there is one."""
        if self.recorder:
            self.recorder.close()


def main(args=None):
    """Entry point: run the bag player as the clock owner."""
    run_clock_owner(BagPlayerNode, args)


if __name__ == "__main__":
    main()
