"""The gateway node: the community node of a real site, on wall-clock time, as a lifecycle node.

The decision is the pure controller's (controller.py); this node does the I/O around it. Every
control tick it reads each battery over Modbus TCP, asks the plan book which energy applies to the
current hour, hands both to the controller and writes the setpoints it returns. At each hour
boundary it reads the meters' and batteries' energy counters and publishes the hour's
CommunityObservation, completed from the site data (tariff, carbon, weather, calendar).
Interventions, device faults and an hourly status go to /ems/gateway/event, the ROS log and the
MCAP bag. Device input never stops the loop: a failed read is reported and retried.

Lifecycle (as ros2/demos lifecycle_py: resources acquired in on_configure, released in
on_cleanup): configure loads the site file and site data, opens the devices (an unreachable one
is a fault event, not a failure), creates publishers, subscriptions and the bag; activate starts
the control loop thread; deactivate stops it and leaves every battery at the safe setpoint;
cleanup closes the devices and the bag; shutdown does what the state it leaves needs. With
``autostart`` (the default) the node configures and activates itself; SIGTERM/SIGINT and the end
of ``run_hours`` go through deactivate, cleanup and shutdown. ``gateway_lifecycle`` drives the
transitions from outside (the systemd unit runs the node with ``autostart:=false``).
"""

from __future__ import annotations

import datetime
import functools
import json
import pathlib
import sys
import threading
import time
import traceback

from lifecycle_msgs.msg import State
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.serialization import deserialize_message, serialize_message

from ems_core import contract, settings
from ems_core.contract import FORECAST, GATEWAY_EVENT, METRICS, OBSERVATION, PLAN
from ems_core.node import spin
from ems_core.plans import PlanBook, validate_plan
from ems_msgs.msg import BatteryPlan, CommunityObservation, GatewayEvent
from ems_sim.bag import BagRecorder, offered_qos_of
from ems_sim.lockstep import MetricsDrain
from ems_site import format as site_format
from ems_site.providers import for_site
from ems_site.source import community_data

from .controller import (
    Battery,
    ControlConfig,
    Controller,
    Device,
    Event,
    EventKind,
    HourClock,
    Reading,
    Write,
)
from .devices import DeviceError, ModbusDevice
from .site import SiteData, file_prices, load_site
from .sunspec import SunSpecDevice

# The topics, their names and QoS: ems_core.contract (docs/design.md section 3).
EVENT_TOPIC = GATEWAY_EVENT.name
BAG_TOPICS = (OBSERVATION.name, FORECAST.name, PLAN.name, METRICS.name, EVENT_TOPIC)
STANDARD = ("phase", "horizon", "site")
PARAMETERS = [
    ("site_file", ""),
    ("period_s", 0.0),
    ("control_period_s", 1.0),
    ("epoch_s", 0.0),
    ("epoch_step", 0),
    ("run_hours", 0),
    ("soc_min_frac", 0.1),
    ("soc_max_frac", 0.9),
    ("ramp_kw_per_s", 1.0),
    ("watchdog_timeout_s", 900.0),
    ("safe_setpoint_kw", 0.0),
    ("modbus_timeout_s", 0.5),
    ("reconnect_min_s", 1.0),
    ("reconnect_max_s", 60.0),
    ("bag_path", ""),
    ("bag_dir", ""),
    ("bag_split_hours", 0),
    ("autostart", True),
    ("metrics_drain_s", 10.0),
]
SUCCESS, FAILURE, ERROR = (
    TransitionCallbackReturn.SUCCESS,
    TransitionCallbackReturn.FAILURE,
    TransitionCallbackReturn.ERROR,
)


def start_of_utc_year(now_s: float) -> float:
    """Wall time at which the UTC year of ``now_s`` began (the default epoch)."""
    year = datetime.datetime.fromtimestamp(now_s, datetime.timezone.utc).year
    return datetime.datetime(year, 1, 1, tzinfo=datetime.timezone.utc).timestamp()


