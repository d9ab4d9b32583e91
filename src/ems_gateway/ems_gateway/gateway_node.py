"""The gateway node: the community node of a real site, on wall-clock time.

Every control tick it reads each battery over Modbus TCP, takes the power the newest plan gives for
the current hour, passes it through the safety envelope (power, SOC, ramp, plan watchdog) and writes
the setpoint. At each hour boundary it reads the meters' and batteries' energy counters and
publishes the hour's CommunityObservation, completed from the site data (tariff, carbon, weather,
calendar). Interventions, device faults and an hourly status go to /ems/gateway/event, the ROS log
and the MCAP bag. Device input never stops the loop: a failed read is reported and retried.
"""
from __future__ import annotations

import datetime
import math
import pathlib
import threading
import time

import numpy as np
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message

from ems_msgs.msg import BatteryPlan, CommunityObservation, GatewayEvent, MetricsReport, ScenarioForecast
from ems_sim.bag import BagRecorder
from ems_sim.dataset import load_phase
from ems_sim.lockstep import run_clock_owner
from ems_sim.topics import LATCHED, STREAM

from .devices import DeviceError, ModbusDevice
from .envelope import Limits, Watchdog, apply_envelope
from .plans import PlanStore, validate_plan
from .site import HourMeter, SiteData, battery_state, load_site

# DESIGN.md section 3: reliable, keep-last; the latest forecast and plan transient-local.
EVENT_TOPIC = "/ems/gateway/event"
BAG_TOPICS = ("/ems/observation", "/ems/forecast", "/ems/plan", "/ems/metrics", EVENT_TOPIC)
NAN = float("nan")


def start_of_utc_year(now_s: float) -> float:
    year = datetime.datetime.fromtimestamp(now_s, datetime.timezone.utc).year
    return datetime.datetime(year, 1, 1, tzinfo=datetime.timezone.utc).timestamp()


