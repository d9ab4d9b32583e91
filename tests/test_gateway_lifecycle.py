"""The gateway as a lifecycle node: a real node process with ``autostart:=false``, a real simulated
Modbus site (sim_device over TCP on loopback), every transition driven by ``gateway_lifecycle``
(the command the systemd unit runs) through the node's change_state/get_state services.

What the device sees is checked on the device: its setpoint register (read by a probe client of
this test, closed before each check of the connections) and the TCP connections it has open.
"""

import signal
import subprocess
import time

import pytest
import yaml
from lifecycle_msgs.msg import State
from test_gateway import (
    CONFIG,
    START,
    Nodes,
    SimSite,
    executable,
    gateway_params,
    node_env,
    read_bag,
)

from conftest import spinning_node
from ems_gateway.gateway_lifecycle import Step, path

pytestmark = pytest.mark.graph

MARKER_KW = 1.0  # written by the test before the gateway starts: what "no writes" leaves
PLAN_KW = 2.0


def established(port: int) -> int:
    """TCP connections the device at 127.0.0.1:``port`` has open (its side, ESTABLISHED)."""
    count = 0
    with open("/proc/net/tcp") as f:
        for line in f.readlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            if int(local.split(":")[1], 16) == port and state == "01":
                count += 1
    return count


def wait_for(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


class Probe:
    """The test's own Modbus client of the battery: write a marker, read the setpoint register."""

    def __init__(self, port: int):
        from ems_gateway.devices import Endpoint, ModbusDevice
        from ems_gateway.registers import load_register_map

        self.device = ModbusDevice(
            "probe",
            Endpoint("127.0.0.1", port, 2),
            load_register_map(f"{CONFIG}/vendor_battery.yaml"),
        )

    def setpoint(self) -> float:
        try:
            return self.device.read()["setpoint"]
        finally:
            self.device.close()

    def write(self, kw: float) -> None:
        try:
            self.device.read()
            self.device.write_role("setpoint", kw)
        finally:
            self.device.close()


def test_path_between_states():
    s = State
    assert path(s.PRIMARY_STATE_UNCONFIGURED, s.PRIMARY_STATE_ACTIVE) == [
        Step.CONFIGURE,
        Step.ACTIVATE,
    ]
    assert path(s.PRIMARY_STATE_ACTIVE, s.PRIMARY_STATE_UNCONFIGURED) == [
        Step.DEACTIVATE,
        Step.CLEANUP,
    ]
    assert path(s.PRIMARY_STATE_INACTIVE, s.PRIMARY_STATE_INACTIVE) == []
    with pytest.raises(ValueError):
        path(s.PRIMARY_STATE_FINALIZED, s.PRIMARY_STATE_ACTIVE)


def test_lifecycle_transitions_on_a_simulated_site(tmp_path, monkeypatch):
    from ems_core.contract import PLAN
    from ems_msgs.msg import BatteryPlan

    period = 60.0  # one slow hour: no boundary needed, the SOC stays far from its bounds
    epoch = time.time() - 5.0  # hour START began 5 s ago
    site = SimSite(tmp_path, epoch, period, soc0=3.2)
    env = node_env()
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "RMW_IMPLEMENTATION"):
        monkeypatch.setenv(key, env[key])  # this process's plan publisher: in the node's graph
    site_file = site.site_file()
    good_site = open(site_file).read()
    probe = Probe(site.port)
    probe.write(MARKER_KW)
    nodes = Nodes(tmp_path, env)
    bags = tmp_path / "bags"

    def lifecycle(*words, rc=0):
        proc = subprocess.run(
            [executable("ems_gateway", "gateway_lifecycle"), "--timeout", "30", *words],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
        assert proc.returncode == rc, (proc.stdout, proc.stderr, nodes.log("gateway_node"))
        return proc.stdout

    try:
        nodes.start(
            "ems_gateway",
            "gateway_node",
            gateway_params(site_file, "", epoch, period, 0, autostart=False, bag_dir=str(bags)),
        )
        gateway = nodes.procs["gateway_node"]
        assert lifecycle("get").strip() == "/gateway: unconfigured"
        time.sleep(1.0)
        assert established(site.port) == 0 and probe.setpoint() == MARKER_KW  # not even connected

        assert "configure: inactive" in lifecycle("configure")
        assert established(site.port) == 2  # the meter and the battery: connected
        time.sleep(1.5)  # 15 control periods, were the loop running
        assert probe.setpoint() == MARKER_KW  # inactive: no setpoint written

        with spinning_node("lifecycle_planner") as planner:
            pub = planner.create_publisher(BatteryPlan, "/ems/plan", PLAN.qos())
            pub.publish(
                BatteryPlan(
                    origin_step=START,
                    horizon=24,
                    commit_steps=24,
                    status="optimal",
                    building_ids=["Building_11"],
                    energy_kwh=[PLAN_KW] * 24,
                )
            )
            assert "activate: active" in lifecycle("activate")
            assert wait_for(lambda: probe.setpoint() == PLAN_KW, 10.0), probe.setpoint()

            assert "deactivate: inactive" in lifecycle("deactivate")
            assert probe.setpoint() == 0.0  # the safe setpoint, written before the answer
            time.sleep(1.0)
            assert probe.setpoint() == 0.0  # and the loop is stopped: nothing else written

            assert "cleanup: unconfigured" in lifecycle("cleanup")
            assert wait_for(lambda: established(site.port) == 0, 5.0)  # the devices are closed
            (bag,) = bags.iterdir()
            assert (bag / "metadata.yaml").exists()  # the bag is closed too
            events = read_bag(bag)["/ems/gateway/event"]
            safe = [e for e in events if e.kind == "safe_shutdown"]
            assert len(safe) == 1 and safe[0].setpoint_kw == 0.0

            broken = yaml.safe_load(good_site)
            broken["buildings"][0]["meter"]["port"] = 0
            open(site_file, "w").write(yaml.safe_dump(broken))
            assert "configure failed, now unconfigured" in lifecycle("configure", rc=1)
            assert lifecycle("get").strip() == "/gateway: unconfigured"
            log = nodes.log("gateway_node")
            assert "configure failed: " in log
            assert "buildings[0].meter.port: expected an integer" in log
            assert established(site.port) == 0 and len(list(bags.iterdir())) == 1  # nothing kept

            open(site_file, "w").write(good_site)
            out = lifecycle("active")  # a state: the transitions that lead there
            assert "configure: inactive" in out and "activate: active" in out
            assert wait_for(lambda: probe.setpoint() == PLAN_KW, 10.0)  # the latched plan again

        gateway.send_signal(signal.SIGTERM)  # deactivate -> cleanup -> shutdown
        assert gateway.wait(15) == 0
        assert probe.setpoint() == 0.0 and wait_for(lambda: established(site.port) == 0, 5.0)
        log = nodes.log("gateway_node")
        assert log.count("inactive: control loop stopped") == 2 and "Traceback" not in log
        assert log.count("unconfigured: devices and bag closed") == 2
    finally:
        nodes.stop()
        site.stop()


def test_lifecycle_command_without_a_node_says_so():
    proc = subprocess.run(
        [
            executable("ems_gateway", "gateway_lifecycle"),
            "--timeout",
            "1",
            "--node",
            "/nobody",
            "get",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env=node_env(),
    )
    assert proc.returncode == 2 and "/nobody: no answer within 1 s" in proc.stdout
