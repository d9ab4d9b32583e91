"""The gateway's pure controller (ems_gateway.controller), tick by tick, with hand-computed cases.

No devices, no ROS: readings are dicts as ModbusDevice.read() returns them (or its DeviceError),
plans come from ems_core.plans.PlanBook, and time is an argument.
"""

import math

import numpy as np
import pytest

from ems_core.plans import PlanBook, validate_plan
from ems_gateway.controller import Battery, ControlConfig, Controller, EventKind, HourClock, Write
from ems_gateway.devices import DeviceError, Fault

STEP = 100
# 10 kWh at 50 %: 5 kWh, far from the SOC band [1, 9] kWh over the 2 s lookahead
GOOD = {"soc": 50.0, "capacity": 10.0, "max_charge_power": 5.0, "max_discharge_power": 5.0}


def controller(**config) -> Controller:
    cfg = dict(period_s=3600.0, tick_s=1.0, ramp_kw_per_s=0.5, watchdog_timeout_s=10.0)
    return Controller(
        [Battery("B1", 5.0, 5.0, 0.9)], ControlConfig(**{**cfg, **config}), 0.0, STEP
    )


def offline(waiting=False) -> DeviceError:
    return DeviceError(Fault.OFFLINE, "B1/battery: cannot connect", waiting=waiting)


def plan(kw: float, origin=STEP, commit=1, horizon=3) -> PlanBook:
    book = PlanBook(1)
    book.add(validate_plan(origin, commit, horizon, "optimal", ["B1"], [kw] * horizon, ["B1"]))
    return book


def tick(c: Controller, t: float, book: PlanBook, reading=GOOD, accept=True):
    """One tick; each write accepted (or refused with ``accept`` an error): (kW written, kinds)."""
    out = c.tick(t, book.lookup(c.step), [reading])
    events = list(out.events)
    for w in out.writes:
        events += c.written(w, t, None if accept is True else accept)
    kw = out.writes[0].kw if out.writes else None
    return kw, [e.kind for e in events]


def test_ramp_limits_the_setpoint_across_ticks_and_after_a_gap():
    c = controller()
    book = plan(1.8)
    # 0.5 kW/s, one write per 1 s tick: 0 -> 0.5 -> 1.0 -> 1.5 -> 1.8 (reached)
    assert tick(c, 0.0, book) == (0.5, [EventKind.RAMP])  # first write: one tick's worth
    assert tick(c, 1.0, book) == (1.0, [])  # the same intervention, the same hour: no new event
    assert tick(c, 2.0, book) == (1.5, [])
    assert tick(c, 3.0, book) == (1.8, [])
    # 10 s without a tick: still one tick's worth (0.5 kW), not 5 kW
    assert tick(c, 13.0, plan(-1.0)) == (1.3, [EventKind.RAMP])
    assert c.setpoint[0] == pytest.approx(1.3) and c.requested[0] == -1.0


def test_a_refused_write_does_not_count_for_the_ramp_and_is_reported_once():
    c = controller()
    book = plan(1.8)
    refused = DeviceError(Fault.EXCEPTION, "B1/battery: write WSet: Modbus exception 4")
    assert tick(c, 0.0, book, accept=refused) == (0.5, [EventKind.RAMP, EventKind.WRITE_REFUSED])
    assert c.setpoint[0] == 0.0
    assert tick(c, 1.0, book, accept=refused) == (0.5, [])  # from 0 again; refused again: no event
    kw, kinds = tick(c, 2.0, book)
    assert kw == 0.5 and kinds == [EventKind.DEVICE_RECOVERED] and c.setpoint[0] == 0.5


def test_no_plan_holds_the_setpoint_within_the_watchdog_then_the_safe_setpoint():
    c = controller(ramp_kw_per_s=math.inf, safe_kw=0.3)
    assert tick(c, 0.0, plan(2.0)) == (2.0, [])  # a committed plan: the watchdog is fed at t=0
    nothing = PlanBook(1)
    assert tick(c, 5.0, nothing) == (2.0, [])  # no plan: hold 2 kW within the 10 s
    assert tick(c, 10.0, nothing) == (2.0, [])  # 10 s is still within
    kw, kinds = tick(c, 10.5, nothing)
    assert kw == 0.3 and kinds == [EventKind.WATCHDOG]  # expired: the safe setpoint
    assert math.isnan(c.requested[0])
    assert tick(c, 11.0, nothing) == (0.3, [])  # reported once an hour while it lasts
    c.close_hour(STEP + 1, [offline()], [GOOD])  # a new hour (its counters: not this test's)
    assert tick(c, 12.0, nothing) == (0.3, [EventKind.WATCHDOG])
    assert tick(c, 13.0, plan(1.0, origin=STEP + 1)) == (1.0, [])  # a plan covers now again


def test_a_plan_past_its_commitment_gives_energy_but_does_not_feed_the_watchdog():
    c = controller(ramp_kw_per_s=math.inf)
    book = plan(2.0, origin=STEP - 1, commit=1)  # hour STEP is past its commitment
    assert tick(c, 5.0, book) == (2.0, [])
    assert tick(c, 11.0, book) == (0.0, [EventKind.WATCHDOG])


def test_garbage_reading_gets_the_safe_setpoint_at_zero_and_nothing_computed_from_it():
    c = controller(ramp_kw_per_s=math.inf, safe_kw=0.3)
    assert tick(c, 0.0, plan(2.0)) == (2.0, [])
    garbage = DeviceError(Fault.GARBAGE, "B1/battery: rejected register SoC: 250 %")
    out = c.tick(1.0, plan(2.0).lookup(STEP), [garbage])
    assert out.writes == (Write(0, 0.0),)  # SOC unknown: only 0 kW, whatever plan or safe_kw
    rejected = [e for e in out.events if e.kind is EventKind.REGISTER_REJECTED]
    assert len(rejected) == 1 and "250 %" in rejected[0].reason and math.isnan(c.soc[0])
    c.written(out.writes[0], 1.0)
    assert tick(c, 2.0, plan(2.0), reading=garbage)[1] == []  # the same fault: no new event
    assert tick(c, 3.0, plan(2.0)) == (2.0, [EventKind.DEVICE_RECOVERED])
    assert c.soc[0] == 5.0


