"""The gateway's pure cores, without ROS or sockets: safety envelope, watchdog, plans, register
maps, hourly metering and the simulated device's physics."""

import math
import pathlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ems_core.plans import PlanBook, validate_plan
from ems_gateway.envelope import Limits, Watchdog, apply_envelope, hard_band
from ems_gateway.registers import (
    RegisterMapError,
    RegisterValueError,
    load_register_map,
    parse_register_map,
)
from ems_gateway.site import HourMeter, SiteConfigError, load_site

CONFIG = pathlib.Path(__file__).resolve().parents[1] / "src" / "ems_gateway" / "config"
LIMITS = Limits(
    max_charge_kw=5.0,
    max_discharge_kw=4.0,
    soc_min_kwh=0.64,
    soc_max_kwh=5.76,
    ramp_kw_per_s=2.0,
    efficiency=0.9,
)
anything = st.floats(allow_nan=True, allow_infinity=True)
finite = st.floats(-1e6, 1e6)


# -- envelope ------------------------------------------------------------------------------------
def test_envelope_passes_a_plan_inside_every_limit():
    d = apply_envelope(1.5, soc_kwh=3.0, previous_kw=1.0, dt_s=1.0, lookahead_h=0.1, limits=LIMITS)
    assert d.setpoint_kw == 1.5 and d.interventions == ()


@pytest.mark.parametrize(
    "request_kw, soc, previous, kind, expected",
    [
        (9.0, 3.0, 5.0, "power_limit", 5.0),  # above the charge rating
        (-9.0, 3.0, -4.0, "power_limit", -4.0),  # below the discharge rating
        (5.0, 5.70, 0.0, "soc_max", 0.6),  # (5.76 - 5.70) / 0.1 h
        (-4.0, 0.70, 0.0, "soc_min", -0.54),  # (0.70 - 0.64) * 0.9 / 0.1 h
        (5.0, 6.0, 0.0, "soc_max", 0.0),  # already above the bound: no charging at all
        (4.0, 3.0, 0.0, "ramp", 2.0),  # 2 kW/s for 1 s
    ],
)
def test_each_limit_intervenes_and_says_why(request_kw, soc, previous, kind, expected):
    d = apply_envelope(request_kw, soc, previous, 1.0, 0.1, LIMITS)
    assert kind in d.kinds
    assert d.setpoint_kw == pytest.approx(expected)
    reason = dict(d.interventions)[kind]
    assert "kW" in reason and ("SOC" in reason if kind.startswith("soc") else True)


def test_hard_limits_beat_the_ramp():
    """At the SOC bound the charge stops at once, even from 5 kW with a slow ramp."""
    d = apply_envelope(
        5.0, soc_kwh=5.76, previous_kw=5.0, dt_s=0.1, lookahead_h=0.1, limits=LIMITS
    )
    assert d.setpoint_kw == 0.0 and "soc_max" in d.kinds


def test_watchdog_and_invalid_requests_give_the_safe_setpoint():
    limits = Limits(5.0, 5.0, 0.5, 5.5, safe_kw=-1.0)
    d = apply_envelope(3.0, 3.0, 0.0, 10.0, 0.1, limits, watchdog="no plan for 12 s")
    assert d.setpoint_kw == -1.0 and d.interventions[0] == ("watchdog", "no plan for 12 s")
    d = apply_envelope(float("nan"), 3.0, 0.0, 10.0, 0.1, limits)
    assert d.setpoint_kw == -1.0 and d.kinds == ("invalid_request",)
    d = apply_envelope(3.0, float("nan"), 2.0, 10.0, 0.1, limits)  # unknown SOC: nothing but 0
    assert d.setpoint_kw == 0.0


def test_limits_are_checked_by_name():
    with pytest.raises(ValueError, match="soc_min_kwh, soc_max_kwh"):
        Limits(5.0, 5.0, 4.0, 3.0)
    with pytest.raises(ValueError, match="max_charge_kw"):
        Limits(-1.0, 5.0, 0.0, 3.0)
    with pytest.raises(ValueError, match="efficiency"):
        Limits(1.0, 1.0, 0.0, 1.0, efficiency=0.0)
    with pytest.raises(ValueError, match="watchdog_timeout_s"):
        Watchdog(0.0, 0.0)


