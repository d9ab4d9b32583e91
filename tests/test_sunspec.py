"""SunSpec as the standard defines it: our client against pysunspec2's, on a real Modbus server.

The simulated devices (ems_gateway.sunspec_sim) serve register spaces built from the official
model definitions over Modbus TCP on loopback; pysunspec2's own client
(SunSpecModbusClientDeviceTCP) scans them and reads every point as the independent reference for
what ems_gateway.sunspec decodes. Control (124, 704) is written and read back on the wire, and the
device-side revert timers are shown to act when the writer is SIGKILLed.
"""

import asyncio
import json
import math
import os
import pathlib
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from sunspec2 import mb as ref_mb
from sunspec2.modbus.client import SunSpecModbusClientDeviceTCP

from ems_gateway import sunspec
from ems_gateway import sunspec_sim as ss
from ems_gateway.devices import DeviceError, Endpoint, Fault
from ems_gateway.sim_device import SiteSimulator
from ems_gateway.sunspec import SunSpecDevice

ROOT = pathlib.Path(__file__).resolve().parents[1]
SUPPORTED = (1, 124, 201, 202, 203, 204, 701, 704, 713, 802)
METER, BATTERY, CONTROL = 1, 2, 250


@pytest.fixture(scope="module")
def phase():
    from ems_sim.dataset import load_phase

    return load_phase("3", ["11"])


def make_site(phase, hours_done=3.0, period=3600.0, soc0=3.2, **kw):
    """A site whose physics has run ``hours_done`` hours (counters not at zero) on slow time."""
    sim = SiteSimulator(
        phase.non_shiftable_load_kwh[:, 0],
        phase.solar_generation_kwh[:, 0],
        phase.batteries[0],
        time.time() - hours_done * period,
        2000,
        period,
        kw.pop("substeps", 60),
        soc0,
    )
    site = ss.SunSpecSite(sim, building=phase.building_ids[0], **kw)
    site.tick()
    site.refresh()
    return site


class Server:
    """A SunSpecSite served over Modbus TCP on loopback from a thread of this process."""

    def __init__(self, site):
        self.site = site
        self.args = ss.parse_args(["--port", "0", "--control-unit", str(CONTROL)])
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self.ready.wait(10), "server did not start"

    def _run(self):
        asyncio.set_event_loop(self.loop)
        self.stop = asyncio.Event()

        def ready(port):
            self.port = port
            self.ready.set()

        self.loop.run_until_complete(ss.serve(self.args, self.site, ready, self.stop))

    def close(self):
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(5)


@pytest.fixture
def serve():
    servers = []

    def start(site):
        servers.append(Server(site))
        return servers[-1]

    yield start
    for s in servers:
        s.close()


def reference(port, unit):
    """pysunspec2's view: scanned device (every model read)."""
    d = SunSpecModbusClientDeviceTCP(slave_id=unit, ipaddr="127.0.0.1", ipport=port, timeout=2)
    d.scan()
    return d


def ref_points(model):
    """pysunspec2 model -> {point name (Group.Point for groups): point}."""
    out = dict(model.points)
    for gname, g in model.groups.items():
        for i, inst in enumerate(g if isinstance(g, list) else [g]):
            name = f"{gname}[{i}]" if isinstance(g, list) else gname
            for pname, p in inst.points.items():
                out[f"{name}.{pname}"] = p
    return out


def device(port, unit, kind, **kw):
    return SunSpecDevice(f"test/{kind}", Endpoint("127.0.0.1", port, unit), kind, **kw)


def same(a, b):
    if isinstance(a, float) or isinstance(b, float):
        return a is not None and b is not None and math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)
    return a == b


# -- definitions and types --------------------------------------------------------------------
@pytest.mark.parametrize("mid", SUPPORTED)
def test_definitions_offsets_and_types_match_pysunspec2(mid, phase, serve):
    """Each supported model's point offsets, sizes, types and scale-factor points as pysunspec2
    lays them out on a device that holds the model.
    """
    meter = mid if mid in (201, 202, 203, 204) else 203
    site = make_site(phase, meter_model=meter)
    srv = serve(site)
    unit = METER if mid in (201, 202, 203, 204) or mid == 1 else BATTERY
    ref = reference(srv.port, unit)
    (model,) = ref.models[mid]
    ours = sunspec.model_def(mid)
    theirs = ref_points(model)
    assert set(ours.points) == set(theirs)
    for name, p in ours.points.items():
        r = theirs[name]
        assert (p.offset, p.size, p.type, p.sf) == (
            r.offset,
            r.len,
            r.pdef["type"],
            r.pdef.get("sf"),
        ), name
    assert model.len == ours.length  # L as pysunspec2 reads it from the device


