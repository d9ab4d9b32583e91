"""The gateway's control decision, without devices or ROS: what to write and what to report.

Each control tick the node hands over what it read from every battery (a reading or the device's
error) and the plan book's answer for the current hour (``ems_core.plans``, the one owner of the
plan rules); the controller passes the request through the envelope (``envelope.py``, the one
owner of the limits) and returns the setpoints to write and the events to raise. At each hour
boundary it turns the meters' and batteries' counters into the hour's values (``site.HourMeter``).

Between ticks it holds what today's decision depends on: the last setpoint each battery accepted
and when (the ramp), the requested power and measured SOC (for the events), the interventions and
device faults already reported (events on change, and once an hour while they last) and the plan
watchdog. Pure core: times are arguments, nothing here does I/O.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence

import numpy as np

from ems_core.plans import Lookup

from .devices import DeviceError, Fault
from .envelope import Limits, Watchdog, apply_envelope
from .site import HourMeter, HourValues, battery_state

NAN = float("nan")


class EventKind(str, enum.Enum):
    """What a GatewayEvent reports. The values are the ``kind`` strings on the wire and in bags."""

    WATCHDOG = "watchdog"
    INVALID_REQUEST = "invalid_request"
    POWER_LIMIT = "power_limit"
    SOC_MAX = "soc_max"
    SOC_MIN = "soc_min"
    RAMP = "ramp"
    PLAN_REJECTED = "plan_rejected"
    DEVICE_OFFLINE = "device_offline"
    DEVICE_TIMEOUT = "device_timeout"
    WRITE_REFUSED = "write_refused"
    REGISTER_REJECTED = "register_rejected"
    DEVICE_RECOVERED = "device_recovered"
    STALE_DATA = "stale_data"
    STATUS = "status"
    SAFE_SHUTDOWN = "safe_shutdown"
    PROVIDER_FALLBACK = "provider_fallback"  # a live price/weather service failed: who serves


FAULT_EVENT = {
    Fault.OFFLINE: EventKind.DEVICE_OFFLINE,
    Fault.TIMEOUT: EventKind.DEVICE_TIMEOUT,
    Fault.EXCEPTION: EventKind.WRITE_REFUSED,
    Fault.GARBAGE: EventKind.REGISTER_REJECTED,
}


class Device(enum.Enum):
    """A building's two devices; the value is the second half of the device's name."""

    METER = "meter"
    BATTERY = "battery"


class Channel(enum.Enum):
    """A device's fault state is kept per channel: reads and setpoint writes fail separately."""

    READ = "read"
    WRITE = "write"


RECOVERED = {
    Channel.READ: "answering again with valid registers",
    Channel.WRITE: "setpoint writes accepted again",
}