def default_epoch(data, site: bool, now_s: float) -> float:
    """Step 0's wall time: a site's first timestamp (steps count UTC intervals from it, so DST
    never shifts them), else (a CityLearn phase) the start of the current UTC year.
    """
    if site and data.timestamps is not None:
        return data.timestamps[0].timestamp()
    return start_of_utc_year(now_s)


def event_msg(e: Event, stamp_ns: int) -> GatewayEvent:
    """The GatewayEvent message of an event, stamped ``stamp_ns``."""
    m = GatewayEvent()
    m.stamp.sec, m.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.step = max(0, e.step)
    m.building_id, m.kind, m.reason = e.building_id, e.kind.value, e.reason
    m.requested_kw, m.setpoint_kw, m.soc_kwh = e.requested_kw, e.setpoint_kw, e.soc_kwh
    m.stale, m.stale_fields = bool(e.stale_fields), list(e.stale_fields)
    return m


def logged(callback):
    """Rclpy turns an exception in a transition callback into ERROR without a word: say why."""

    @functools.wraps(callback)
    def wrapper(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return callback(self, state)
        except Exception:
            self.get_logger().error(f"{callback.__name__} failed:\n{traceback.format_exc()}")
            return ERROR

    return wrapper


class GatewayNode(LifecycleNode):
    """The gateway as a ROS lifecycle node: the device and topic I/O around the controller."""

    def __init__(self):
        super().__init__("gateway")
        settings.declare(self, STANDARD)  # the run's keys, typed and described (ems_core.settings)
        self.declare_parameters("", PARAMETERS)  # the gateway's own
        self.params: dict = {}
        self.controller: Controller | None = None
        self.meters: list[ModbusDevice] = []
        self.batteries: list[ModbusDevice] = []
        self.recorder: BagRecorder | None = None
        self.obs_pub = self.event_pub = None
        self.topic_subs: list = []
        self.plans: PlanBook | None = None
        self.plan_lock = threading.Lock()
        self.loop: threading.Thread | None = None
        self.stop_loop = threading.Event()
        self.metrics = MetricsDrain()  # the last metrics report heard (drain_metrics)
        self.finished = threading.Event()  # the process should end: run_hours, shutdown, a crash
        self.failed = False
        self.hours_closed = 0
        self.first_boundary = 0  # the first hour boundary the control loop closes
        self.discovered: dict = {}  # device name -> the SunSpec discovery last reported

    @property
    def step(self) -> int:
        """The controller's current hour."""
        return self.controller.step

    def lifecycle_state(self) -> int:
        """The current state's id (lifecycle_msgs/State); rclpy keeps it in its state machine."""
        return self._state_machine.current_state[0]

    # -- lifecycle ---------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Lifecycle callback: acquire everything; on failure nothing is kept."""
        try:
            self._configure()
        except Exception as exc:  # nothing acquired is kept: the node stays unconfigured
            if isinstance(exc, (ValueError, OSError, KeyError)):
                why = str(exc)  # a site file, parameter or bag folder the gateway cannot use
            else:
                why = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
            self.get_logger().error(f"configure failed: {why}")
            self._release()
            return FAILURE
        return SUCCESS

    def _configure(self) -> None:
        prm = self.params = {
            name: self.get_parameter(name).value
            for name in (*STANDARD, *(n for n, _ in PARAMETERS))
        }
        site = str(prm["site"] or "").strip()
        spec = site_format.read(site) if site else None
        device_file = prm["site_file"] or (
            str(spec.folder / spec.devices) if spec is not None and spec.devices else ""
        )
        if not device_file:
            raise ValueError(
                "site_file: required (the YAML file naming each building's meter and battery), "
                "or a site whose site.yaml names it as devices"
            )
        self.buildings = load_site(device_file)
        self.ids = [b.building_id for b in self.buildings]
        data = community_data(site, str(prm["phase"]), self.ids)
        providers = for_site(spec, file_prices(data)) if spec is not None else (None, None)
        self.site_data = SiteData(data, int(prm["horizon"]), *providers)
        step_s = data.step_hours * 3600.0
        config = ControlConfig(
            float(prm["period_s"]) or step_s,
            float(prm["control_period_s"]),
            float(prm["soc_min_frac"]),
            float(prm["soc_max_frac"]),
            float(prm["ramp_kw_per_s"]),
            float(prm["watchdog_timeout_s"]),
            float(prm["safe_setpoint_kw"]),
            data.step_hours,
        )
        epoch_s = float(prm["epoch_s"]) or default_epoch(data, bool(site), time.time())
        self.clock = HourClock(epoch_s, int(prm["epoch_step"]), config.period_s)
        self.controller = Controller(
            [
                Battery(b.building_id, b.max_charge_kw, b.max_discharge_kw, b.efficiency)
                for b in self.buildings
            ],
            config,
            time.monotonic(),
            self.clock.current(time.time()),
        )
        self.plans = PlanBook(len(self.buildings))
        self.hours_closed = 0

        # observations only while active; events in every state (faults at configure, shutdown)
        self.obs_pub = self.create_lifecycle_publisher(
            OBSERVATION.msg_class(), OBSERVATION.relative, OBSERVATION.qos()
        )
        self.event_pub = contract.publisher(self, EVENT_TOPIC)
        self.recorder = self._open_bag()
        self.topic_subs = [
            contract.subscription(self, PLAN.name, self.on_plan, raw=True, latest=True)
        ]  # acts on the newest
        if self.recorder:  # records every message
            self.topic_subs += [
                contract.subscription(self, t, lambda raw, t=t: self.record(t, raw), raw=True)
                for t in (PLAN.name, FORECAST.name)
            ]
            self.topic_subs.append(
                contract.subscription(self, METRICS.name, self.on_metrics, raw=True)
            )

        timing = (
            float(prm["modbus_timeout_s"]),
            float(prm["reconnect_min_s"]),
            float(prm["reconnect_max_s"]),
        )

        def device(i, role, cfg):
            name = self.controller.device_name(i, role)
            if cfg.sunspec is None:
                return ModbusDevice(name, cfg.endpoint, cfg.register_map, *timing)
            return SunSpecDevice(
                name,
                cfg.endpoint,
                role.value,
                cfg.sunspec.control,
                cfg.sunspec.revert_s,
                *timing,
                log=self.get_logger().info,
            )

        self.meters = [device(i, Device.METER, b.meter) for i, b in enumerate(self.buildings)]
        self.batteries = [
            device(i, Device.BATTERY, b.battery) for i, b in enumerate(self.buildings)
        ]
        for i in range(len(self.buildings)):  # connect, and the scale factors for the first write
            self.emit(self.controller.reading(i, Device.METER, self.read(self.meters[i])))
            self.emit(self.controller.reading(i, Device.BATTERY, self.read(self.batteries[i])))
            for dev in (self.meters[i], self.batteries[i]):  # a SunSpec device's identity
                self.emit_discovery(i, dev)
        self.get_logger().info(
            f"gateway for {', '.join(self.ids)} configured: hour {self.step} now, period "
            f"{config.period_s:g} s, control every {config.tick_s:g} s, bag "
            f"{self.recorder.path if self.recorder else 'off'}"
        )

    @logged
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Lifecycle callback: start the control loop thread."""
        now_step = self.clock.current(time.time())
        # an hour that started since the last one closed (a slow start, a long pause) is closed
        # at once, late, rather than an hour later: its counters span the whole gap
        self.first_boundary = now_step if self.step < now_step else now_step + 1
        self.controller.start(self.step, time.monotonic())
        result = super().on_activate(state)  # enables the observation publisher
        self.stop_loop.clear()
        self.loop = threading.Thread(
            target=self._control_loop, name="gateway-control", daemon=True
        )
        self.loop.start()
        self.get_logger().info(f"active in hour {now_step}: control loop running")
        return result

    @logged
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Lifecycle callback: stop the control loop, batteries at the safe setpoint."""
        self._stop_control()
        self._leave_safe()
        self.get_logger().info("inactive: control loop stopped, batteries at the safe setpoint")
        return super().on_deactivate(state)

    @logged
    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Lifecycle callback: close the devices and the bag."""
        self._release()
        self.get_logger().info("unconfigured: devices and bag closed")
        return SUCCESS

    @logged
    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """From any state: stop control, leave the batteries safe (if open), close everything."""
        self._stop_control()
        if self.controller is not None:
            self._leave_safe()
        self._release()
        self.finished.set()
        return SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """A transition raised: make the site safe as far as possible, back to unconfigured."""
        self.get_logger().error(
            f"error while leaving {state.label}: stopping control, batteries "
            "to the safe setpoint, devices and bag closed"
        )
        self._stop_control()
        try:
            if self.controller is not None:
                self._leave_safe()
        finally:
            self._release()
        return SUCCESS

    def _stop_control(self) -> None:
        self.stop_loop.set()
        if self.loop is not None:
            self.loop.join()
            self.loop = None

    def _leave_safe(self) -> None:
        """Write the safe setpoint to every battery (event safe_shutdown once written)."""
        for write in self.controller.safe_writes():
            self.write(write, time.monotonic())

    def _release(self) -> None:
        for dev in self.batteries + self.meters:
            dev.close()
        self.meters, self.batteries = [], []
        if self.recorder:
            self.recorder.close()
            self.recorder = None
        for sub in self.topic_subs:
            self.destroy_subscription(sub)
        self.topic_subs = []
        if self.obs_pub is not None:
            self.destroy_lifecycle_publisher(self.obs_pub)
        if self.event_pub is not None:
            self.destroy_publisher(self.event_pub)
        self.obs_pub = self.event_pub = None
        self.controller = self.plans = None

    def on_spin_start(self) -> bool:
        """``autostart``: configure and activate now (False when either fails)."""
        if not self.get_parameter("autostart").value:
            return True
        return self.trigger_configure() == SUCCESS and self.trigger_activate() == SUCCESS

    def on_spin_stop(self) -> None:
        """The process ends: deactivate, clean up, shut down, batteries safe."""
        self.wind_down()

    def wind_down(self) -> None:
        """Deactivate, cleanup and shutdown, as far as the current state needs (SIGTERM, end)."""
        if self.lifecycle_state() == State.PRIMARY_STATE_ACTIVE:
            self.trigger_deactivate()
        if self.lifecycle_state() == State.PRIMARY_STATE_INACTIVE:
            self.trigger_cleanup()
        if self.lifecycle_state() in (
            State.PRIMARY_STATE_UNCONFIGURED,
            State.PRIMARY_STATE_INACTIVE,
            State.PRIMARY_STATE_ACTIVE,
        ):
            self.trigger_shutdown()

    # -- the bag -----------------------------------------------------------------------------
    def _open_bag(self) -> BagRecorder | None:
        """``bag_path``, or a new ``bag_dir/gateway-<UTC time>-h<step>`` folder (at start and at
        each split).
        """
        path = self.params["bag_path"]
        if not path and self.params["bag_dir"]:
            stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
            path = str(pathlib.Path(self.params["bag_dir"]) / f"gateway-{stamp}-h{self.step}")
            pathlib.Path(self.params["bag_dir"]).mkdir(parents=True, exist_ok=True)
        return (
            BagRecorder(path, BAG_TOPICS, offered_qos=lambda topic: offered_qos_of(self, topic))
            if path
            else None
        )

    def _split_bag(self, step: int) -> None:
        """With bag_dir and bag_split_hours: a new bag at each multiple of the split (24: one per
        UTC day).
        """
        split = int(self.params["bag_split_hours"])
        if (
            self.recorder
            and self.params["bag_dir"]
            and not self.params["bag_path"]
            and split > 0
            and step % split == 0
        ):
            old, self.recorder = self.recorder, self._open_bag()
            old.close()
            self.get_logger().info(
                f"hour {step}: bag {old.path} closed, recording to {self.recorder.path}"
            )

    # -- output ------------------------------------------------------------------------------
    def on_metrics(self, raw: bytes) -> None:
        """Record a metrics report and note its step (the drain before the bag closes)."""
        self.record(METRICS.name, raw)
        self.metrics.heard(raw)

    def drain_metrics(self, step: int) -> None:
        """Wait (``metrics_drain_s`` at most) for the metrics report on observation ``step``, so
        the bag closes with it; not when no metrics node is there or no bag is open.
        """
        drain = float(self.params["metrics_drain_s"])
        if not self.recorder or drain <= 0 or not self.count_publishers(METRICS.name):
            return
        if not self.metrics.wait(step, drain):
            self.get_logger().warning(
                f"no metrics report on hour {step} within {drain:g} s: the bag closes without it"
            )

    def record(self, topic: str, raw: bytes) -> None:
        """Write a serialised message to the bag, if one is open."""
        recorder = self.recorder
        if recorder and not recorder.closed:
            try:
                recorder.write(topic, time.time_ns(), raw)
            except ValueError:  # closed meanwhile: shutting down
                pass

    def emit(self, events) -> None:
        """Publish events, record them in the bag and log those meant for the log."""
        for e in events:
            m = event_msg(e, time.time_ns())
            self.event_pub.publish(m)
            self.record(EVENT_TOPIC, serialize_message(m))
            if e.log:
                where = f"{e.building_id} " if e.building_id else ""
                self.get_logger().warning(f"hour {m.step} {where}{e.kind.value}: {e.reason}")

    def emit_discovery(self, i: int, dev) -> None:
        """A SunSpec device's identity and models (JSON), once per discovery, as a status event
        (in the bag); nothing for a register-map device or one not discovered yet.
        """
        found = getattr(dev, "discovery", None)
        if found is None or self.discovered.get(dev.name) is found:
            return
        self.discovered[dev.name] = found
        text = f"{dev.name}: SunSpec discovery {json.dumps(found.as_dict(), sort_keys=True)}"
        self.emit([self.controller.event(i, EventKind.STATUS, text, log=False)])

    # -- plans (executor thread) -------------------------------------------------------------
    def on_plan(self, raw: bytes) -> None:
        """Plan callback: add a valid plan to the plan book; a rejected one is an event."""
        msg = deserialize_message(raw, BatteryPlan)
        try:
            plan = validate_plan(
                msg.origin_step,
                msg.commit_steps,
                msg.horizon,
                msg.status,
                msg.building_ids,
                msg.energy_kwh,
                self.ids,
            )
        except ValueError as exc:
            self.emit(
                [
                    self.controller.event(
                        None, EventKind.PLAN_REJECTED, f"plan {msg.origin_step}: {exc}"
                    )
                ]
            )
            return
        with self.plan_lock:
            self.plans.add(plan)

    # -- devices -----------------------------------------------------------------------------
    @staticmethod
    def read(dev: ModbusDevice) -> Reading:
        """A device's decoded reading, or the DeviceError saying why there is none."""
        try:
            return dev.read()
        except DeviceError as exc:
            return exc

    def write(self, write: Write, now: float) -> None:
        """Write a setpoint to its battery and report the outcome to the controller."""
        error = None
        try:
            self.batteries[write.building].write_role("setpoint", write.kw)
        except DeviceError as exc:
            error = exc
        self.emit(self.controller.written(write, now, error))

    # -- the control loop (its own thread, only while active) --------------------------------
    def _control_loop(self) -> None:
        try:
            self._run()
        except Exception:  # a bug, not device input: say where, and end the process non-zero
            self.get_logger().error(f"control loop failed:\n{traceback.format_exc()}")
            self.failed = True
            self.finished.set()

    def _run(self) -> None:
        run_hours = int(self.params["run_hours"])
        tick_s = self.controller.config.tick_s
        boundary = self.first_boundary
        while not self.stop_loop.is_set():
            if time.time() >= self.clock.hour_start(boundary):
                self.close_hour(boundary)
                boundary += 1
                self.hours_closed += 1
                if run_hours and self.hours_closed >= run_hours:
                    self.get_logger().info(f"{run_hours} hour boundaries run: stopping")
                    self.drain_metrics(boundary - 1)
                    self.finished.set()
                    return
            self.control_tick()
            wait = min(tick_s, self.clock.hour_start(boundary) - time.time())
            if wait > 0:
                self.stop_loop.wait(wait)

    def control_tick(self) -> None:
        """One control tick: read the batteries, let the controller decide, write its setpoints."""
        now = time.monotonic()
        with self.plan_lock:
            found = self.plans.lookup(self.step)
        tick = self.controller.tick(now, found, [self.read(dev) for dev in self.batteries])
        self.emit(tick.events)
        for write in tick.writes:
            self.write(write, now)

    def close_hour(self, step: int) -> None:
        """Hour ``step`` starts: read the counters and publish the observation of the past hour."""
        # each building's meter and battery back to back: their counters as close in time as
        # can be, so no battery energy is counted in one step by one and the next by the other
        pairs = [(self.read(m), self.read(b)) for m, b in zip(self.meters, self.batteries)]
        meters, batteries = [m for m, _ in pairs], [b for _, b in pairs]
        for i, devices in enumerate(zip(self.meters, self.batteries)):
            for dev in devices:  # re-discovered after a reconnect: say what was found
                self.emit_discovery(i, dev)
        boundary = self.controller.close_hour(step, meters, batteries)
        self._split_bag(step)
        self.emit(boundary.events)
        if boundary.hours is None:
            self.get_logger().info(
                f"hour {step}: no complete measurement of hour {step - 1} yet, not published"
            )
            return
        obs = self.observation_msg(step, boundary.hours)
        self.obs_pub.publish(obs)
        self.record(OBSERVATION.name, serialize_message(obs))
        self.emit(boundary.reports)
        self.emit(
            self.controller.event(None, EventKind(kind), text)
            for kind, text in self.site_data.take_events()
        )

    def observation_msg(self, step: int, hours) -> CommunityObservation:
        """The CommunityObservation of hour ``step``: the hour's measurements and the site data."""
        m = CommunityObservation()
        m.stamp.sec, m.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        m.step = step
        m.building_ids = list(self.ids)
        for field in contract.MEASURED_FIELDS:
            setattr(m, field, [float(getattr(h, field)) for h in hours])
        m.efficiency = [b.efficiency for b in self.buildings]
        sd = self.site_data
        m.price_horizon = sd.price_horizon
        m.price_per_kwh = contract.float64_field(sd.prices(step))
        m.carbon_kg_per_kwh = contract.float64_field(sd.carbon(step))
        m.previous_price_per_kwh = sd.previous_price(step)
        m.previous_carbon_kg_per_kwh = sd.previous_carbon(step)
        m.exogenous_names = list(sd.exogenous_names)
        m.exogenous_values = contract.float64_field(sd.exogenous(step))
        m.done = False
        return m


def main(args=None):
    """Spin in this thread; the control loop runs in its own while active. Exit 1 when the
    autostart configuration fails or the control loop crashed.
    """
    sys.exit(spin(GatewayNode, args))


if __name__ == "__main__":
    main()