def _samples(t):
    size = sunspec.SIZES.get(t, 8)
    bits = 16 * size
    if t in ("int16", "int32", "int64"):
        return [-(1 << (bits - 1)) + 1, -1, 0, 1, (1 << (bits - 1)) - 1]
    if t == "sunssf":
        return [-10, -3, 0, 3, 10]
    if t in ("float32",):
        return [-1.5, 0.0, 3.25, 1e10]
    if t in ("acc16", "acc32", "acc64"):
        return [1, 12345, (1 << bits) - 1]
    return [0, 1, 12345 % (1 << bits), (1 << bits) - 2]


TYPES = [
    "int16", "uint16", "count", "acc16", "enum16", "bitfield16", "sunssf", "int32",
    "uint32", "acc32", "enum32", "bitfield32", "int64", "uint64", "acc64", "float32",
]  # fmt: skip


@pytest.mark.parametrize("t", TYPES)
def test_type_round_trip_and_sentinel_against_pysunspec2(t):
    """encode -> words -> pysunspec2's decoder gives the value back; the "not implemented" value
    is None for us and not implemented for pysunspec2.
    """
    p = sunspec.PointDef("P", 0, t, sunspec.SIZES[t])
    info = ref_mb.point_type_info[t]
    for v in _samples(t):
        words = sunspec.encode(p, v)
        data = b"".join(w.to_bytes(2, "big") for w in words)
        assert sunspec.decode(p, words) == v
        assert info.data_to(data) == v
        assert info.is_impl(v)
        assert info.to_data(v, 2 * p.size) == data  # and pysunspec2 encodes it the same
    words = sunspec.encode(p, None)
    data = b"".join(w.to_bytes(2, "big") for w in words)
    assert sunspec.decode(p, words) is None
    assert not info.is_impl(info.data_to(data))


def test_string_and_pad_round_trip():
    p = sunspec.PointDef("Mn", 2, "string", 16)
    words = sunspec.encode(p, "Manufacturer ÄÖ")
    assert sunspec.decode(p, words) == "Manufacturer ÄÖ"
    assert ref_mb.data_to_str(b"".join(w.to_bytes(2, "big") for w in words)) == "Manufacturer ÄÖ"
    assert sunspec.decode(p, sunspec.encode(p, None)) is None  # all zero: not implemented
    with pytest.raises(ValueError):
        sunspec.encode(p, "x" * 33)
    pad = sunspec.PointDef("Pad", 0, "pad", 1)
    assert sunspec.decode(pad, [0x8000]) is None
    with pytest.raises(ValueError):
        sunspec.encode(sunspec.PointDef("W", 0, "int16", 1), 40000)


# -- every point on the wire, pysunspec2 as the reference ---------------------------------------
@pytest.mark.parametrize("meter", [201, 202, 203, 204])
def test_every_point_of_every_model_matches_pysunspec2(meter, phase, serve):
    srv = serve(make_site(phase, meter_model=meter))
    checked = nones = 0
    for unit, expect in ((METER, {1, meter, 701}), (BATTERY, {1, 124, 802, 713, 701, 704})):
        ref = reference(srv.port, unit)
        reader = sunspec.Reader(
            sunspec.ModbusDevice("t", Endpoint("127.0.0.1", srv.port, unit), None, 2.0)
        )
        found = sunspec.discover(reader)
        assert {m.id for m in found.models} == expect
        for m in found.models:
            (rmodel,) = ref.models[m.id]
            assert rmodel.model_addr == m.address and rmodel.len == m.length
            ours = sunspec.read_model(reader, m)
            for name, rp in ref_points(rmodel).items():
                if rp.pdef["type"] == "pad":  # pysunspec2 reads a pad's 0x8000 as the number
                    continue
                assert same(ours[name], rp.cvalue) or ours[name] is rp.cvalue is None, (
                    m.id,
                    name,
                    ours[name],
                    rp.cvalue,
                )
                checked += 1
                nones += ours[name] is None
        reader.device.close()
    assert checked > 350
    assert nones > 50  # the sim leaves optional points unimplemented: both read them as None


