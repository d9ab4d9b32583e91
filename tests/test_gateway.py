"""The gateway against a real Modbus TCP server (ems_gateway.sim_device)
on loopback, with real nodes.

The simulated site runs on accelerated wall-clock time (one hour = PERIOD seconds). Faults are
injected for real: the server is frozen (SIGSTOP: it stops answering), killed and restarted on the
same port, made to return garbage registers and to refuse writes through its fault-control unit,
and a rogue planner sends impossible plans and then falls silent (watchdog).
"""

import math
import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest
import yaml
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader

pytestmark = pytest.mark.graph

CONFIG = os.path.join(os.path.dirname(__file__), "..", "src", "ems_gateway", "config")
START = 2000  # hour of the year the tests run from (late March: sun and load)
_domains = iter(range(101 + os.getpid() % 50, 300))  # apart from graph_env's 1..100


def node_env() -> dict:
    env = dict(os.environ)
    env.update(
        ROS_DOMAIN_ID=str(next(_domains)),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
        PYTHONUNBUFFERED="1",
    )
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def executable(package: str, name: str) -> str:
    from ems_bringup.graph import executable as find

    return find(package, name)


class SimSite:
    """The sim_device process: start, freeze, kill, restart on the same port, inject faults."""

    def __init__(self, tmp, epoch, period, soc0=3.2, substeps=20, start=True):
        self.tmp, self.port = tmp, free_port()
        self.args = [
            executable("ems_gateway", "sim_device"),
            "--port",
            str(self.port),
            "--period",
            str(period),
            "--epoch",
            repr(epoch),
            "--epoch-step",
            str(START),
            "--substeps",
            str(substeps),
            "--soc0",
            str(soc0),
            "--state-file",
            str(tmp / "device_state.json"),
        ]
        self.log = open(tmp / "sim_device.log", "a")
        self.proc = None
        if start:
            self.start()

    def start(self):
        self.proc = subprocess.Popen(
            self.args, stdout=self.log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            assert self.proc.poll() is None, (self.tmp / "sim_device.log").read_text()
            time.sleep(0.05)
        raise AssertionError("sim_device did not listen")

    def kill(self):
        self.proc.kill()
        self.proc.wait()

    def faults(self, garbage=0, refuse_writes=False):
        from pymodbus.client import ModbusTcpClient

        client = ModbusTcpClient("127.0.0.1", port=self.port, timeout=2, retries=1)
        assert client.connect()
        assert not client.write_registers(
            0, [garbage, int(refuse_writes)], device_id=250
        ).isError()
        client.close()

    def stop(self):
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            self.proc.terminate()
            self.proc.wait(10)
        self.log.close()

    def site_file(self, max_kw=5.0) -> str:
        path = self.tmp / "site.yaml"
        dev = {"host": "127.0.0.1", "port": self.port}
        path.write_text(
            yaml.safe_dump(
                {
                    "buildings": [
                        {
                            "id": "Building_11",
                            "meter": {
                                **dev,
                                "unit_id": 1,
                                "register_map": os.path.abspath(f"{CONFIG}/vendor_meter.yaml"),
                            },
                            "battery": {
                                **dev,
                                "unit_id": 2,
                                "register_map": os.path.abspath(f"{CONFIG}/vendor_battery.yaml"),
                                "max_charge_kw": max_kw,
                                "max_discharge_kw": max_kw,
                                "efficiency": 0.9,
                            },
                        }
                    ]
                }
            )
        )
        return str(path)


class Nodes:
    """Node processes started as graph.py does: installed executables with --params-file."""

    def __init__(self, tmp, env):
        self.tmp, self.env, self.procs, self.logs = tmp, env, {}, {}

    def start(self, package, name, params: dict):
        path = self.tmp / f"{name}_params.yaml"
        path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
        self.logs[name] = open(self.tmp / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen(
            [executable(package, name), "--ros-args", "--params-file", str(path)],
            env=self.env,
            stdout=self.logs[name],
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )

    def log(self, name) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def stop(self):
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self.logs.values():
            f.close()


def gateway_params(site_file, bag, epoch, period, hours, **extra):
    return {
        "site_file": site_file,
        "phase": "3",
        "horizon": 24,
        "period_s": period,
        "control_period_s": 0.1,
        "epoch_s": epoch,
        "epoch_step": START,
        "run_hours": hours,
        "soc_min_frac": 0.1,
        "soc_max_frac": 0.9,
        "ramp_kw_per_s": 20.0,
        "watchdog_timeout_s": 0.8 * period,
        "modbus_timeout_s": 0.3,
        "reconnect_min_s": 0.2,
        "reconnect_max_s": 1.0,
        "bag_path": str(bag),
        **extra,
    }


def read_bag(*bags):
    from ems_msgs.msg import (
        BatteryPlan,
        CommunityObservation,
        GatewayEvent,
        MetricsReport,
        ScenarioForecast,
    )

    types = {
        "/ems/observation": CommunityObservation,
        "/ems/plan": BatteryPlan,
        "/ems/forecast": ScenarioForecast,
        "/ems/gateway/event": GatewayEvent,
        "/ems/metrics": MetricsReport,
    }
    out = {t: [] for t in types}
    for bag in bags:
        with Reader(bag) as reader:
            for conn, _, raw in reader.messages():
                out[conn.topic].append(deserialize_message(raw, types[conn.topic]))
    return out


def wait_until(t):
    time.sleep(max(0.0, t - time.time()))


def test_device_client_reads_rejects_and_backs_off(tmp_path):
    """The Modbus client alone: decoding, garbage and refused writes as named errors,
    reconnect backoff."""
    from ems_gateway.devices import DeviceError, Endpoint, ModbusDevice
    from ems_gateway.registers import load_register_map

    site = SimSite(tmp_path, time.time(), period=1.0, soc0=3.2)
    try:
        battery = ModbusDevice(
            "b",
            Endpoint("127.0.0.1", site.port, 2),
            load_register_map(f"{CONFIG}/vendor_battery.yaml"),
            timeout_s=0.3,
            backoff_min_s=0.5,
            backoff_max_s=2.0,
        )
        meter = ModbusDevice(
            "m",
            Endpoint("127.0.0.1", site.port, 1),
            load_register_map(f"{CONFIG}/vendor_meter.yaml"),
        )
        b = battery.read()
        assert (
            b["capacity"] == 6.4
            and b["max_charge_power"] == 5.0
            and b["soc"] == pytest.approx(50.0, abs=1.0)
        )
        battery.write_role(
            "setpoint", -2.5
        )  # discharge: the device's PSet holds +2500 W (its sign convention)
        assert battery.read()["setpoint"] == -2.5
        time.sleep(0.3)
        assert battery.read()["power"] == pytest.approx(-2.5, abs=0.01)
        battery.write_role("setpoint", 0.0)
        assert set(meter.read()) == {
            "import_energy",
            "export_energy",
            "pv_energy",
            "power",
            "pv_power",
        }

        site.faults(garbage=3, refuse_writes=True)
        with pytest.raises(DeviceError, match="SoC: 250 % outside") as exc:
            battery.read()
        assert exc.value.kind == "garbage"
        with pytest.raises(DeviceError, match="Wh_SF .*not implemented") as exc:
            meter.read()
        with pytest.raises(DeviceError, match="Modbus exception 4") as exc:
            battery.write_role("setpoint", 0.0)
        assert exc.value.kind == "exception"
        site.faults()

        soc = battery.read()["soc"]
        site.kill()
        t0 = time.monotonic()
        with pytest.raises(DeviceError) as exc:
            battery.read()
        assert exc.value.kind == "offline"
        with pytest.raises(
            DeviceError, match="next reconnect attempt"
        ):  # inside the backoff: no network I/O
            battery.read()
        assert time.monotonic() - t0 < 0.2
        site.start()
        time.sleep(0.6)
        assert battery.read()["soc"] == pytest.approx(
            soc, abs=0.5
        )  # reconnected after the backoff, state kept
    finally:
        site.stop()


def test_closed_loop_through_modbus_with_device_faults(
    tmp_path, small_model
):  # small_model: conftest.py
    """Forecaster, optimiser and gateway processes drive the simulated site for 16 hours; on the
    way the battery refuses writes, returns garbage, freezes and is killed and restarted. The
    gateway never stops publishing consecutive hours, the forecaster accepts every observation,
    plans are applied, and every fault is in the bag with its reason."""
    period = 1.5
    epoch = time.time() + 10.0  # node start-up, with margin on a loaded machine
    site = SimSite(tmp_path, epoch, period, soc0=3.2)
    nodes = Nodes(tmp_path, node_env())
    bag = tmp_path / "bag"
    common = {
        "phase": "3",
        "buildings": "11",
        "start_step": START,
        "v_f": 1,
        "v_o": 1,
        "horizon": 24,
    }
    hours = 16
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
            "ems_gateway",
            "gateway_node",
            gateway_params(site.site_file(), bag, epoch, period, hours),
        )
        at = lambda h: epoch + h * period + 0.4  # noqa: E731 - a little into hour START + h
        wait_until(at(6))
        site.faults(refuse_writes=True)
        wait_until(at(7.5))
        site.faults(garbage=1)  # SoC register: 250 %
        wait_until(at(9))
        site.faults()
        os.kill(site.proc.pid, signal.SIGSTOP)  # stops answering: requests time out
        wait_until(at(10.5))
        os.kill(site.proc.pid, signal.SIGCONT)
        wait_until(at(11.5))
        site.kill()  # connection lost
        wait_until(at(13))
        site.start()  # same port, state kept
        gateway = nodes.procs["gateway_node"]
        gateway.wait(timeout=(hours + 4) * period)
        assert gateway.returncode == 0, nodes.log("gateway_node")
    finally:
        nodes.stop()
        site.stop()

    got = read_bag(bag)
    obs = got["/ems/observation"]
    steps = [o.step for o in obs]
    assert steps[0] <= START + 2 and steps == list(range(steps[0], START + hours)), (
        steps
    )  # every hour, outages too
    assert "rejected" not in nodes.log("forecaster_node") + nodes.log("optimizer_node")
    plans = {p.origin_step: p for p in got["/ems/plan"]}
    assert all(p.status == "optimal" for p in plans.values())
    first = min(plans)
    assert first <= START + 3 and set(range(first, START + hours - 1)) <= set(plans), sorted(
        plans
    )  # every hour
    assert len(got["/ems/forecast"]) >= hours - 2

    events = got["/ems/gateway/event"]
    kinds = lambda *ks: [e for e in events if e.kind in ks]  # noqa: E731
    by_step = {o.step: o for o in obs}
    capacity = obs[0].capacity_kwh[0]
    socs = np.array([o.soc_kwh[0] for o in obs])
    assert np.all(socs >= 0.1 * capacity - 0.01) and np.all(socs <= 0.9 * capacity + 0.01), socs
    # Nominal hours: the measured battery energy of hour k is what the plan of hour k asked for.
    for k in range(START + 3, START + 6):
        planned = plans[k].energy_kwh[0]
        measured = by_step[k + 1].battery_energy_kwh[0]
        assert measured == pytest.approx(planned, abs=0.1 + 0.1 * abs(planned)), (
            k,
            planned,
            measured,
        )
    assert (
        sum(abs(by_step[k + 1].battery_energy_kwh[0]) for k in range(START + 3, START + 6)) > 0.3
    )

    refused = kinds("write_refused")
    assert refused and all("Modbus exception 4" in e.reason for e in refused)
    assert START + 6 <= refused[0].step <= START + 7
    rejected = kinds("register_rejected")
    assert rejected and "SoC: 250 % outside [0, 100]" in rejected[0].reason
    during = [e for e in events if e.kind == "status" and "battery read garbage" in e.reason]
    assert during and all(
        e.setpoint_kw == 0.0 for e in during
    )  # the safe setpoint, nothing computed from garbage
    assert START + 7 <= rejected[0].step <= START + 9
    timeouts = kinds("device_timeout")
    assert timeouts and START + 9 <= timeouts[0].step <= START + 11
    offline = [e for e in kinds("device_offline") if e.step >= START + 11]
    assert offline and offline[0].step <= START + 12
    recovered = [e for e in kinds("device_recovered") if e.step >= START + 13]
    assert recovered, [(e.step, e.kind) for e in events]
    stale = [e for e in kinds("stale_data") if e.stale]
    assert {e.step for e in stale} & set(range(START + 10, START + 14))
    assert all("soc_kwh" in e.stale_fields for e in stale)
    assert any(
        "mean of the" in e.reason for e in events if e.kind == "status"
    )  # first good hour after the outage
    status = kinds("status")
    assert all(abs(e.setpoint_kw) <= 5.0 for e in status if math.isfinite(e.setpoint_kw))
    assert kinds("safe_shutdown")
    log = nodes.log("gateway_node")
    assert "write_refused" in log and "register_rejected" in log and "Traceback" not in log


def test_envelope_and_watchdog_against_a_rogue_planner(tmp_path):
    """No optimiser: the watchdog holds the safe setpoint. Then a rogue planner asks for 50 kW of
    charge, then of discharge, plus NaN and wrong-building plans, and falls silent: power, SOC and
    ramp limits act, bad plans are rejected by name, the watchdog returns to 0 kW."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from ems_core.contract import OBSERVATION, PLAN
    from ems_msgs.msg import BatteryPlan, CommunityObservation

    period, hours = 1.0, 13
    epoch = time.time() + 8.0  # gateway start-up, with margin on a loaded machine
    site = SimSite(tmp_path, epoch, period, soc0=4.8, substeps=10)
    env = node_env()
    nodes = Nodes(tmp_path, env)
    bags = tmp_path / "bags"
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    context = rclpy.context.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("rogue_planner", context=context)
    pub = node.create_publisher(BatteryPlan, "/ems/plan", PLAN.qos())

    def on_obs(msg):
        h = msg.step - START
        if h < 3 or h > 9:  # nothing at first (watchdog), silent at the end (watchdog again)
            return
        kw = 50.0 if h <= 5 else -50.0
        energy = {7: [float("nan")] * 24}.get(h, [kw] * 24)
        ids = ["Building_12"] if h == 8 else list(msg.building_ids)
        pub.publish(
            BatteryPlan(
                origin_step=msg.step,
                horizon=24,
                commit_steps=1,
                status="optimal",
                building_ids=ids,
                energy_kwh=energy,
            )
        )

    node.create_subscription(CommunityObservation, "/ems/observation", on_obs, OBSERVATION.qos())
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        nodes.start(
            "ems_gateway",
            "gateway_node",
            gateway_params(
                site.site_file(), "", epoch, period, hours, bag_dir=str(bags), bag_split_hours=4
            ),
        )
        gateway = nodes.procs["gateway_node"]
        deadline = time.monotonic() + hours * period + 15
        while gateway.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert gateway.returncode == 0, nodes.log("gateway_node")
    finally:
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
        nodes.stop()
        site.stop()

    split = sorted(
        bags.iterdir(), key=lambda p: int(p.name.rsplit("-h", 1)[1])
    )  # a new bag every 4 hours
    assert [int(p.name.rsplit("-h", 1)[1]) - START for p in split] == [-1, 0, 4, 8, 12]
    got = read_bag(*split)
    assert [o.step for o in got["/ems/observation"]] == list(range(START + 1, START + hours))
    events = got["/ems/gateway/event"]
    kinds = {e.kind for e in events}
    assert {"watchdog", "power_limit", "ramp", "soc_max", "soc_min", "plan_rejected"} <= kinds, (
        kinds
    )
    first_wd = next(e for e in events if e.kind == "watchdog")
    assert first_wd.step <= START + 3 and first_wd.setpoint_kw == 0.0
    rejected = [e.reason for e in events if e.kind == "plan_rejected"]
    assert any("energy_kwh: non-finite" in r for r in rejected)
    assert any("building_ids: ['Building_12']" in r for r in rejected)  # wording: ems_core.plans
    power = [e for e in events if e.kind == "power_limit"]
    assert all(abs(e.setpoint_kw) <= 5.0 + 1e-9 for e in power)
    obs = got["/ems/observation"]
    socs = np.array([o.soc_kwh[0] for o in obs])
    cap = obs[0].capacity_kwh[0]
    # a control tick a loaded machine delays by 10 ms lets 5 kW run 0.01 simulated hours more
    # (1-second hours): 0.05 kWh; without the envelope the rogue would reach 0.64 kWh past
    slack = 0.05
    assert socs.max() <= 0.9 * cap + slack and socs.min() >= 0.1 * cap - slack, socs
    assert (
        socs.max() >= 0.85 * cap and socs.min() <= 0.2 * cap
    )  # the rogue pushed it to both bounds
    lookahead_h = 2 * 0.1 / period  # two control ticks
    late = slack  # kWh a tick delayed by a loaded machine may overshoot by (as above)
    for e in events:
        if e.kind == "soc_max":
            assert e.soc_kwh + max(e.setpoint_kw, 0.0) * lookahead_h <= 0.9 * cap + late
        if e.kind == "soc_min":
            assert e.soc_kwh + min(e.setpoint_kw, 0.0) / 0.9 * lookahead_h >= 0.1 * cap - late
    silent = [
        e for e in events if e.kind == "watchdog" and e.step >= START + 10
    ]  # the rogue fell silent
    assert silent and all(e.setpoint_kw == pytest.approx(0.0, abs=1e-9) for e in silent)
    status = [e for e in events if e.kind == "status"]
    assert status[-1].setpoint_kw == 0.0


def test_bad_site_file_stops_the_gateway_naming_the_field(tmp_path):
    site = tmp_path / "site.yaml"
    site.write_text(
        yaml.safe_dump(
            {
                "buildings": [
                    {"id": "Building_11", "meter": {"host": "127.0.0.1", "port": 0, "unit_id": 1}}
                ]
            }
        )
    )
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"site_file": str(site)}}}))
    proc = subprocess.run(
        [executable("ems_gateway", "gateway_node"), "--ros-args", "--params-file", str(params)],
        capture_output=True,
        text=True,
        timeout=60,
        env=node_env(),
    )
    assert (
        proc.returncode != 0
        and "buildings[0].meter.port: expected an integer 1..65535, got 0" in proc.stderr
    )