@dataclasses.dataclass(frozen=True)
class Battery:
    """What the controller needs of a building's battery from the site file."""

    building_id: str
    max_charge_kw: float
    max_discharge_kw: float
    efficiency: float = 0.9


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """The gateway parameters that shape the decision; errors name the parameter."""

    period_s: float = 3600.0
    tick_s: float = 1.0
    soc_min_frac: float = 0.1
    soc_max_frac: float = 0.9
    ramp_kw_per_s: float = 1.0
    watchdog_timeout_s: float = 900.0
    safe_kw: float = 0.0
    step_hours: float = 1.0  # the data hours one step lasts (the site's control step)

    def __post_init__(self):
        for name, key in (
            ("step_hours", "step_hours"),
            ("period_s", "period_s"),
            ("tick_s", "control_period_s"),
            ("watchdog_timeout_s", "watchdog_timeout_s"),
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{key}: must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.soc_min_frac <= self.soc_max_frac <= 1.0:
            raise ValueError(
                f"soc_min_frac, soc_max_frac: need 0 <= min <= max <= 1, got "
                f"{self.soc_min_frac}, {self.soc_max_frac}"
            )
        if not self.ramp_kw_per_s >= 0:
            raise ValueError(f"ramp_kw_per_s: must be >= 0, got {self.ramp_kw_per_s}")
        if not math.isfinite(self.safe_kw):
            raise ValueError(f"safe_setpoint_kw: must be finite, got {self.safe_kw}")

    @property
    def lookahead_h(self) -> float:
        """The SOC projection: two control ticks, in data hours."""
        return 2.0 * self.tick_s / self.period_s * self.step_hours


@dataclasses.dataclass(frozen=True)
class HourClock:
    """Hour ``k`` starts at wall time ``epoch_s + (k - epoch_step) * period_s``."""

    epoch_s: float
    epoch_step: int
    period_s: float

    def step_at(self, t: float) -> int:
        """The hour that wall time ``t`` falls in."""
        return self.epoch_step + math.floor((t - self.epoch_s) / self.period_s)

    def hour_start(self, step: int) -> float:
        """Wall time at which hour ``step`` starts."""
        return self.epoch_s + (step - self.epoch_step) * self.period_s

    def current(self, t: float) -> int:
        """The hour at ``t``; before the epoch (a test's future start) the hour before it."""
        return max(self.step_at(t), self.epoch_step - 1)


@dataclasses.dataclass(frozen=True)
class Event:
    """One GatewayEvent's content, with the building's state when it was raised."""

    step: int
    kind: EventKind
    reason: str
    building_id: str = ""
    setpoint_kw: float = NAN
    requested_kw: float = NAN
    soc_kwh: float = NAN
    stale_fields: tuple[str, ...] = ()
    log: bool = True  # also a ROS warning (the hourly status and the shutdown note are not)


@dataclasses.dataclass(frozen=True)
class Write:
    """A setpoint to write; ``shutdown``: the safe setpoint of a stop, reported once written."""

    building: int
    kw: float
    shutdown: bool = False


@dataclasses.dataclass(frozen=True)
class Tick:
    """What one control tick decided: the setpoints to write and the events to report."""

    writes: tuple[Write, ...]
    events: tuple[Event, ...]


@dataclasses.dataclass(frozen=True)
class Boundary:
    """An hour boundary: ``hours`` is None until every building has a measurement to publish;
    ``events`` come before the observation, ``reports`` (stale data, status) after it.
    """

    hours: tuple[HourValues, ...] | None
    events: tuple[Event, ...]
    reports: tuple[Event, ...]


Reading = dict | DeviceError  # a decoded device reading, or why there is none


class Controller:
    """The gateway's decision for every building, tick by tick and hour by hour."""

    def __init__(
        self, batteries: Sequence[Battery], config: ControlConfig, now_s: float, step: int = 0
    ):
        self.batteries = list(batteries)
        self.ids = [b.building_id for b in self.batteries]
        self.config = config
        n = len(self.batteries)
        self.step = step
        self.watchdog = Watchdog(config.watchdog_timeout_s, now_s)
        self.setpoint = np.zeros(n)  # last setpoint the battery accepted
        self.last_write = np.full(n, NAN)  # when (the caller's monotonic clock)
        self.requested = np.full(n, NAN)
        self.soc = np.full(n, NAN)
        self.active: list[tuple[int, frozenset]] = [(-1, frozenset())] * n  # (hour, kinds)
        self.stale: list[list[str]] = [[] for _ in range(n)]
        self.faults: dict[tuple[int, Device, Channel], Fault] = {}  # absent: ok
        self.hour_meters = [HourMeter() for _ in range(n)]

    def device_name(self, i: int, device: Device) -> str:
        """A device's name in events and logs: ``<building id>/<meter or battery>``."""
        return f"{self.ids[i]}/{device.value}"

    def start(self, step: int, now_s: float) -> None:
        """Begin (or resume) control in hour ``step``: the watchdog's grace starts now."""
        self.step = step
        self.watchdog = Watchdog(self.config.watchdog_timeout_s, now_s)

    def event(
        self,
        i: int | None,
        kind: EventKind,
        reason: str,
        setpoint_kw: float = NAN,
        log: bool = True,
    ) -> Event:
        """An event of building ``i`` (None: the whole site), with the building's current state."""
        if i is None:
            return Event(self.step, kind, reason, setpoint_kw=float(setpoint_kw), log=log)
        return Event(
            self.step,
            kind,
            reason,
            self.ids[i],
            float(setpoint_kw),
            float(self.requested[i]),
            float(self.soc[i]),
            tuple(self.stale[i]),
            log,
        )

    # -- device faults: an event when a channel's state changes --------------------------------
    def channel(
        self,
        i: int,
        device: Device,
        channel: Channel,
        error: DeviceError | None,
        setpoint_kw: float = NAN,
    ) -> list[Event]:
        """The events of one request's outcome on a device channel: a new fault or a recovery."""
        key = (i, device, channel)
        previous = self.faults.get(key)
        if error is None:
            if previous is None:
                return []
            del self.faults[key]
            what = f"{self.device_name(i, device)}: {RECOVERED[channel]}"
            return [self.event(i, EventKind.DEVICE_RECOVERED, what, setpoint_kw)]
        # Waiting out the reconnect backoff after a timeout is the same outage: no new event.
        if previous is error.kind or (error.waiting and previous is Fault.TIMEOUT):
            return []
        self.faults[key] = error.kind
        return [self.event(i, FAULT_EVENT[error.kind], str(error))]

    def reading(self, i: int, device: Device, result: Reading) -> list[Event]:
        """The events of one read (a fault, or the recovery from one)."""
        error = result if isinstance(result, DeviceError) else None
        return self.channel(i, device, Channel.READ, error)

    # -- the control tick ------------------------------------------------------------------------
    def tick(self, now_s: float, found: Lookup, batteries: Sequence[Reading]) -> Tick:
        """The setpoints to write now, given each battery's reading and the plan for this hour."""
        cfg = self.config
        watchdog = self.watchdog.check(now_s, found.committed)
        writes, events = [], []
        for i, (battery, reading) in enumerate(zip(self.batteries, batteries)):
            if found.energy_kwh is not None:
                # the step's energy as its mean power
                self.requested[i] = found.energy_kwh[i] / cfg.step_hours
            elif watchdog is None:
                self.requested[i] = self.setpoint[i]  # no plan for now yet: hold (watchdog)
            else:
                self.requested[i] = NAN
            events += self.reading(i, Device.BATTERY, reading)
            garbage = isinstance(reading, DeviceError)
            if garbage and reading.kind is not Fault.GARBAGE:
                continue  # unreachable: nothing can be written
            if garbage:  # never act on it: the safe setpoint, held at 0 by the unknown SOC
                soc, capacity = NAN, 0.0
                max_charge, max_discharge = battery.max_charge_kw, battery.max_discharge_kw
            else:
                soc, capacity, _ = battery_state(reading)
                max_charge = min(battery.max_charge_kw, reading["max_charge_power"])
                max_discharge = min(battery.max_discharge_kw, reading["max_discharge_power"])
            self.soc[i] = soc
            limits = Limits(
                max_charge,
                max_discharge,
                cfg.soc_min_frac * capacity,
                cfg.soc_max_frac * capacity,
                cfg.ramp_kw_per_s,
                battery.efficiency,
                cfg.safe_kw,
            )
            # the ramp limits the change per write: one tick's worth at most, even after a gap
            last = self.last_write[i]
            dt = min(now_s - last, cfg.tick_s) if math.isfinite(last) else cfg.tick_s
            request = limits.safe_kw if garbage else self.requested[i]
            decision = apply_envelope(
                request, soc, self.setpoint[i], dt, cfg.lookahead_h, limits, watchdog
            )
            events += self._interventions(i, decision)
            writes.append(Write(i, decision.setpoint_kw))
        return Tick(tuple(writes), tuple(events))

    def _interventions(self, i: int, decision) -> list[Event]:
        """An intervention is reported when it starts, and again each hour while it lasts."""
        step, before = self.active[i]
        out = []
        for kind, reason in decision.interventions:
            kind = EventKind(kind)
            if kind not in before or step != self.step:
                out.append(self.event(i, kind, reason, decision.setpoint_kw))
        self.active[i] = (self.step, frozenset(EventKind(k) for k in decision.kinds))
        return out

    def written(self, write: Write, now_s: float, error: DeviceError | None = None) -> list[Event]:
        """Record a write's outcome: only an accepted setpoint counts for the ramp."""
        i = write.building
        events = self.channel(i, Device.BATTERY, Channel.WRITE, error, write.kw)
        if error is None:
            self.setpoint[i], self.last_write[i] = write.kw, now_s
            if write.shutdown:
                events.append(
                    self.event(
                        i,
                        EventKind.SAFE_SHUTDOWN,
                        f"gateway stopping: setpoint {write.kw:g} kW written",
                        write.kw,
                        log=False,
                    )
                )
        return events

    def safe_writes(self) -> tuple[Write, ...]:
        """What every battery is left at when control stops: the safe setpoint, or 0 kW when its
        SOC is unknown (the envelope's rule for an unknown SOC).
        """
        safe = self.config.safe_kw
        return tuple(
            Write(i, safe if math.isfinite(self.soc[i]) else 0.0, shutdown=True)
            for i in range(len(self.batteries))
        )

    # -- the hour boundary -----------------------------------------------------------------------
    def close_hour(
        self, step: int, meters: Sequence[Reading], batteries: Sequence[Reading]
    ) -> Boundary:
        """Hour ``step`` starts: hour ``step - 1``'s values from the counters read now."""
        self.step = step
        hours, events = [], []
        for i, (meter, battery) in enumerate(zip(meters, batteries)):
            events += self.reading(i, Device.METER, meter)
            events += self.reading(i, Device.BATTERY, battery)
            values, stale, notes = self.hour_meters[i].close_hour(
                step,
                None if isinstance(meter, DeviceError) else meter,
                None if isinstance(battery, DeviceError) else battery,
            )
            self.stale[i] = list(stale)
            events += [self.event(i, EventKind(kind), note) for kind, note in notes]
            hours.append(values)
        if any(h is None for h in hours):
            return Boundary(None, tuple(events), ())
        reports = []
        for i, h in enumerate(hours):
            if self.stale[i]:
                held = f"hour {step - 1}: held from the last good hour: {', '.join(self.stale[i])}"
                reports.append(self.event(i, EventKind.STALE_DATA, held, self.setpoint[i]))
            status = (
                f"hour {step - 1}: battery {h.battery_energy_kwh:+.3f} kWh, net "
                f"{h.net_consumption_kwh:+.3f} kWh, SOC {h.soc_kwh:.3f} kWh; "
                f"{self.devices_text(i)}"
            )
            reports.append(self.event(i, EventKind.STATUS, status, self.setpoint[i], log=False))
        return Boundary(tuple(hours), tuple(events), tuple(reports))

    def devices_text(self, i: int) -> str:
        """Each channel's state: ``meter read ok, battery read timeout, battery write ok``."""
        channels = (
            (Device.METER, Channel.READ),
            (Device.BATTERY, Channel.READ),
            (Device.BATTERY, Channel.WRITE),
        )
        states = [(d, ch, self.faults.get((i, d, ch))) for d, ch in channels]
        return ", ".join(
            f"{d.value} {ch.value} {'ok' if f is None else f.value}" for d, ch, f in states
        )