def test_a_repeating_group_matches_pysunspec2(phase, serve):
    """Model 160 (MPPT, a repeating "module" group counted by N) on the battery inverter: every
    point of every instance as pysunspec2 reads it; the battery's roles are unaffected.
    """
    site = make_site(phase, battery_models=(124, ("repeat", 160, 3), 802, 713, 701, 704))
    srv = serve(site)
    (rmodel,) = reference(srv.port, BATTERY).models[160]
    assert len(rmodel.groups["module"]) == 3 and rmodel.N.value == 3
    reader = sunspec.Reader(
        sunspec.ModbusDevice("t", Endpoint("127.0.0.1", srv.port, BATTERY), None, 2.0)
    )
    found = sunspec.discover(reader)
    m = found.find(160)
    assert m.length == sunspec.model_def(160).length + 3 * 20
    ours = sunspec.read_model(reader, m)
    theirs = ref_points(rmodel)
    assert set(ours) == set(theirs) and "module[2].DCWH" in ours
    for name, rp in theirs.items():
        assert same(ours[name], rp.cvalue) or ours[name] is rp.cvalue is None, name
    assert device(srv.port, BATTERY, "battery").read()["capacity"] == pytest.approx(6.4)


def test_roles_equal_the_physics_and_pysunspec2(phase, serve):
    site = make_site(phase)
    srv = serve(site)
    meter = device(srv.port, METER, "meter").read()
    battery = device(srv.port, BATTERY, "battery").read()
    mv, bv = site.sim.meter_values(), site.sim.battery_values()
    for role in ("import_energy", "export_energy", "pv_energy"):
        assert meter[role] == pytest.approx(mv[role], abs=1e-3)
    assert meter["power"] == pytest.approx(mv["power"], abs=1e-3)
    for role in ("capacity", "max_charge_power", "max_discharge_power"):
        assert battery[role] == pytest.approx(bv[role], abs=1e-3)
    for role in ("charge_energy", "discharge_energy"):
        assert battery[role] == pytest.approx(bv[role], abs=1e-3)
    assert battery["soc"] == pytest.approx(bv["soc"], abs=0.1)
    ref = reference(srv.port, BATTERY)
    ref_soc = ref.models[802][0].SoC.cvalue * 100 / ref.models[802][0].SoH.cvalue
    assert battery["soc"] == pytest.approx(ref_soc, abs=1e-9)
    assert battery["charge_energy"] == pytest.approx(ref.models[701][0].TotWhAbs.cvalue / 1e3)
    ref_m = reference(srv.port, METER)
    assert meter["import_energy"] == pytest.approx(ref_m.models[203][0].TotWhImp.cvalue / 1e3)
    assert meter["pv_energy"] == pytest.approx(ref_m.models[701][0].TotWhInj.cvalue / 1e3)


def test_802_soc_is_of_the_nameplate_and_713_of_what_is_left(phase, serve):
    """A degraded battery: 802's SoC is in % of WHRtg, 713's (WHAvail = WHRtg SoC SoH) of the
    capacity left; both give the gateway the same SOC in kWh.
    """
    from ems_gateway.site import battery_state

    site = make_site(phase)
    site.sim.battery.capacity_kwh = 0.8 * site.sim.spec.capacity_kwh
    site.sim.battery.soc_kwh = 2.56
    site.refresh()
    srv = serve(site)
    via802 = device(srv.port, BATTERY, "battery").read()
    site2 = make_site(phase, battery_models=(124, 713, 701))
    site2.sim.battery.capacity_kwh = 0.8 * site2.sim.spec.capacity_kwh
    site2.sim.battery.soc_kwh = 2.56
    srv2 = serve(site2)
    via713 = device(srv2.port, BATTERY, "battery").read()
    assert via802["state_of_health"] == pytest.approx(80.0)
    assert battery_state(via802)[0] == pytest.approx(2.56, abs=0.01)
    assert battery_state(via713)[0] == pytest.approx(2.56, abs=0.01)
    ref = reference(srv.port, BATTERY).models[802][0]
    assert ref.SoC.cvalue * ref.WHRtg.cvalue / 100 / 1e3 == pytest.approx(2.56, abs=0.01)