limits_st = st.builds(
    lambda ch, dis, lo, span, ramp, eff, safe: Limits(ch, dis, lo, lo + span, ramp, eff, safe),
    st.floats(0, 50),
    st.floats(0, 50),
    st.floats(0, 20),
    st.floats(0, 20),
    st.one_of(st.just(math.inf), st.floats(0, 100)),
    st.floats(0.05, 1.0),
    st.floats(-100, 100),
)


@settings(max_examples=400, deadline=None)
@given(
    request=anything,
    soc=anything,
    previous=anything,
    dt=st.floats(0, 1e4),
    lookahead=st.floats(0, 10),
    limits=limits_st,
    watchdog=st.one_of(st.none(), st.just("expired")),
)
def test_output_is_always_inside_the_hard_limits(
    request, soc, previous, dt, lookahead, limits, watchdog
):
    """Whatever the plan, SOC reading, previous setpoint or elapsed time: a finite setpoint inside
    the power ratings that neither charges above soc_max nor discharges below soc_min."""
    out = apply_envelope(request, soc, previous, dt, lookahead, limits, watchdog).setpoint_kw
    assert math.isfinite(out)
    assert -limits.max_discharge_kw - 1e-9 <= out <= limits.max_charge_kw + 1e-9
    if not math.isfinite(soc):
        assert out == 0.0
        return
    if soc >= limits.soc_max_kwh:
        assert out <= 0.0
    if soc <= limits.soc_min_kwh:
        assert out >= 0.0
    if (
        lookahead > 0 and limits.soc_min_kwh <= soc <= limits.soc_max_kwh
    ):  # the projected SOC stays inside
        projected = soc + (out if out > 0 else out / limits.efficiency) * lookahead
        assert limits.soc_min_kwh - 1e-6 <= projected <= limits.soc_max_kwh + 1e-6


@settings(max_examples=300, deadline=None)
@given(
    request=finite,
    soc=st.floats(0, 40),
    previous=st.floats(-50, 50),
    dt=st.floats(0, 10),
    limits=limits_st,
)
def test_ramp_holds_whenever_the_hard_limits_allow_it(request, soc, previous, dt, limits):
    lo, hi = hard_band(soc, 0.1, limits)
    out = apply_envelope(request, soc, previous, dt, 0.1, limits).setpoint_kw
    step = limits.ramp_kw_per_s * dt
    if lo <= previous <= hi and math.isfinite(step):
        assert abs(out - previous) <= step + 1e-9
    assert lo - 1e-9 <= out <= hi + 1e-9


@settings(max_examples=100, deadline=None)
@given(requests=st.lists(anything, min_size=1, max_size=40), soc0=st.floats(0.64, 5.76))
def test_a_closed_loop_of_rogue_requests_never_leaves_the_soc_band(requests, soc0):
    """Integrate the setpoints over each lookahead:
    the SOC the battery would reach stays in bounds."""
    soc, prev, lookahead = soc0, 0.0, 0.05
    for r in requests:
        prev = apply_envelope(r, soc, prev, 1.0, lookahead, LIMITS).setpoint_kw
        soc += (
            prev * 0.95 if prev > 0 else prev / 0.95
        ) * lookahead  # a real efficiency above the limit's 0.9
        assert LIMITS.soc_min_kwh - 1e-6 <= soc <= LIMITS.soc_max_kwh + 1e-6


def test_watchdog_counts_from_the_last_covered_moment():
    w = Watchdog(5.0, now_s=100.0)
    assert w.check(104.0, covered=False) is None
    assert "for 6.0 s (limit 5 s)" in w.check(106.0, covered=False)
    assert w.check(107.0, covered=True) is None
    assert w.check(111.9, covered=False) is None and w.check(112.5, covered=False) is not None


