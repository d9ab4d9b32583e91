"""The community node: owns /clock, publishes observations, applies plans, records the bag.

Lock-step (docs/design.md section 4): at each re-plan hour it waits for the plan with that origin
(up to ``plan_timeout_s`` of wall time), then applies the plan book's energy, falling back to the
previous plan or 0 kWh and recording why. Every /ems topic and /clock goes to an MCAP bag, but the
announcement of the next observation's measured inputs (``lookahead``), which that observation
repeats.
``rate`` > 0 holds each hour to at least 1/rate s (to watch a run live); ``data_bag`` simulates a
recorded run's hours instead of a CityLearn phase (ems replay).
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock

from ems_core import settings
from ems_core.contract import (
    CLOCK,
    FORECAST,
    MEASURED_FIELDS,
    MEASUREMENT,
    METRICS,
    OBSERVATION,
    PLAN,
    float64_field,
    publisher,
    subscription,
)
from ems_core.node import run_clock_owner
from ems_core.schedule import ReplanSchedule
from ems_core.status import REJECTED_PLAN, Applied
from ems_msgs.msg import BatteryPlan, CommunityObservation
from ems_site.source import of_params

from .bag import BagRecorder, offered_qos_of
from .bag_data import battery_custom_data, last_observation, recorded_run
from .community import Community
from .lockstep import LockStep, MetricsDrain, pace
from .loop import ControlLoop

HOUR_NS = 3_600_000_000_000


def observation_msg(obs, stamp_ns: int) -> CommunityObservation:
    """The simulator's Observation as a CommunityObservation message stamped ``stamp_ns``."""
    m = CommunityObservation()
    m.stamp.sec, m.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.step = obs.step
    m.building_ids = list(obs.building_ids)
    for field in (
        *MEASURED_FIELDS,
        "efficiency",
        "price_per_kwh",
        "carbon_kg_per_kwh",
        "exogenous_values",
    ):
        setattr(m, field, float64_field(getattr(obs, field)))
    m.price_horizon = len(obs.price_per_kwh)
    m.previous_price_per_kwh = obs.previous_price_per_kwh
    m.previous_carbon_kg_per_kwh = obs.previous_carbon_kg_per_kwh
    m.exogenous_names = list(obs.exogenous_names)
    m.done = obs.done
    return m


def measurement_msg(step: int, building_ids, measured, exogenous_names, stamp_ns: int):
    """The announcement of observation ``step``'s measured inputs (``Community.measured``)."""
    m = CommunityObservation()
    m.stamp.sec, m.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.step = step
    m.building_ids = list(building_ids)
    load, solar, exogenous = measured
    m.non_shiftable_load_kwh = float64_field(load)
    m.solar_generation_kwh = float64_field(solar)
    m.exogenous_names = list(exogenous_names)
    m.exogenous_values = float64_field(exogenous)
    return m