# -- scale factors --------------------------------------------------------------------------------
@pytest.mark.parametrize("sf", [-3, -2, -1, 0, 1, 2, 3])
def test_scale_factors_minus3_to_plus3(sf, phase, serve):
    """A point (203 VA, int16) and a role (import_energy, acc32) with scale factors -3..+3."""
    site = make_site(phase)
    site.meter.set_raw(203, "VA", -12345)
    site.set_sf(site.meter, 203, "VA_SF", sf)
    site.set_sf(site.meter, 203, "TotWh_SF", sf)
    srv = serve(site)
    ref = reference(srv.port, METER).models[203][0]
    reader = sunspec.Reader(
        sunspec.ModbusDevice("t", Endpoint("127.0.0.1", srv.port, METER), None, 2.0)
    )
    ours = sunspec.read_model(reader, sunspec.discover(reader).find(203))
    assert ref.VA_SF.value == sf and ref.TotWh_SF.value == sf
    assert ours["VA"] == pytest.approx(-12345 * 10.0**sf)
    assert ref.VA.cvalue == pytest.approx(-12345 * 10.0**sf)
    roles = device(srv.port, METER, "meter").read()
    raw_wh = site.meter.raw(203, "TotWhImp")
    assert roles["import_energy"] == pytest.approx(raw_wh * 10.0**sf / 1e3)
    assert roles["import_energy"] == pytest.approx(
        site.sim.meter_values()["import_energy"], abs=0.5 * 10.0**sf / 1e3 + 1e-9
    )
    assert ref.TotWhImp.cvalue / 1e3 == pytest.approx(roles["import_energy"])


def test_a_device_that_changes_its_scale_factors_is_followed(phase, serve):
    """Between two reads the device shifts every scale factor by +2 (the control unit): the raw
    values are 100 times smaller, the values read stay the physics' (a cached SF would be 100x
    off).
    """
    site = make_site(phase)
    srv = serve(site)
    meter, battery = device(srv.port, METER, "meter"), device(srv.port, BATTERY, "battery")
    before_raw = site.meter.raw(203, "TotWhImp")
    first = meter.read(), battery.read()
    from pymodbus.client import ModbusTcpClient

    c = ModbusTcpClient("127.0.0.1", port=srv.port)
    assert c.connect()
    assert not c.write_registers(0, [2], device_id=CONTROL).isError()
    c.close()
    second = meter.read(), battery.read()
    assert site.meter.raw(203, "TotWh_SF") == 2
    assert site.meter.raw(203, "TotWhImp") == pytest.approx(before_raw / 100, abs=1)
    for a, b in zip(first, second):
        for role in ("import_energy", "export_energy", "pv_energy", "capacity", "soc"):
            if role in a:
                assert b[role] == pytest.approx(a[role], abs=0.1 + 0.01 * abs(a[role])), role
    ref = reference(srv.port, METER).models[203][0]
    assert ref.TotWh_SF.value == 2
    assert ref.TotWhImp.cvalue / 1e3 == pytest.approx(second[0]["import_energy"])


def test_a_scale_factor_not_implemented_is_rejected_not_read_raw(phase, serve):
    """pysunspec2 returns the raw value when the point's scale factor is "not implemented"; we
    read the point as unusable and the device read fails naming the role.
    """
    site = make_site(phase)
    site.set_sf(site.meter, 203, "TotWh_SF", None)
    srv = serve(site)
    ref = reference(srv.port, METER).models[203][0]
    assert ref.TotWh_SF.value is None
    assert ref.TotWhImp.cvalue == site.meter.raw(203, "TotWhImp")  # raw, unscaled
    with pytest.raises(DeviceError) as err:
        device(srv.port, METER, "meter").read()
    assert err.value.kind is Fault.GARBAGE and "import_energy" in str(err.value)