# -- plans ---------------------------------------------------------------------------------------
def test_plans_commitment_and_fallback():
    book = PlanBook(2)
    assert book.lookup(10).energy_kwh is None and not book.lookup(10).committed
    book.add(validate_plan(10, 2, 3, "optimal", ["a", "b"], [1, 2, 3, 4, 5, 6], ["a", "b"]))
    found = book.lookup(11)
    assert found.energy_kwh.tolist() == [2.0, 5.0] and found.committed
    found = book.lookup(12)
    assert (
        found.energy_kwh.tolist() == [3.0, 6.0] and not found.committed
    )  # past its commitment: a fallback
    for step in (13, 9):
        assert book.lookup(step).energy_kwh is None and not book.lookup(step).committed
    book.add(validate_plan(8, 1, 3, "optimal", ["a", "b"], [0] * 6, ["a", "b"]))  # older: ignored
    assert book.latest.origin_step == 10


@pytest.mark.parametrize(
    "args, needle",
    [
        ((1, 1, 2, "Infeasible_Problem_Detected", ["a"], [0, 0]), "status"),
        ((1, 1, 2, "optimal", ["b"], [0, 0]), "building_ids"),
        ((1, 0, 2, "optimal", ["a"], [0, 0]), "commit_steps"),
        ((1, 1, 2, "optimal", ["a"], [0, 0, 0]), "energy_kwh: expected 1\\*2"),
        ((1, 1, 2, "optimal", ["a"], [0, float("inf")]), "energy_kwh: non-finite"),
    ],
)
def test_bad_plans_are_rejected_by_field(args, needle):
    with pytest.raises(ValueError, match=needle):
        validate_plan(*args, ["a"])


# -- register maps -------------------------------------------------------------------------------
def test_example_maps_load_and_round_trip():
    battery = load_register_map(CONFIG / "vendor_battery.yaml")
    meter = load_register_map(CONFIG / "vendor_meter.yaml")
    assert battery.model == "battery" and meter.model == "meter"
    assert battery.blocks() == [(40072, 17)]
    assert meter.blocks() == [
        (40087, 2),
        (40091, 1),
        (40107, 2),
        (40115, 2),
        (40123, 1),
        (40200, 5),
    ]
    words = {}
    sf = {"W_SF": 0, "SoC_SF": -1, "Wh_SF": 0, "Cap_SF": 0, "SoH_SF": -2, "Rte_SF": 1}
    for name, value in sf.items():
        words[battery.registers[name].address] = value & 0xFFFF
    values = {
        "capacity": 6.4,
        "max_charge_power": 5.0,
        "max_discharge_power": 5.0,
        "soc": 37.5,
        "state_of_health": 99.9,
        "power": -2.5,
        "charge_energy": 0.1234,
        "discharge_energy": 70.0,
        "setpoint": 1.2,
    }
    for reg in battery.registers.values():
        if reg.role:
            for i, w in enumerate(battery.encode(reg, values[reg.role], sf[reg.scale])):
                words[reg.address + i] = w
    got = battery.decode(words)
    assert got["soc"] == pytest.approx(37.5) and got["capacity"] == pytest.approx(6.4)
    assert got["power"] == pytest.approx(-2.5) and got["setpoint"] == pytest.approx(1.2)
    assert got["charge_energy"] == pytest.approx(0.123) and got[
        "discharge_energy"
    ] == pytest.approx(70.0)
    assert (
        words[battery.registers["PSet"].address] == 0xFFFF & -1200
    )  # the device counts discharge as +