class CommunityNode(Node, LockStep):
    """ROS node that runs the community hour by hour, owns the clock and records the bag."""

    def __init__(self, **node_options):
        super().__init__("community", **node_options)
        self.params = settings.declare(
            self,
            (
                *settings.DATA_KEYS,
                "start_step",
                "hours",
                "v_o",
                "horizon",
                "plan_timeout_s",
                "bag_split_mb",
                "lookahead",
            ),
        )
        p = self.declare_parameters(
            "",
            [  # this node's own: where to write, how to wait, what to resume
                ("bag_path", ""),
                ("timeseries_path", ""),
                ("expected_subscribers", 3),
                ("discovery_timeout_s", 30.0),
                ("metrics_drain_s", 60.0),
                ("bag_flush_s", 1.0),
                ("data_bag", ""),
                ("rate", 0.0),
                ("resume_bag", ""),
            ],
        )
        self.params.update({x.name: x.value for x in p})
        if self.params["data_bag"]:  # a replay: the recorded run's hours, simulated again
            run = recorded_run(self.params["data_bag"])
            data, start, hours = run.data, run.start_step, run.hours
        else:
            data = of_params(self.params)
            start, hours = int(self.params["start_step"]), int(self.params["hours"])
        schedule = ReplanSchedule.for_run(
            start, int(self.params["v_o"])
        )  # the run's, kept on resume
        soc = capacity = None
        self.resumed = bool(self.params["resume_bag"])
        if self.resumed:  # a restart: go on from the last hour the killed community recorded
            last = last_observation(self.params["resume_bag"])
            end = start + hours
            start, hours = int(last.step), end - int(last.step)
            soc, capacity = np.asarray(last.soc_kwh, float), np.asarray(last.capacity_kwh, float)
            self.get_logger().warning(f"resuming at hour {start} from {self.params['resume_bag']}")
        self.community = Community(
            data,
            start,
            hours,
            price_horizon=int(self.params["horizon"]),
            initial_soc_kwh=soc,
            initial_capacity_kwh=capacity,
        )
        self.loop = ControlLoop(
            self.community, schedule, float(self.params["plan_timeout_s"]), self.resumed
        )
        self.plan_replies: dict[int, str] = {}
        self.init_lockstep()
        self.metrics = MetricsDrain(self.cv)

        self.clock_pub = publisher(self, CLOCK.name)
        self.obs_pub = self.counted_publisher(OBSERVATION.name)
        self.measurement_pub = (
            self.counted_publisher(MEASUREMENT.name) if self.params["lookahead"] else None
        )
        custom = {
            f"ems.{k}": self.params[k]
            for k in ("site", "phase", "buildings", "v_o", "horizon", "data_bag")
        }
        custom.update(
            {
                "ems.start_step": start,
                "ems.hours": hours,
                "ems.batteries": battery_custom_data(data.batteries),
            }
        )
        self.recorder = (
            BagRecorder(
                self.params["bag_path"],
                split_bytes=int(float(self.params["bag_split_mb"]) * 1e6),
                flush_s=float(self.params["bag_flush_s"]),
                custom_data=custom,
                offered_qos=lambda topic: offered_qos_of(self, topic),
            )
            if self.params["bag_path"]
            else None
        )
        subscription(self, PLAN.name, self.on_plan, raw=True, latest=True)  # acts on the newest
        if self.recorder:  # records every one
            self.counted_subscription(PLAN.name, lambda raw: self.record(PLAN.name, raw))
            self.counted_subscription(FORECAST.name, lambda raw: self.record(FORECAST.name, raw))
            self.counted_subscription(METRICS.name, self.on_metrics)
        self.now_ns = self.community.start * HOUR_NS

    # -- callbacks (executor thread) ---------------------------------------------------------
    def record(self, topic: str, raw: bytes) -> None:
        """Write a message to the run's bag, if there is one and it is still open."""
        if self.recorder and not self.recorder.closed:
            try:
                self.recorder.write(topic, self.now_ns, raw)
            except ValueError:  # closed meanwhile: the run is over
                pass

    def on_plan(self, raw: bytes) -> None:
        """Hand a plan to the control loop and note its reply for the waiting hour."""
        msg = deserialize_message(raw, BatteryPlan)
        status = self.loop.take_plan(
            msg.origin_step,
            msg.commit_steps,
            msg.horizon,
            msg.status,
            msg.building_ids,
            msg.energy_kwh,
        )
        if status.startswith(REJECTED_PLAN):
            self.get_logger().error(f"plan {msg.origin_step}: {status}")
        with self.cv:
            self.plan_replies[msg.origin_step] = status
            self.cv.notify_all()

    def on_metrics(self, raw: bytes) -> None:
        """Record a metrics report and note its hour."""
        self.record("/ems/metrics", raw)
        self.metrics.heard(raw)

    # -- the lock-step loop (main thread) ------------------------------------------------------
    def publish_hour(self, step: int) -> None:
        """Publish /clock and the observation of hour ``step``, and record both; with
        ``lookahead``, announce the next observation's measured inputs (not recorded).
        """
        self.now_ns = step * HOUR_NS
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = divmod(self.now_ns, 1_000_000_000)
        self.clock_pub.publish(clock)
        obs = observation_msg(self.community.observation(step), self.now_ns)
        obs.plan_status = self.loop.status_of(step - 1)
        self.obs_pub.publish(obs)
        ahead = step + 1
        if self.measurement_pub and ahead < self.community.end:  # the last one is not forecast
            self.measurement_pub.publish(
                measurement_msg(
                    ahead,
                    obs.building_ids,
                    self.community.measured(ahead),
                    obs.exogenous_names,
                    ahead * HOUR_NS,
                )
            )
        if self.recorder:
            self.recorder.write("/clock", self.now_ns, serialize_message(clock))
            self.recorder.write("/ems/observation", self.now_ns, serialize_message(obs))

    def wait_for_graph(self) -> None:
        """Wait for the expected observation subscribers; warn if fewer turn up in time."""
        want = int(self.params["expected_subscribers"])
        got = self.wait_for_subscribers(
            OBSERVATION.name, want, float(self.params["discovery_timeout_s"])
        )
        if got < want:
            self.get_logger().warning(f"starting with {got} of {want} observation subscribers")
        if self.measurement_pub:  # an announcement sent before its reader matched is lost
            wait = min(float(self.params["discovery_timeout_s"]), 5.0)
            self.wait_for(
                lambda: self.matched.get(MEASUREMENT.name, 0)
                >= self.count_subscribers(MEASUREMENT.relative),
                wait,
            )
        if self.recorder:  # the bag hears every publisher from the first hour on
            recorded = (PLAN.name, FORECAST.name, METRICS.name)
            # bounded: a publisher whose QoS cannot match would otherwise hold the start
            wait = min(float(self.params["discovery_timeout_s"]), 5.0)
            short = self.wait_for_publishers(recorded, wait)
            if short:
                self.get_logger().warning(f"recording before all publishers matched: {short}")

    def run(self) -> None:
        """The lock-step loop: each hour publish, wait for the plan if due, apply."""
        com = self.community
        self.wait_for_graph()
        timeout, rate = float(self.params["plan_timeout_s"]), float(self.params["rate"])
        for step in range(com.start, com.end):
            if self.stop_requested:
                break
            started = time.monotonic()
            reply = None
            if step > com.start:
                self.publish_hour(step)
                if self.loop.awaits(step, False):
                    self.wait_for(
                        lambda: not self.loop.awaits(step, step in self.plan_replies), timeout
                    )
                if self.loop.needs_plan(step):
                    with self.cv:
                        reply = self.plan_replies.pop(step, None)
                        for old in [k for k in self.plan_replies if k < step]:
                            del self.plan_replies[old]
            why = self.loop.apply(step, reply)
            if step > com.start and why != Applied.PLAN.text():
                self.get_logger().warning(f"hour {step}: {why}")
            pace(started, rate)
        if com.finished:
            self.publish_hour(com.end)
            self.metrics.wait(
                com.end,
                float(self.params["metrics_drain_s"]) if self.recorder else 0.0,
                lambda: self.stop_requested,
            )

    def finish(self) -> None:
        """Close the bag and write the timeseries CSV, if asked for."""
        if self.recorder:
            self.recorder.close()
        path = self.params["timeseries_path"]
        if path:
            ts = self.community.timeseries()
            ts["plan_status"] = np.repeat(
                np.array(self.loop.applied_statuses()), self.community.n_buildings
            )
            ts.to_csv(path, index=False, float_format="%.17g")


def main(args=None):
    """Entry point: run the community node as the clock owner."""
    run_clock_owner(CommunityNode, args)


if __name__ == "__main__":
    main()