def test_device_fault_events_only_when_the_state_changes():
    c = controller()
    book = plan(0.0)
    timeout = DeviceError(Fault.TIMEOUT, "B1/battery: read: timeout")
    sequence = [
        (offline(), [EventKind.DEVICE_OFFLINE]),
        (offline(True), []),
        (offline(), []),
        (GOOD, [EventKind.DEVICE_RECOVERED]),
        (timeout, [EventKind.DEVICE_TIMEOUT]),
        (offline(True), []),  # waiting out the backoff after a timeout: the same outage
        (timeout, []),
        (GOOD, [EventKind.DEVICE_RECOVERED]),
        (GOOD, []),
    ]
    for t, (reading, kinds) in enumerate(sequence):
        kw, got = tick(c, float(t), book, reading=reading)
        assert got == kinds, (t, got)
        assert (kw is None) == isinstance(reading, DeviceError)  # unreachable: nothing written
    assert c.faults == {}


def test_hour_boundary_values_status_and_stale_fields():
    c = controller()
    meter = {"import_energy": 100.0, "export_energy": 10.0, "pv_energy": 20.0}
    battery = {**GOOD, "charge_energy": 50.0, "discharge_energy": 40.0}
    first = c.close_hour(STEP + 1, [meter], [battery])
    assert first.hours is None and first.reports == ()  # the counters' baseline only
    meter = {"import_energy": 101.5, "export_energy": 10.2, "pv_energy": 21.0}
    battery = {**battery, "charge_energy": 50.8}
    b = c.close_hour(STEP + 2, [meter], [battery])
    h = b.hours[0]
    assert h.net_consumption_kwh == pytest.approx(1.3)  # import 1.5 - export 0.2
    assert h.battery_energy_kwh == pytest.approx(0.8) and h.soc_kwh == 5.0
    assert h.non_shiftable_load_kwh == pytest.approx(1.5)  # net - battery + PV: 1.3 - 0.8 + 1.0
    assert [e.kind for e in b.reports] == [EventKind.STATUS]
    assert b.reports[0].reason == (
        "hour 101: battery +0.800 kWh, net +1.300 kWh, SOC 5.000 kWh; "
        "meter read ok, battery read ok, battery write ok"
    )
    assert not b.reports[0].log and c.step == STEP + 2
    garbage = DeviceError(Fault.GARBAGE, "B1/battery: rejected register SoC: 250 %")
    b = c.close_hour(STEP + 3, [meter], [garbage])
    assert [e.kind for e in b.events] == [EventKind.REGISTER_REJECTED]
    assert [e.kind for e in b.reports] == [EventKind.STALE_DATA, EventKind.STATUS]
    assert "battery read garbage" in b.reports[1].reason
    assert "soc_kwh" in b.reports[0].stale_fields and b.hours[0].soc_kwh == 5.0  # held over


def test_safe_writes_when_stopping():
    c = controller(safe_kw=0.3)
    assert c.safe_writes() == (Write(0, 0.0, shutdown=True),)  # SOC never read: 0 kW
    tick(c, 0.0, plan(1.0))
    (w,) = c.safe_writes()
    assert w == Write(0, 0.3, shutdown=True)
    events = c.written(w, 1.0)
    assert [e.kind for e in events] == [EventKind.SAFE_SHUTDOWN] and not events[0].log
    assert c.setpoint[0] == 0.3
    refused = DeviceError(Fault.EXCEPTION, "refused")
    assert [e.kind for e in c.written(w, 2.0, refused)] == [EventKind.WRITE_REFUSED]


def test_event_kinds_keep_their_wire_strings():
    assert EventKind("soc_max") is EventKind.SOC_MAX
    assert {k.value for k in EventKind} >= {
        "watchdog",
        "power_limit",
        "ramp",
        "soc_max",
        "soc_min",
        "plan_rejected",
        "device_offline",
        "device_timeout",
        "write_refused",
        "register_rejected",
        "device_recovered",
        "stale_data",
        "status",
        "safe_shutdown",
    }


@pytest.mark.parametrize(
    "change, needle",
    [
        (dict(tick_s=0.0), "control_period_s: must be > 0"),
        (dict(soc_min_frac=0.8, soc_max_frac=0.2), "soc_min_frac, soc_max_frac"),
        (dict(watchdog_timeout_s=-1.0), "watchdog_timeout_s: must be > 0"),
        (dict(safe_kw=float("nan")), "safe_setpoint_kw: must be finite"),
        (dict(ramp_kw_per_s=-1.0), "ramp_kw_per_s: must be >= 0"),
    ],
)
def test_config_errors_name_the_parameter(change, needle):
    with pytest.raises(ValueError, match=needle):
        ControlConfig(**change)


def test_hour_clock():
    clock = HourClock(1000.0, 2000, 2.0)
    assert clock.step_at(1000.0) == 2000 and clock.step_at(1003.9) == 2001
    assert clock.step_at(999.0) == 1999
    assert clock.hour_start(2002) == 1004.0
    assert clock.current(900.0) == 1999  # before the epoch: the hour before it, not earlier
    assert np.isclose(ControlConfig(period_s=2.0, tick_s=0.1).lookahead_h, 0.1)
