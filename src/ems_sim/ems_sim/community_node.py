"""The community node: owns /clock, publishes observations, applies plans, records the bag.

Lock-step (DESIGN.md section 4): at each re-plan hour it waits for the plan with that origin (up to
``plan_timeout_s`` of wall time), then applies the plan book's energy, falling back to the previous
plan or 0 kWh and recording why. Every /ems topic and /clock goes to an MCAP bag. ``rate`` > 0
holds each hour to at least 1/rate s (to watch a run live); ``data_bag`` simulates a recorded
run's hours instead of a CityLearn phase (ems replay).
"""
from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock

from ems_msgs.msg import BatteryPlan, CommunityObservation, MetricsReport, ScenarioForecast

from .bag import BagRecorder
from .bag_data import battery_custom_data, last_observation, recorded_run
from .community import Community
from .dataset import load_phase
from .lockstep import LockStep, pace, run_clock_owner
from .plan_book import Plan, PlanBook
from .topics import LATCHED, STREAM


HOUR_NS = 3_600_000_000_000


def observation_msg(obs, stamp_ns: int) -> CommunityObservation:
    m = CommunityObservation()
    m.stamp.sec, m.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.step = obs.step
    m.building_ids = list(obs.building_ids)
    for field in ("non_shiftable_load_kwh", "solar_generation_kwh", "battery_energy_kwh", "net_consumption_kwh",
                  "soc_kwh", "capacity_kwh", "nominal_power_kw", "efficiency", "price_per_kwh",
                  "carbon_kg_per_kwh", "exogenous_values"):
        setattr(m, field, getattr(obs, field).astype(float).tolist())
    m.price_horizon = len(obs.price_per_kwh)
    m.previous_price_per_kwh = obs.previous_price_per_kwh
    m.previous_carbon_kg_per_kwh = obs.previous_carbon_kg_per_kwh
    m.exogenous_names = list(obs.exogenous_names)
    m.done = obs.done
    return m