def test_accumulators_at_zero_are_not_implemented_and_read_as_zero(phase, serve):
    """The standard's "not implemented" for an accumulator is 0, which is also what a new meter
    counts: pysunspec2 reads None, the gateway 0 kWh (it only uses differences).
    """
    site = make_site(phase, hours_done=0.0)
    srv = serve(site)
    ref = reference(srv.port, METER)
    assert ref.models[203][0].TotWhImp.cvalue is None  # acc32 at 0
    assert ref.models[701][0].TotWhInj.cvalue == 0  # 701's counters are uint64: 0 is a value
    meter = device(srv.port, METER, "meter").read()
    assert meter["import_energy"] == 0.0 and meter["export_energy"] == 0.0


# -- the chain ------------------------------------------------------------------------------------
@pytest.mark.parametrize("base", [0, 50000])
def test_other_base_addresses(base, phase, serve):
    srv = serve(make_site(phase, base=base))
    ref = reference(srv.port, BATTERY)
    assert ref.base_addr == base
    dev = device(srv.port, BATTERY, "battery")
    assert dev.read()["capacity"] == pytest.approx(6.4)
    assert dev.discovery.base == base
    assert dev.discovery.find(802).address == ref.models[802][0].model_addr


def test_unknown_models_in_the_chain_are_skipped(phase, serve):
    site = make_site(phase, unknown=(64110, 65000, 64999))
    srv = serve(site)
    ref = reference(srv.port, BATTERY)
    dev = device(srv.port, BATTERY, "battery")
    values = dev.read()
    ids = [m.id for m in dev.discovery.models]
    assert ids == [1, 124, 64110, 802, 65000, 713, 64999, 701, 704]
    assert sum("unknown model" in n for n in dev.discovery.notes) == 3
    for mid in (124, 802, 713, 701, 704):
        assert dev.discovery.find(mid).address == ref.models[mid][0].model_addr
    assert values["capacity"] == pytest.approx(6.4)
    assert device(srv.port, METER, "meter").read()["pv_energy"] > 0


def test_a_truncated_chain_keeps_what_it_found(phase, serve):
    srv = serve(make_site(phase, truncate=True))
    dev = device(srv.port, BATTERY, "battery")
    values = dev.read()
    assert [m.id for m in dev.discovery.models] == [1, 124, 802, 713, 701, 704]
    assert any("truncated chain" in n for n in dev.discovery.notes)
    assert values["soc"] > 0


def test_a_model_answering_illegal_address(phase, serve):
    """The chain lists 802 but reading it answers "illegal address": the battery falls back to
    713 (the same SOC); when 701 (the counters) is the one, the read fails naming it.
    """
    site = make_site(phase, illegal=802)
    srv = serve(site)
    notes = []
    dev = device(srv.port, BATTERY, "battery", log=notes.append)
    values = dev.read()
    assert 802 in dev.unreadable and any("802 listed but unreadable" in n for n in notes)
    assert values["soc"] == pytest.approx(site.sim.battery_values()["soc"], abs=0.1)
    site.illegal = 701
    with pytest.raises(DeviceError) as err:
        dev.read()
    assert err.value.kind is Fault.GARBAGE
    assert "charge_energy" in str(err.value) and "model 701 unreadable" in str(err.value)


def test_not_sunspec_and_missing_models(phase, serve):
    srv = serve(make_site(phase, sunspec=False))
    with pytest.raises(DeviceError) as err:
        device(srv.port, BATTERY, "battery").read()
    assert err.value.kind is Fault.GARBAGE and "no SunSpec marker" in str(err.value)
    srv2 = serve(make_site(phase, battery_models=(802, 701)))
    with pytest.raises(DeviceError) as err:
        device(srv2.port, BATTERY, "battery", control="704").read()
    assert "control model 704" in str(err.value)


def test_offline_and_backoff_like_modbus_device():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dev = device(port, BATTERY, "battery", backoff_min_s=5.0)
    with pytest.raises(DeviceError) as err:
        dev.read()
    assert err.value.kind is Fault.OFFLINE and not err.value.waiting
    with pytest.raises(DeviceError) as err:
        dev.write_role("setpoint", 1.0)
    assert err.value.kind is Fault.OFFLINE and err.value.waiting