class GatewayNode(Node):
    def __init__(self):
        super().__init__("gateway")
        p = self.declare_parameters("", [
            ("site_file", ""), ("phase", "3"), ("horizon", 24), ("period_s", 3600.0), ("control_period_s", 1.0),
            ("epoch_s", 0.0), ("epoch_step", 0), ("run_hours", 0),
            ("soc_min_frac", 0.1), ("soc_max_frac", 0.9), ("ramp_kw_per_s", 1.0), ("watchdog_timeout_s", 900.0),
            ("safe_setpoint_kw", 0.0), ("modbus_timeout_s", 0.5), ("reconnect_min_s", 1.0),
            ("reconnect_max_s", 60.0), ("bag_path", ""), ("bag_dir", ""), ("bag_split_hours", 0),
        ])
        self.params = {x.name: x.value for x in p}
        prm = self.params
        if not prm["site_file"]:
            raise ValueError("site_file: required (the YAML file naming each building's meter and battery)")
        for key in ("period_s", "control_period_s"):
            if not float(prm[key]) > 0:
                raise ValueError(f"{key}: must be > 0, got {prm[key]}")
        if not 0.0 <= float(prm["soc_min_frac"]) <= float(prm["soc_max_frac"]) <= 1.0:
            raise ValueError(f"soc_min_frac, soc_max_frac: need 0 <= min <= max <= 1, got "
                             f"{prm['soc_min_frac']}, {prm['soc_max_frac']}")
        self.buildings = load_site(prm["site_file"])
        self.ids = [b.building_id for b in self.buildings]
        self.site_data = SiteData(load_phase(str(prm["phase"]), self.ids), int(prm["horizon"]))
        self.period_s = float(prm["period_s"])
        self.tick_s = float(prm["control_period_s"])
        self.epoch_s = float(prm["epoch_s"]) or start_of_utc_year(time.time())
        self.epoch_step = int(prm["epoch_step"])
        self.watchdog_timeout_s = float(prm["watchdog_timeout_s"])
        Limits(1.0, 1.0, 0.0, 1.0, float(prm["ramp_kw_per_s"]), safe_kw=float(prm["safe_setpoint_kw"]))  # fail at start

        def device(name, cfg):
            return ModbusDevice(name, cfg.endpoint, cfg.register_map, float(prm["modbus_timeout_s"]),
                                float(prm["reconnect_min_s"]), float(prm["reconnect_max_s"]))

        self.meters = [device(f"{b.building_id}/meter", b.meter) for b in self.buildings]
        self.batteries = [device(f"{b.building_id}/battery", b.battery) for b in self.buildings]
        self.device_state: dict[tuple[str, str], str] = {}  # (device, read|write) -> "ok" or its fault kind
        self.hour_meters = [HourMeter() for _ in self.buildings]
        self.plans = PlanStore()
        self.plan_lock = threading.Lock()
        self.watchdog = Watchdog(self.watchdog_timeout_s, time.monotonic())
        n = len(self.buildings)
        self.setpoint = np.zeros(n)  # last setpoint the battery accepted
        self.last_write = np.full(n, NAN)  # monotonic time of that write
        self.requested = np.full(n, NAN)
        self.soc = np.full(n, NAN)
        self.active: list[tuple[int, frozenset]] = [(-1, frozenset())] * n
        self.stale: list[list[str]] = [[] for _ in self.buildings]
        self.step = max(self.step_at(time.time()), self.epoch_step - 1)  # before the epoch (a test's future start): wait
        self.stop = threading.Event()

        self.obs_pub = self.create_publisher(CommunityObservation, "/ems/observation", STREAM)
        self.event_pub = self.create_publisher(GatewayEvent, EVENT_TOPIC, STREAM)
        self.recorder = self._open_bag()
        self.create_subscription(BatteryPlan, "/ems/plan", self.on_plan, LATCHED, raw=True)
        if self.recorder:
            self.create_subscription(ScenarioForecast, "/ems/forecast",
                                     lambda raw: self.record("/ems/forecast", raw), LATCHED, raw=True)
            self.create_subscription(MetricsReport, "/ems/metrics",
                                     lambda raw: self.record("/ems/metrics", raw), STREAM, raw=True)
        self.get_logger().info(
            f"gateway for {', '.join(self.ids)}: hour {self.step} now, period {self.period_s:g} s, "
            f"control every {self.tick_s:g} s, bag {self.recorder.path if self.recorder else 'off'}")

    def _open_bag(self) -> BagRecorder | None:
        """``bag_path``, or a new ``bag_dir/gateway-<UTC time>-h<step>`` folder (at start and at each split)."""
        path = self.params["bag_path"]
        if not path and self.params["bag_dir"]:
            stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
            path = str(pathlib.Path(self.params["bag_dir"]) / f"gateway-{stamp}-h{self.step}")
            pathlib.Path(self.params["bag_dir"]).mkdir(parents=True, exist_ok=True)
        return BagRecorder(path, BAG_TOPICS) if path else None

    def _split_bag(self, step: int) -> None:
        """With bag_dir and bag_split_hours: a new bag at each multiple of the split (24: one per UTC day)."""
        split = int(self.params["bag_split_hours"])
        if self.recorder and self.params["bag_dir"] and not self.params["bag_path"] and split > 0 and step % split == 0:
            old, self.recorder = self.recorder, self._open_bag()
            old.close()
            self.get_logger().info(f"hour {step}: bag {old.path} closed, recording to {self.recorder.path}")

    # -- time ------------------------------------------------------------------------------
    def step_at(self, t: float) -> int:
        return self.epoch_step + math.floor((t - self.epoch_s) / self.period_s)

    def hour_start(self, step: int) -> float:
        return self.epoch_s + (step - self.epoch_step) * self.period_s

    # -- output ----------------------------------------------------------------------------
    def record(self, topic: str, raw: bytes) -> None:
        if self.recorder and not self.recorder.closed:
            try:
                self.recorder.write(topic, time.time_ns(), raw)
            except ValueError:  # closed meanwhile: shutting down
                pass

    def event(self, i: int | None, kind: str, reason: str, setpoint_kw: float = NAN, log: bool = True) -> None:
        m = GatewayEvent()
        m.stamp.sec, m.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        m.step = max(0, self.step)
        m.kind, m.reason = kind, reason
        m.requested_kw = m.soc_kwh = NAN
        m.setpoint_kw = float(setpoint_kw)
        if i is not None:
            m.building_id = self.ids[i]
            m.requested_kw, m.soc_kwh = float(self.requested[i]), float(self.soc[i])
            m.stale, m.stale_fields = bool(self.stale[i]), list(self.stale[i])
        self.event_pub.publish(m)
        self.record(EVENT_TOPIC, serialize_message(m))
        if log:
            where = f"{m.building_id} " if m.building_id else ""
            self.get_logger().warning(f"hour {m.step} {where}{kind}: {reason}")

    # -- plans (executor thread) -----------------------------------------------------------
    def on_plan(self, raw: bytes) -> None:
        self.record("/ems/plan", raw)
        msg = deserialize_message(raw, BatteryPlan)
        try:
            plan = validate_plan(msg.origin_step, msg.commit_steps, msg.horizon, msg.status, msg.building_ids,
                                 msg.energy_kwh, self.ids)
        except ValueError as exc:
            self.event(None, "plan_rejected", f"plan {msg.origin_step}: {exc}")
            return
        with self.plan_lock:
            self.plans.add(plan)

    # -- devices ---------------------------------------------------------------------------
    def read(self, i: int, dev: ModbusDevice) -> tuple[dict | None, str]:
        """The decoded reading (None on a fault) and the fault kind ('' when ok); events on changes."""
        try:
            values = dev.read()
        except DeviceError as exc:
            self._device_fault(i, dev, "read", exc)
            return None, exc.kind
        self._device_ok(i, dev, "read", "answering again with valid registers")
        return values, ""

    def _device_ok(self, i: int, dev: ModbusDevice, channel: str, what: str, kw: float = NAN) -> None:
        if self.device_state.get((dev.name, channel), "ok") != "ok":
            self.event(i, "device_recovered", f"{dev.name}: {what}", kw)
        self.device_state[(dev.name, channel)] = "ok"

    def _device_fault(self, i: int, dev: ModbusDevice, channel: str, exc: DeviceError) -> None:
        """Report a fault when the device's state on this channel (read, write) changes."""
        previous = self.device_state.get((dev.name, channel), "ok")
        kind = {"garbage": "register_rejected", "timeout": "device_timeout", "exception": "write_refused"}.get(
            exc.kind, "device_offline")
        # Waiting out the reconnect backoff after a timeout is the same outage: no new event.
        if previous != exc.kind and not (exc.waiting and previous == "timeout"):
            self.event(i, kind, str(exc))
            self.device_state[(dev.name, channel)] = exc.kind

    # -- the control tick ------------------------------------------------------------------
    def control_tick(self) -> None:
        now = time.monotonic()
        with self.plan_lock:
            energy, covered = self.plans.energy_for(self.step)
        watchdog = self.watchdog.check(now, covered)
        for i, (cfg, dev) in enumerate(zip(self.buildings, self.batteries)):
            reading, fault = self.read(i, dev)
            if energy is not None:
                self.requested[i] = energy[i]  # kWh over one hour = mean kW
            elif watchdog is None:
                self.requested[i] = self.setpoint[i]  # no plan for now yet: hold, within the watchdog
            else:
                self.requested[i] = NAN
            if reading is None and fault != "garbage":
                continue  # unreachable: nothing can be written
            if reading is None:  # garbage: never act on it; the safe setpoint, held at 0 by the unknown SOC
                soc, capacity = NAN, 0.0
                max_charge, max_discharge = cfg.max_charge_kw, cfg.max_discharge_kw
            else:
                soc, capacity, _ = battery_state(reading)
                max_charge = min(cfg.max_charge_kw, reading["max_charge_power"])
                max_discharge = min(cfg.max_discharge_kw, reading["max_discharge_power"])
            self.soc[i] = soc
            prm = self.params
            limits = Limits(max_charge, max_discharge, float(prm["soc_min_frac"]) * capacity,
                            float(prm["soc_max_frac"]) * capacity, float(prm["ramp_kw_per_s"]), cfg.efficiency,
                            float(prm["safe_setpoint_kw"]))
            # the ramp limits the change per write: never more than one tick's worth, even after a gap
            dt = min(now - self.last_write[i], self.tick_s) if math.isfinite(self.last_write[i]) else self.tick_s
            request = limits.safe_kw if reading is None else self.requested[i]
            decision = apply_envelope(request, soc, self.setpoint[i], dt, 2.0 * self.tick_s / self.period_s,
                                      limits, watchdog)
            self._report(i, decision)
            self.write(i, dev, decision.setpoint_kw, now)

    def _report(self, i: int, decision) -> None:
        step, before = self.active[i]
        kinds = frozenset(decision.kinds)
        for kind, reason in decision.interventions:
            if kind not in before or step != self.step:
                self.event(i, kind, reason, decision.setpoint_kw)
        self.active[i] = (self.step, kinds)

    def write(self, i: int, dev: ModbusDevice, kw: float, now: float) -> bool:
        try:
            dev.write_role("setpoint", kw)
        except DeviceError as exc:
            self._device_fault(i, dev, "write", exc)
            return False
        self._device_ok(i, dev, "write", "setpoint writes accepted again", kw)
        self.setpoint[i], self.last_write[i] = kw, now
        return True

    # -- the hour boundary -----------------------------------------------------------------
    def close_hour(self, step: int) -> None:
        self.step = step
        self._split_bag(step)
        hours = []
        for i, (meter, battery) in enumerate(zip(self.meters, self.batteries)):
            m, _ = self.read(i, meter)
            b, _ = self.read(i, battery)
            values, stale, notes = self.hour_meters[i].close_hour(step, m, b)
            self.stale[i] = list(stale)
            for kind, note in notes:
                self.event(i, kind, note)
            hours.append(values)
        if any(h is None for h in hours):
            self.get_logger().info(f"hour {step}: no complete measurement of hour {step - 1} yet, not published")
            return
        obs = self.observation_msg(step, hours)
        self.obs_pub.publish(obs)
        self.record("/ems/observation", serialize_message(obs))
        for i, h in enumerate(hours):
            if self.stale[i]:
                self.event(i, "stale_data", f"hour {step - 1}: held from the last good hour: "
                                            f"{', '.join(self.stale[i])}", self.setpoint[i])
            devices = ", ".join(f"{d.name.split('/')[1]} {ch} {self.device_state.get((d.name, ch), 'ok')}"
                                for d, ch in ((self.meters[i], "read"), (self.batteries[i], "read"),
                                              (self.batteries[i], "write")))
            self.event(i, "status", f"hour {step - 1}: battery {h.battery_energy_kwh:+.3f} kWh, net "
                                    f"{h.net_consumption_kwh:+.3f} kWh, SOC {h.soc_kwh:.3f} kWh; {devices}",
                       self.setpoint[i], log=False)

    def observation_msg(self, step: int, hours) -> CommunityObservation:
        m = CommunityObservation()
        m.stamp.sec, m.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        m.step = step
        m.building_ids = list(self.ids)
        for field in ("non_shiftable_load_kwh", "solar_generation_kwh", "battery_energy_kwh", "net_consumption_kwh",
                      "soc_kwh", "capacity_kwh", "nominal_power_kw"):
            setattr(m, field, [float(getattr(h, field)) for h in hours])
        m.efficiency = [b.efficiency for b in self.buildings]
        sd = self.site_data
        m.price_horizon = sd.price_horizon
        m.price_per_kwh = sd.prices(step).tolist()
        m.carbon_kg_per_kwh = sd.carbon(step).tolist()
        m.previous_price_per_kwh = sd.previous_price(step)
        m.previous_carbon_kg_per_kwh = sd.previous_carbon(step)
        m.exogenous_names = list(sd.exogenous_names)
        m.exogenous_values = sd.exogenous(step).tolist()
        m.done = False
        return m

    # -- the loop (main thread) ------------------------------------------------------------
    def run(self) -> None:
        run_hours = int(self.params["run_hours"])
        boundary = self.step + 1
        closed = 0
        while not self.stop.is_set():
            if time.time() >= self.hour_start(boundary):
                self.close_hour(boundary)
                boundary += 1
                closed += 1
                if run_hours and closed >= run_hours:
                    break
            self.control_tick()
            wait = min(self.tick_s, self.hour_start(boundary) - time.time())
            if wait > 0:
                self.stop.wait(wait)

    def request_stop(self, *_) -> None:
        self.stop.set()

    def finish(self) -> None:
        """Leave the batteries at the safe setpoint, then close the bag."""
        for i, dev in enumerate(self.batteries):
            safe = float(self.params["safe_setpoint_kw"]) if math.isfinite(self.soc[i]) else 0.0
            if self.write(i, dev, safe, time.monotonic()):
                self.event(i, "safe_shutdown", f"gateway stopping: setpoint {safe:g} kW written", safe, log=False)
            dev.close()
        for dev in self.meters:
            dev.close()
        if self.recorder:
            self.recorder.close()


def main(args=None):
    run_clock_owner(GatewayNode, args)


if __name__ == "__main__":
    main()