class CommunityNode(Node, LockStep):
    def __init__(self):
        super().__init__("community")
        p = self.declare_parameters("", [
            ("phase", "3"), ("buildings", ""), ("start_step", 0), ("hours", 8760), ("v_o", 1),
            ("horizon", 24), ("plan_timeout_s", 30.0), ("bag_path", ""), ("timeseries_path", ""),
            ("expected_subscribers", 3), ("discovery_timeout_s", 30.0), ("metrics_drain_s", 60.0),
            ("bag_split_mb", 0.0), ("bag_flush_s", 1.0), ("data_bag", ""), ("rate", 0.0), ("resume_bag", ""),
        ])
        self.params = {x.name: x.value for x in p}
        if self.params["data_bag"]:  # a replay: the recorded run's hours, simulated again
            run = recorded_run(self.params["data_bag"])
            data, start, hours = run.data, run.start_step, run.hours
        else:
            buildings = [b for b in str(self.params["buildings"]).split(",") if b.strip()] or None
            data = load_phase(str(self.params["phase"]), buildings)
            start, hours = int(self.params["start_step"]), int(self.params["hours"])
        soc = capacity = None
        self.resumed = bool(self.params["resume_bag"])
        if self.resumed:  # a restart: go on from the last hour the killed community recorded
            last = last_observation(self.params["resume_bag"])
            end = start + hours
            start, hours = int(last.step), end - int(last.step)
            soc, capacity = np.asarray(last.soc_kwh, float), np.asarray(last.capacity_kwh, float)
            self.get_logger().warning(f"resuming at hour {start} from {self.params['resume_bag']}")
        self.community = Community(data, start, hours, price_horizon=int(self.params["horizon"]),
                                   initial_soc_kwh=soc, initial_capacity_kwh=capacity)
        self.v_o = int(self.params["v_o"])
        if self.v_o < 1:
            raise ValueError(f"v_o: must be >= 1, got {self.v_o}")
        self.book = PlanBook(self.community.n_buildings)
        self.status = [""] * self.community.hours
        self.plan_replies: dict[int, str] = {}
        self.last_metrics_step = -1
        self.init_lockstep()

        self.clock_pub = self.create_publisher(Clock, "/clock", QoSProfile(depth=10))
        self.obs_pub = self.create_publisher(CommunityObservation, "/ems/observation", STREAM)
        custom = {f"ems.{k}": self.params[k] for k in ("phase", "buildings", "v_o", "horizon", "data_bag")}
        custom.update({"ems.start_step": start, "ems.hours": hours, "ems.batteries": battery_custom_data(data.batteries)})
        self.recorder = BagRecorder(self.params["bag_path"], split_bytes=int(float(self.params["bag_split_mb"]) * 1e6),
                                    flush_s=float(self.params["bag_flush_s"]), custom_data=custom) \
            if self.params["bag_path"] else None
        self.create_subscription(BatteryPlan, "/ems/plan", self.on_plan, LATCHED, raw=True)
        if self.recorder:
            self.create_subscription(ScenarioForecast, "/ems/forecast",
                                     lambda raw: self.record("/ems/forecast", raw), LATCHED, raw=True)
            self.create_subscription(MetricsReport, "/ems/metrics", self.on_metrics, STREAM, raw=True)
        self.now_ns = self.community.start * HOUR_NS

    # -- callbacks (executor thread) ---------------------------------------------------------
    def record(self, topic: str, raw: bytes) -> None:
        if self.recorder and not self.recorder.closed:
            try:
                self.recorder.write(topic, self.now_ns, raw)
            except ValueError:  # closed meanwhile: the run is over
                pass

    def on_plan(self, raw: bytes) -> None:
        self.record("/ems/plan", raw)
        msg = deserialize_message(raw, BatteryPlan)
        n = self.community.n_buildings
        status = msg.status
        if status == "optimal":
            try:
                if list(msg.building_ids) != list(self.community.data.building_ids):
                    raise ValueError(f"building_ids: {list(msg.building_ids)} are not the community's")
                energy = np.asarray(msg.energy_kwh, float)
                if energy.size != n * msg.horizon:
                    raise ValueError(f"energy_kwh: expected {n}*{msg.horizon} values, got {energy.size}")
                self.book.add(Plan(msg.origin_step, msg.commit_steps, energy.reshape(n, msg.horizon)))
            except ValueError as exc:
                status = f"rejected plan: {exc}"
                self.get_logger().error(f"plan {msg.origin_step}: {status}")
        with self.cv:
            self.plan_replies[msg.origin_step] = status
            self.cv.notify_all()

    def on_metrics(self, raw: bytes) -> None:
        self.record("/ems/metrics", raw)
        with self.cv:
            self.last_metrics_step = deserialize_message(raw, MetricsReport).step
            self.cv.notify_all()

    # -- the lock-step loop (main thread) ------------------------------------------------------
    def publish_hour(self, step: int) -> None:
        self.now_ns = step * HOUR_NS
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = divmod(self.now_ns, 1_000_000_000)
        self.clock_pub.publish(clock)
        obs = observation_msg(self.community.observation(step), self.now_ns)
        obs.plan_status = self.status[step - 1 - self.community.start]
        self.obs_pub.publish(obs)
        if self.recorder:
            self.recorder.write("/clock", self.now_ns, serialize_message(clock))
            self.recorder.write("/ems/observation", self.now_ns, serialize_message(obs))

    def wait_for_graph(self) -> None:
        want = int(self.params["expected_subscribers"])
        deadline = time.monotonic() + float(self.params["discovery_timeout_s"])
        while self.obs_pub.get_subscription_count() < want and time.monotonic() < deadline and not self.stop_requested:
            time.sleep(0.05)
        got = self.obs_pub.get_subscription_count()
        if got < want:
            self.get_logger().warning(f"starting with {got} of {want} observation subscribers")

    def run(self) -> None:
        com = self.community
        self.wait_for_graph()
        timeout, rate = float(self.params["plan_timeout_s"]), float(self.params["rate"])
        for step in range(com.start, com.end):
            if self.stop_requested:
                break
            started = time.monotonic()
            why = "fallback: resumed after a restart, no battery energy" if self.resumed else "first hour: no battery energy"
            energy = np.zeros(com.n_buildings)
            if step > com.start:
                self.publish_hour(step)
                replan = (step - com.first_control_step) % self.v_o == 0
                reply = None
                if replan:
                    self.wait_for(lambda: step in self.plan_replies, timeout)
                    with self.cv:
                        reply = self.plan_replies.pop(step, None)
                        for old in [k for k in self.plan_replies if k < step]:
                            del self.plan_replies[old]
                energy, why = self.book.energy_with_reason(step, replan, reply, timeout)
                if why != "plan":
                    self.get_logger().warning(f"hour {step}: {why}")
            com.apply(step, energy)
            self.status[step - com.start] = why
            pace(started, rate)
        if com.finished:
            self.publish_hour(com.end)
            self.wait_for(lambda: self.last_metrics_step >= com.end,
                          float(self.params["metrics_drain_s"]) if self.recorder else 0.0)

    def finish(self) -> None:
        if self.recorder:
            self.recorder.close()
        path = self.params["timeseries_path"]
        if path:
            ts = self.community.timeseries()
            ts["plan_status"] = np.repeat(np.array(self.status[: self.community.next_step - self.community.start]),
                                          self.community.n_buildings)
            ts.to_csv(path, index=False, float_format="%.17g")


def main(args=None):
    run_clock_owner(CommunityNode, args)


if __name__ == "__main__":
    main()