def test_wrong_unit_is_a_timeout(phase, serve):
    srv = serve(make_site(phase))
    dev = device(srv.port, 77, "meter", timeout_s=0.3)
    with pytest.raises(DeviceError) as err:
        dev.read()
    assert err.value.kind is Fault.TIMEOUT


# -- control --------------------------------------------------------------------------------------
@pytest.mark.parametrize("control", ["124", "704"])
def test_control_write_read_back_by_pysunspec2_and_physics(control, phase, serve):
    site = make_site(phase, period=20.0, substeps=20)  # a substep each second
    srv = serve(site)
    dev = device(srv.port, BATTERY, "battery", control=control, revert_s=30)
    for kw in (2.5, -1.25, 0.0, 5.0):
        dev.write_role("setpoint", kw)
        assert site.sim.setpoint_kw == pytest.approx(kw, abs=0.01)
        assert dev.read()["setpoint"] == pytest.approx(kw, abs=0.01)
        m = reference(srv.port, BATTERY).models[int(control)][0]
        if control == "124":
            mode = {True: 1, False: 2}[kw > 0] if kw else 3
            assert m.StorCtl_Mod.value == mode
            assert m.InOutWRte_RvrtTms.value == 30
            rate = m.InWRte.cvalue if kw > 0 else m.OutWRte.cvalue
            assert rate == pytest.approx(abs(kw) / 5.0 * 100, abs=0.01)
        else:
            assert (m.WSetEna.value, m.WSetMod.value, m.WSetEnaRvrt.value) == (1, 1, 1)
            assert m.WSet.cvalue == pytest.approx(-kw * 1e3)
            assert m.WSetRvrt.cvalue == 0 and m.WSetRvrtTms.value == 30
            assert 0 < m.WSetRvrtRem.value <= 30
    time.sleep(1.2)
    assert dev.read()["power"] > 1.0  # a substep charging
    if control == "124":  # 100 % of WChaMax is the most 124 can say
        with pytest.raises(DeviceError) as err:
            dev.write_role("setpoint", 5.5)
        assert err.value.kind is Fault.GARBAGE and "beyond WChaMax" in str(err.value)


@pytest.mark.parametrize("control", ["124", "704"])
def test_a_write_the_device_does_not_take_is_an_event(control, phase, serve):
    site = make_site(phase)
    srv = serve(site)
    dev = device(srv.port, BATTERY, "battery", control=control)
    site.refuse_writes = 2  # acknowledged, ignored
    with pytest.raises(DeviceError) as err:
        dev.write_role("setpoint", 2.0)
    assert err.value.kind is Fault.EXCEPTION and "not taken" in str(err.value)
    assert site.sim.setpoint_kw == 0.0
    site.refuse_writes = 1  # a Modbus exception
    with pytest.raises(DeviceError) as err:
        dev.write_role("setpoint", 2.0)
    assert err.value.kind is Fault.EXCEPTION and "exception" in str(err.value)
    site.refuse_writes = 0
    dev.write_role("setpoint", 2.0)
    assert site.sim.setpoint_kw == pytest.approx(2.0)


WRITER = """
import sys, time
from ems_gateway.devices import Endpoint
from ems_gateway.sunspec import SunSpecDevice
port, control, revert = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
dev = SunSpecDevice("w", Endpoint("127.0.0.1", port, 2), "battery", control, revert)
while True:
    dev.write_role("setpoint", 2.0)
    print("wrote", flush=True)
    time.sleep(0.3)
"""


def env():
    e = dict(os.environ)
    src = [str(p) for p in sorted((ROOT / "src").iterdir()) if (p / "package.xml").exists()]
    e["PYTHONPATH"] = os.pathsep.join(src + [e.get("PYTHONPATH", "")])
    return e