@settings(max_examples=300, deadline=None)
@given(
    kind=st.sampled_from(["int16", "uint16", "int32", "uint32", "acc32"]),
    sf=st.integers(-4, 3),
    raw=st.integers(0, 0xFFFFFFFF),
)
def test_decoding_any_words_returns_a_checked_value_or_names_the_register(kind, sf, raw):
    regmap = parse_register_map(
        {
            "model": "meter",
            "registers": {
                "X": {
                    "address": 10,
                    "type": kind,
                    "scale": "SF",
                    "units": "Wh",
                    "role": "import_energy",
                    "min": 0,
                    "max": 1e6,
                },
                "SF": {"address": 12, "type": "sunssf"},
                "E": {"address": 13, "type": "acc32", "units": "kWh", "role": "export_energy"},
                "P": {"address": 15, "type": "acc32", "units": "kWh", "role": "pv_energy"},
            },
        }
    )
    size = 2 if kind in ("int32", "uint32", "acc32") else 1
    raw &= (1 << (16 * size)) - 1
    words = {10 + i: (raw >> (16 * (size - 1 - i))) & 0xFFFF for i in range(size)}
    words.update({11: 0, 12: sf & 0xFFFF, 13: 0, 14: 1, 15: 0, 16: 2})
    try:
        value = regmap.decode(words)["import_energy"]
    except RegisterValueError as exc:
        assert str(exc).startswith("X")
    else:
        assert 0.0 <= value <= 1e3 and math.isfinite(value)


@pytest.mark.parametrize(
    "words, needle",
    [
        ({40075: 0xFFFF}, "SoC: not implemented value 0xFFFF"),
        ({40075: 2500}, "SoC: 250 % outside [0, 100]"),
        ({40085: 0x8000}, "SoC_SF (scale factor of SoC): not implemented"),
        ({40085: 11}, "SoC_SF (scale factor of SoC): 11 outside -10..10"),
    ],
)
def test_garbage_registers_are_named(words, needle):
    battery = load_register_map(CONFIG / "vendor_battery.yaml")
    image = {a: 0 for a in range(40072, 40089)}
    image[40085] = 0xFFFF  # SoC_SF = -1
    image.update(words)
    with pytest.raises(
        RegisterValueError,
        match=needle.replace("[", "\\[").replace("(", "\\(").replace(")", "\\)"),
    ):
        battery.decode(image)


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda d: d.update(model="inverter"), "model: expected one of battery, meter"),
        (lambda d: d["registers"]["SoC"].update(type="float32"), "registers.SoC.type"),
        (
            lambda d: d["registers"]["SoC"].update(units="A"),
            "registers.SoC.units: expected one of",
        ),
        (
            lambda d: d["registers"]["SoC"].update(units="W"),
            "registers.SoC.units: role soc needs percent",
        ),
        (
            lambda d: d["registers"]["SoC"].update(scale="Nope"),
            "registers.SoC.scale: 'Nope' is not a sunssf",
        ),
        (
            lambda d: d["registers"]["SoC"].update(address=40074),
            "registers.SoC.address: 40074 overlaps DisChaRteMax",
        ),
        (
            lambda d: d["registers"]["SoC"].update(colour="red"),
            "registers.SoC.colour: unknown field",
        ),
        (
            lambda d: d["registers"]["PSet"].update(access="r"),
            "registers.PSet.access: the setpoint register must be rw",
        ),
        (lambda d: d["registers"].pop("WhCha"), "no register with role charge_energy"),
        (lambda d: d["registers"]["SoH"].update(role="soc"), "'soc' already given to SoC"),
    ],
)
def test_register_map_errors_name_the_field(edit, needle):
    import yaml

    doc = yaml.safe_load((CONFIG / "vendor_battery.yaml").read_text())
    edit(doc)
    with pytest.raises(RegisterMapError, match=needle.replace("(", "\\(")):
        parse_register_map(doc, "test.yaml")


