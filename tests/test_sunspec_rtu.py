"""Modbus RTU over a serial line: the SunSpec site served on one end of a pseudo-terminal pair,
read and written from the other by our client, with pysunspec2's RTU client as the reference.

The pair: two pseudo-terminals whose master sides a thread joins byte for byte (a null-modem
cable); both slave sides are opened by pyserial, as real serial ports.
"""

import asyncio
import os
import select
import threading
import time
import tty

import pytest
from sunspec2.modbus import modbus as ref_modbus
from sunspec2.modbus.client import SunSpecModbusClientDeviceRTU

from ems_gateway import commission
from ems_gateway import sunspec_sim as ss
from ems_gateway.devices import DeviceError, Fault
from ems_gateway.sim_device import SiteSimulator
from ems_gateway.sunspec import SerialEndpoint, SunSpecDevice

BAUD = 38400


class NullModem:
    """Two pseudo-terminals joined at their master sides: ``a`` and ``b`` are the two ends."""

    def __init__(self):
        self.m1, s1 = os.openpty()
        self.m2, s2 = os.openpty()
        for fd in (s1, s2):
            tty.setraw(fd)
        self.fds = [self.m1, s1, self.m2, s2]
        self.a, self.b = os.ttyname(s1), os.ttyname(s2)
        self.running = True
        self.thread = threading.Thread(target=self._relay, daemon=True)
        self.thread.start()

    def _relay(self):
        while self.running:
            ready, _, _ = select.select([self.m1, self.m2], [], [], 0.1)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    return
                os.write(self.m2 if fd == self.m1 else self.m1, data)

    def close(self):
        self.running = False
        self.thread.join(2)
        for fd in self.fds:
            os.close(fd)


@pytest.fixture(scope="module")
def line():
    from ems_sim.dataset import load_phase

    phase = load_phase("3", ["11"])
    sim = SiteSimulator(
        phase.non_shiftable_load_kwh[:, 0],
        phase.solar_generation_kwh[:, 0],
        phase.batteries[0],
        time.time() - 3 * 60.0,
        2000,
        60.0,
        60,
        3.2,
    )
    site = ss.SunSpecSite(sim, building=phase.building_ids[0])
    site.tick()
    site.refresh()
    modem = NullModem()
    args = ss.parse_args(["--serial", modem.b, "--baudrate", str(BAUD), "--control-unit", "0"])
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    state = {}

    def run():
        asyncio.set_event_loop(loop)
        state["stop"] = asyncio.Event()
        loop.run_until_complete(ss.serve(args, site, lambda _: ready.set(), state["stop"]))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(10)
    time.sleep(0.2)
    yield site, modem.a
    loop.call_soon_threadsafe(state["stop"].set)
    thread.join(5)
    modem.close()


def release(ref, path):
    """pysunspec2 keeps a serial port open per name: close and forget it."""
    ref.close()
    ref.client.close()
    ref_modbus.modbus_rtu_client_remove(path)


def rtu(path, unit, kind, **kw):
    return SunSpecDevice(f"rtu/{kind}", SerialEndpoint(path, unit, BAUD), kind, **kw)


def test_rtu_read_and_write_match_pysunspec2(line):
    site, path = line
    meter = rtu(path, 1, "meter")
    battery = rtu(path, 2, "battery", control="704", revert_s=30)
    m, b = meter.read(), battery.read()
    battery.write_role("setpoint", -1.5)
    assert site.sim.setpoint_kw == pytest.approx(-1.5)
    assert battery.read()["setpoint"] == pytest.approx(-1.5)
    assert battery.discovery.identity.serial == "Building_11-battery"
    meter.close()
    battery.close()
    ref = SunSpecModbusClientDeviceRTU(2, path, baudrate=BAUD, timeout=2)
    try:
        ref.scan()
        assert sorted(k for k in ref.models if isinstance(k, int)) == [1, 124, 701, 704, 713, 802]
        assert ref.models[704][0].WSet.cvalue == pytest.approx(1500)
        assert ref.models[802][0].WHRtg.cvalue / 1e3 == pytest.approx(b["capacity"])
        assert ref.models[701][0].TotWhAbs.cvalue / 1e3 == pytest.approx(
            b["charge_energy"], abs=0.01
        )
    finally:
        release(ref, path)
    ref = SunSpecModbusClientDeviceRTU(1, path, baudrate=BAUD, timeout=2)
    try:
        ref.scan()
        assert ref.models[203][0].TotWhImp.cvalue / 1e3 == pytest.approx(
            m["import_energy"], abs=0.01
        )
    finally:
        release(ref, path)


def test_rtu_commissioning_and_wrong_unit(line, capsys):
    site, path = line
    info = commission.scan(path, 0, 1, baudrate=BAUD)
    assert [x["id"] for x in info["models"]] == [1, 203, 701]
    assert commission.main(["read", path, "--unit", "2", "--baudrate", str(BAUD)]) == 0
    assert "soc" in capsys.readouterr().out
    dev = rtu(path, 9, "meter", timeout_s=0.3)
    with pytest.raises(DeviceError) as err:
        dev.read()
    assert err.value.kind is Fault.TIMEOUT
    dev.close()
    code = commission.main(
        ["scan", path, "--unit", "9", "--baudrate", str(BAUD), "--timeout", "0.3"]
    )
    assert code == 2 and "no answer from unit 9" in capsys.readouterr().err
    assert commission.main(["scan", "/dev/nonexistent-tty", "--unit", "1"]) == 2
    assert "cannot open serial device" in capsys.readouterr().err