@pytest.mark.parametrize("control", ["124", "704"])
def test_revert_timer_acts_when_the_writer_is_sigkilled(control, phase, serve):
    """A writer keeps the battery charging past its 2 s revert timer while it lives; SIGKILLed,
    the device goes idle by itself within the timer.
    """
    site = make_site(phase, period=60.0, substeps=60)
    srv = serve(site)
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(srv.port), control, "2"],
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "wrote", proc.stderr.read()
        time.sleep(3.0)  # longer than the timer: the writes keep it alive
        assert site.sim.setpoint_kw == pytest.approx(2.0)
        assert proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        killed = time.time()
        time.sleep(1.0)
        assert site.sim.setpoint_kw == pytest.approx(2.0)  # not yet: the timer runs
        while site.sim.setpoint_kw != 0.0 and time.time() < killed + 4:
            time.sleep(0.05)
        assert site.sim.setpoint_kw == 0.0
        assert time.time() - killed < 2.8
        m = reference(srv.port, BATTERY).models[int(control)][0]
        if control == "124":
            assert m.StorCtl_Mod.value == 0  # back to local mode
        else:
            assert m.WSetEna.value == 1 and m.WSet.cvalue == 0  # reverted to WSetRvrt 0 W
        assert device(srv.port, BATTERY, "battery", control=control).read()["setpoint"] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


# -- the commissioning tool and the simulator's command line ----------------------------------
def run_cli(*args, timeout=30):
    return subprocess.run(
        [sys.executable, "-m", "ems_gateway.commission", *args],
        env=env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_commission_scan_read_and_test_write(phase, serve):
    from ems_gateway import commission

    site = make_site(phase, period=20.0, substeps=20)
    srv = serve(site)
    target = f"127.0.0.1:{srv.port}"
    r = run_cli("scan", target, "--unit", "2", "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    ref = reference(srv.port, BATTERY)
    assert [(m["id"], m["address"], m["length"]) for m in info["models"]] == [
        (mid, ref.models[mid][0].model_addr, ref.models[mid][0].len)
        for mid in (1, 124, 802, 713, 701, 704)
    ]
    assert info["identity"]["serial"] == ref.common[0].SN.cvalue == "Building_11-battery"
    r = run_cli("scan", target, "--unit", "1")
    assert r.returncode == 0 and "203" in r.stdout and "ac_meter_abcn" in r.stdout
    r = run_cli("read", target, "--unit", "1")
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if "import_energy" in x)
    kwh = float(line.split()[1])
    assert kwh == pytest.approx(site.sim.meter_values()["import_energy"], rel=1e-3)
    assert "kWh" in line and "TotWhImp" in line
    read = commission.read_values("127.0.0.1", srv.port, 2)
    assert read["battery"]["soc"]["units"] == "%"
    assert read["battery"]["soc"]["value"] == pytest.approx(
        ref.models[802][0].SoC.cvalue * 100 / ref.models[802][0].SoH.cvalue
    )
    r = run_cli("test-write", target, "--unit", "2", "--setpoint-kw", "-2", "--for-s", "1.5")
    assert r.returncode == 0, r.stderr
    assert "read back -2 kW" in r.stdout and "idle restored, read back 0 kW" in r.stdout
    assert site.sim.setpoint_kw == 0.0
    ws = [w for w in site.writes if w[0] == BATTERY]
    assert len(ws) == 6  # 704: three writes for -2 kW, three for idle
    m = reference(srv.port, BATTERY).models[704][0]
    assert m.WSetRvrtTms.value == 7  # ceil(1.5) + 5 s: idle by itself if the tool dies
    r = run_cli("test-write", target, "--unit", "2", "--setpoint-kw", "9", "--for-s", "1")
    assert r.returncode == 2 and "outside the device's rating" in r.stderr
    assert len([w for w in site.writes if w[0] == BATTERY]) == 6  # nothing written
    r = run_cli(
        "test-write", target, "--unit", "2", "--setpoint-kw", "1", "--for-s", "0", "--control",
        "124",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert reference(srv.port, BATTERY).models[124][0].InOutWRte_RvrtTms.value == 5


def test_commission_errors_are_one_line_exit_2(phase, serve):
    srv = serve(make_site(phase, sunspec=False))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    cases = [
        (("scan", f"127.0.0.1:{free}", "--unit", "1"), "cannot connect"),
        (("read", f"127.0.0.1:{srv.port}", "--unit", "9", "--timeout", "0.5"),
         "no answer from unit 9"),
        (("scan", f"127.0.0.1:{srv.port}", "--unit", "2"), "not a SunSpec device"),
        (("scan", "127.0.0.1:99999", "--unit", "2"), "expected HOST[:PORT]"),
    ]  # fmt: skip
    for args, text in cases:
        r = run_cli(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert text in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_sunspec_sim_command_line(tmp_path):
    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ems_gateway.sunspec_sim", "--port", "0", "--port-file",
         str(port_file), "--period", "3600", "--unit", "5", "--unknown", "64110", "--sf",
         "203.TotWh_SF=1", "--state-file", str(tmp_path / "state.json")],
        env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.time() + 20
        while not port_file.exists() and time.time() < deadline:
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.1)
        port = int(port_file.read_text())
        ref = reference(port, 5)
        assert sorted(k for k in ref.models if isinstance(k, int)) == [1, 203, 701, 64110]
        assert ref.models[203][0].TotWh_SF.value == 1
        assert reference(port, 6).models[802][0].WHRtg.cvalue == 6400
        dev = device(port, 6, "battery")
        dev.write_role("setpoint", 1.0)
        time.sleep(0.3)
        assert json.loads((tmp_path / "state.json").read_text())["setpoint_kw"] == 1.0
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)