def test_site_file_errors_name_the_field(tmp_path):
    import yaml

    good = {
        "buildings": [
            {
                "id": "Building_11",
                "meter": {
                    "host": "h",
                    "port": 502,
                    "unit_id": 1,
                    "register_map": str(CONFIG / "vendor_meter.yaml"),
                },
                "battery": {
                    "host": "h",
                    "port": 502,
                    "unit_id": 2,
                    "max_charge_kw": 5.0,
                    "max_discharge_kw": 5.0,
                    "register_map": str(CONFIG / "vendor_battery.yaml"),
                },
            }
        ]
    }
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(good))
    assert load_site(path)[0].battery.endpoint.unit_id == 2
    for edit, needle in [
        (lambda d: d["buildings"][0]["meter"].update(port=70000), "buildings[0].meter.port"),
        (
            lambda d: d["buildings"][0]["battery"].pop("max_charge_kw"),
            "buildings[0].battery.max_charge_kw",
        ),
        (
            lambda d: d["buildings"][0]["meter"].update(
                register_map=str(CONFIG / "vendor_battery.yaml")
            ),
            "is a battery map, not a meter map",
        ),
        (lambda d: d["buildings"].append(d["buildings"][0]), "duplicate building ids"),
    ]:
        doc = yaml.safe_load(yaml.safe_dump(good))
        edit(doc)
        path.write_text(yaml.safe_dump(doc))
        with pytest.raises(SiteConfigError, match=needle.replace("[", "\\[").replace("]", "\\]")):
            load_site(path)
    assert (
        load_site(CONFIG / "devices.yaml")[0].building_id == "Building_11"
    )  # the shipped example


# -- hourly metering -----------------------------------------------------------------------------
def _readings(imp, exp, pv, ch, dis, soc=50.0):
    meter = {"import_energy": imp, "export_energy": exp, "pv_energy": pv}
    battery = {
        "charge_energy": ch,
        "discharge_energy": dis,
        "soc": soc,
        "capacity": 6.4,
        "state_of_health": 100.0,
        "max_charge_power": 5.0,
    }
    return meter, battery


def test_hour_meter_differences_counters_and_holds_through_outages():
    m = HourMeter()
    assert m.close_hour(10, *_readings(100, 50, 20, 5, 5))[0] is None  # the baseline
    h, stale, _ = m.close_hour(11, *_readings(101.5, 50.2, 20.9, 5.6, 5.0))
    assert h.net_consumption_kwh == pytest.approx(1.3) and h.solar_generation_kwh == pytest.approx(
        0.9
    )
    assert h.battery_energy_kwh == pytest.approx(0.6)
    assert h.non_shiftable_load_kwh == pytest.approx(
        1.3 - 0.6 + 0.9
    ) and h.soc_kwh == pytest.approx(3.2)
    assert stale == []
    h2, stale, _ = m.close_hour(12, None, None)  # both devices down: the last hour, marked stale
    assert h2 == h and "soc_kwh" in stale and "net_consumption_kwh" in stale
    h3, stale, notes = m.close_hour(14, *_readings(104.5, 50.2, 21.9, 5.6, 5.6, soc=40.0))
    assert (
        stale == []
        and h3.net_consumption_kwh == pytest.approx(1.0)
        and "mean of the 3 hours" in notes[0][1]
    )
    _, stale, notes = m.close_hour(15, *_readings(0, 0, 0, 0, 0))  # a device reset its counters
    assert notes[0][0] == "register_rejected" and "went backwards" in notes[0][1]
    assert "battery_energy_kwh" in stale and "soc_kwh" not in stale


# -- the simulated device's physics --------------------------------------------------------------
def test_sim_device_substeps_match_hourly_battery_physics():
    """Split into substeps (the rating scaled to the step) the battery applies what one CityLearn
    hour does at constant power, and the meter's counters balance."""
    from ems_gateway.sim_device import SiteSimulator
    from ems_sim.battery import Battery
    from ems_sim.dataset import BatterySpec

    spec = BatterySpec(6.4, 5.0, 0.9, 1e-5, 0.0)
    sim = SiteSimulator(
        np.full(8760, 1.0), np.full(8760, 0.25), spec, 0.0, 100, 10.0, 20, soc0_kwh=1.0
    )
    sim.setpoint_kw = 2.0
    sim.advance(10.0)  # one hour
    hourly = Battery(6.4, 5.0, 0.9, 1e-5, 0.0, 1.0)
    applied = hourly.charge(2.0)
    assert sim.battery.soc_kwh == pytest.approx(hourly.soc_kwh, rel=1e-9)
    assert sim.counters.charge_kwh == pytest.approx(applied, rel=1e-9)
    c = sim.counters
    assert c.import_kwh - c.export_kwh == pytest.approx(1.0 - 0.25 + applied)
    assert sim.done == 20 and not sim.advance(10.0)
