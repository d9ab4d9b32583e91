"""The gateway on SunSpec devices it discovers (issue: real devices, SunSpec as the standard
defines it).

Two buildings, each a ``sunspec_sim`` process serving a meter (models 1, 203, 701) and a battery
inverter (1, 124, 802, 713, 701, 704) built from the official model definitions. The device file
gives only host, port and unit id per device, and the battery's control model: 124 for one, 704
for the other. Forecaster, optimiser and gateway run the closed loop in accelerated time; then a
second gateway is SIGKILLed while the batteries work, and the device-side revert timers bring
them to idle by themselves. pysunspec2's own client is the independent reader throughout.
"""

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
import yaml
from sunspec2.modbus.client import SunSpecModbusClientDeviceTCP
from test_gateway import (
    START,
    Nodes,
    executable,
    free_port,
    gateway_params,
    node_env,
    read_bag,
    wait_until,
)

from ems_gateway.sunspec import setpoint_124, setpoint_704

BUILDINGS = {"Building_11": "124", "Building_12": "704"}
REVERT_S = 3
PERIOD = 1.0


class SunSpecSim:
    """One building's sunspec_sim process (meter unit 1, battery unit 2)."""

    def __init__(self, tmp, building, epoch):
        self.port = free_port()
        self.log = open(tmp / f"sunspec_{building}.log", "w")
        self.proc = subprocess.Popen(
            [
                executable("ems_gateway", "sunspec_sim"),
                "--port",
                str(self.port),
                "--phase",
                "3",
                "--building",
                building.split("_")[1],
                "--period",
                str(PERIOD),
                "--epoch",
                repr(epoch),
                "--epoch-step",
                str(START),
                "--substeps",
                "20",
                "--soc0",
                "3.2",
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 20
        while self.reference(2, scan=False) is None:
            assert self.proc.poll() is None and time.monotonic() < deadline, "no sunspec_sim"
            time.sleep(0.1)

    def reference(self, unit, scan=True):
        """pysunspec2's scanned view of a unit (None while it does not answer)."""
        d = SunSpecModbusClientDeviceTCP(
            slave_id=unit, ipaddr="127.0.0.1", ipport=self.port, timeout=2
        )
        try:
            d.connect()
            if not scan:
                return d
            d.scan()
            return d
        except Exception:
            return None
        finally:
            d.close()

    def setpoint(self, control: str) -> float:
        """The battery's commanded setpoint (kW, + charge) as pysunspec2 reads it."""
        m = self.reference(2).models[int(control)][0]
        values = {name: p.cvalue for name, p in m.points.items()}
        return (setpoint_124 if control == "124" else setpoint_704)(values)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)
        self.log.close()


def devices_file(tmp, sims) -> str:
    path = tmp / "devices.yaml"
    buildings = []
    for (bid, control), sim in zip(BUILDINGS.items(), sims):
        dev = {"host": "127.0.0.1", "port": sim.port}
        buildings.append(
            {
                "id": bid,
                "meter": {**dev, "unit_id": 1},
                "battery": {
                    **dev,
                    "unit_id": 2,
                    "control": control,
                    "revert_s": REVERT_S,
                    "max_charge_kw": 5.0,
                    "max_discharge_kw": 5.0,
                },
            }
        )
    path.write_text(yaml.safe_dump({"buildings": buildings}))
    return str(path)


def test_discovered_sunspec_devices_drive_the_loop_and_revert_when_the_gateway_dies(
    tmp_path, small_model
):
    epoch = time.time() + 10.0
    sims = [SunSpecSim(tmp_path, b, epoch) for b in BUILDINGS]
    site_file = devices_file(tmp_path, sims)
    nodes = Nodes(tmp_path, node_env())
    bag = tmp_path / "bag"
    hours = 10
    common = {
        "phase": "3",
        "buildings": ",".join(b.split("_")[1] for b in BUILDINGS),
        "start_step": START,
        "v_f": 1,
        "v_o": 1,
        "horizon": 24,
    }
    try:
        nodes.start(
            "ems_forecaster",
            "forecaster_node",
            {**common, "forecast": "point", "model_path": str(small_model)},
        )
        nodes.start(
            "ems_optimizer", "optimizer_node", {**common, "forecast": "point", "solver": "piqp"}
        )
        nodes.start(
            "ems_gateway", "gateway_node", gateway_params(site_file, bag, epoch, PERIOD, hours)
        )
        wait_until(epoch + 5.5 * PERIOD)
        # the revert timers the gateway set, read by pysunspec2
        m124 = sims[0].reference(2).models[124][0]
        m704 = sims[1].reference(2).models[704][0]
        assert m124.InOutWRte_RvrtTms.cvalue == REVERT_S
        assert m704.WSetRvrtTms.cvalue == REVERT_S and m704.WSetEna.cvalue == 1
        gateway = nodes.procs["gateway_node"]
        gateway.wait(timeout=(hours + 6) * PERIOD)
        assert gateway.returncode == 0, nodes.log("gateway_node")

        # a second gateway, no bag, SIGKILLed while the batteries work: with the planner
        # stopped its watchdog holds both at the safe setpoint, 1 kW charging
        for name in ("forecaster_node", "optimizer_node"):
            nodes.procs[name].terminate()
            nodes.procs[name].wait(15)
        second = gateway_params(site_file, "", epoch, PERIOD, 0, safe_setpoint_kw=1.0)
        nodes.start("ems_gateway", "gateway_node", second)
        deadline = time.time() + 20 * PERIOD
        while time.time() < deadline:
            now = [s.setpoint(c) for s, c in zip(sims, BUILDINGS.values())]
            if min(now) > 0.5:
                break
            time.sleep(0.2)
        assert min(now) > 0.5, now  # both at the gateway's safe setpoint
        os.kill(nodes.procs["gateway_node"].pid, signal.SIGKILL)
        killed_at = time.time()
        time.sleep(REVERT_S - 1.5)
        held = [s.setpoint(c) for s, c in zip(sims, BUILDINGS.values())]
        assert min(abs(h) for h in held) > 0.0, held  # the timer still runs
        while time.time() < killed_at + REVERT_S + 3:
            after = [s.setpoint(c) for s, c in zip(sims, BUILDINGS.values())]
            if after == [0.0, 0.0]:
                break
            time.sleep(0.1)
        assert after == [0.0, 0.0], after  # idle by themselves: nobody wrote since the kill
        assert time.time() - killed_at < REVERT_S + 2
        assert sims[0].reference(2).models[124][0].StorCtl_Mod.value == 0
    finally:
        nodes.stop()
        for s in sims:
            s.stop()

    got = read_bag(bag)
    events = got["/ems/gateway/event"]
    found = {}
    for e in events:
        if e.kind == "status" and "SunSpec discovery" in e.reason:
            name, _, text = e.reason.partition(": SunSpec discovery ")
            found[name] = json.loads(text)
    assert len(found) == 4, found.keys()  # two meters, two batteries, each said once
    for name, d in found.items():
        ids = {m["id"] for m in d["models"]}
        want = {1, 203, 701} if name.endswith("meter") else {1, 124, 802, 704}
        assert want <= ids, (name, ids)
        assert d["identity"]["manufacturer"], d
    obs = got["/ems/observation"]
    steps = [o.step for o in obs]
    assert steps == list(range(steps[0], START + hours)) and steps[0] <= START + 2, steps
    plans = {p.origin_step: p for p in got["/ems/plan"]}
    by_step = {o.step: o for o in obs}
    asked = missed = 0.0
    for k in range(START + 3, START + hours - 1):
        want = np.reshape(plans[k].energy_kwh, (2, plans[k].horizon))[:, 0]
        measured = np.asarray(by_step[k + 1].battery_energy_kwh)
        asked += np.abs(want).sum()
        missed += np.abs(measured - want).sum()
    assert asked > 0.5 and missed < 0.15 * asked + 0.2, (asked, missed)  # through 124 and 704
    assert "Traceback" not in nodes.log("gateway_node")
    assert not [e for e in events if e.kind == "write_refused"], [
        e.reason for e in events if e.kind == "write_refused"
    ]


@pytest.mark.parametrize("target", ["127.0.0.1:1", "127.0.0.1"])
def test_ems_gateway_scan_says_what_is_wrong_in_one_line(target):
    from conftest import ems

    proc = ems("gateway", "scan", target, "--unit", "1", check=False, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