def test_an_hour_of_counters_gives_the_physics_hour(phase, serve):
    """Read at two hour boundaries (accelerated: one hour = 4 s), the SunSpec counters give the
    hour's load, PV and battery energy of the data, as the gateway computes them (site.COUNTERS).
    """
    from ems_gateway.site import COUNTERS

    period, substeps = 4.0, 4  # 1 s substeps: the reads below have 0.7 s to land in theirs
    epoch = time.time() + 1.0  # hour 2000 starts in a second
    sim = SiteSimulator(
        phase.non_shiftable_load_kwh[:, 0],
        phase.solar_generation_kwh[:, 0],
        phase.batteries[0],
        epoch,
        2000,
        period,
        substeps,
        3.2,
    )
    site = ss.SunSpecSite(sim, building=phase.building_ids[0])
    srv = serve(site)
    meter = device(srv.port, METER, "meter")
    battery = device(srv.port, BATTERY, "battery", control="704", revert_s=30)

    def counters():
        m, b = meter.read(), battery.read()
        return [m[c] if c in m else b[c] for c in COUNTERS]

    time.sleep(max(0.0, epoch - time.time()) + 0.3)
    battery.write_role("setpoint", 1.0)  # inside the hour's first substep: applies to all
    start = counters()
    time.sleep(max(0.0, epoch + period - time.time()) + 0.3)
    end = counters()
    assert time.time() < epoch + period + 1.0, "read too late to be in the hour's first substep"
    imp, exp, pv, ch, dis = (b - a for a, b in zip(start, end))
    assert pv == pytest.approx(phase.solar_generation_kwh[2000, 0], abs=2e-3)
    load = imp - exp - (ch - dis) + pv
    assert load == pytest.approx(phase.non_shiftable_load_kwh[2000, 0], abs=2e-3)
    assert ch == pytest.approx(1.0, abs=0.05)  # 1 kW for the whole hour, building side


def test_site_file_device_mapping():
    cfg = sunspec.parse_device_config(
        {"host": "10.0.0.2", "port": 502, "unit_id": 3, "control": "704", "revert_s": 30},
        "battery",
        "buildings[0].battery",
    )
    assert cfg == sunspec.SunSpecConfig(Endpoint("10.0.0.2", 502, 3), "704", 30)
    cfg = sunspec.parse_device_config({"serial": "/dev/ttyUSB0", "unit_id": 4}, "meter")
    assert cfg.endpoint == sunspec.SerialEndpoint("/dev/ttyUSB0", 4, 19200)
    assert cfg.revert_s == 60
    for bad, field in (
        ({"host": "h", "port": 0, "unit_id": 1}, "b.port"),
        ({"host": "h", "port": 502}, "b.unit_id"),
        ({"port": 502, "unit_id": 1}, "b.host"),
        ({"host": "h", "port": 502, "unit_id": 1, "control": 123}, "b.control"),
        ({"host": "h", "port": 502, "unit_id": 1, "revert_s": -1}, "b.revert_s"),
        ({"serial": "", "unit_id": 1}, "b.serial"),
    ):
        with pytest.raises(ValueError, match=field.replace(".", r"\.")):
            sunspec.parse_device_config(bad, "battery", "b")
