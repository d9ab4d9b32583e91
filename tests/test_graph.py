"""The closed loop through real node processes and DDS: equal to in-process,
robust to bad input."""

import json
import os
import time

import numpy as np
import pandas as pd
import pytest
import yaml
from rosbags.rosbag2 import Reader

from conftest import ems, spinning_node

pytestmark = pytest.mark.graph

# The equality run is an end-to-end case: 72 h in CI,
# any size with EMS_TEST_HOURS (8760: the year).
HOURS = int(os.environ.get("EMS_TEST_HOURS", "72"))
WINDOW = ["--set", f"start_step={min(2000, 8760 - HOURS)}", "--set", f"hours={HOURS}"]


SCENARIOS = ["--set", "generator=gaussian_proportional", "--set", "n_scenarios=8"]
# the planner's options that keep state or reshape the forecast: in the node as in process
PLANNER_OPTIONS = ["--set", "plan_scenarios=3", "--set", "peak_weight=1.0"]


@pytest.mark.slow
@pytest.mark.parametrize("forecast", ["perfect", "point", "scenarios", "scenarios+options"])
def test_graph_equals_inproc(tmp_path, forecast, small_model):
    options = forecast.endswith("+options")
    forecast = forecast.removesuffix("+options")
    extra = ["--set", f"forecast={forecast}", "--set", f"model_path={small_model}"]
    extra += SCENARIOS if forecast == "scenarios" else []
    extra += PLANNER_OPTIONS if options else []
    ems("run", "--mode", "graph", "--out", str(tmp_path / "graph"), "--quiet", *WINDOW, *extra)
    ems("run", "--mode", "inproc", "--out", str(tmp_path / "inproc"), "--quiet", *WINDOW, *extra)
    g = pd.read_csv(tmp_path / "graph" / "timeseries.csv")
    i = pd.read_csv(tmp_path / "inproc" / "timeseries.csv")
    assert len(g) == HOURS * 7
    assert (g.plan_status.iloc[7:] == "plan").all(), g.plan_status.value_counts()
    np.testing.assert_array_equal(
        g.requested_energy_kwh, i.requested_energy_kwh
    )  # identical plans
    np.testing.assert_array_equal(g.soc_kwh, i.soc_kwh)
    assert np.abs(g.battery_energy_kwh).sum() > 1.0  # the batteries were really used

    kg = json.loads((tmp_path / "graph" / "kpis.json").read_text())
    ki = json.loads((tmp_path / "inproc" / "kpis.json").read_text())
    assert kg["kpis"] == ki["kpis"]
    assert kg["forecast"]["effective"]["mae"] == pytest.approx(
        ki["forecast"]["effective"]["mae"], rel=1e-9
    )
    if forecast == "scenarios":  # probabilistic metrics, the same in both modes
        for key in ("es", "sdc_v", "sdc_h", "coverage_80", "coverage_90"):
            assert kg["forecast"]["effective"][key] == pytest.approx(
                ki["forecast"]["effective"][key], rel=1e-9
            )
        assert sum(kg["forecast"]["issued"]["pit"]) == pytest.approx(1.0)
        assert (
            0.0
            < kg["forecast"]["effective"]["coverage_80"]
            <= kg["forecast"]["effective"]["coverage_90"]
        )
    if forecast == "perfect":  # the oracle must beat no battery even on three days
        assert kg["forecast"]["effective"]["mae"] == pytest.approx(0.0, abs=1e-12)
        assert kg["kpis"]["score"] < 0.95

    counts = kg["timings"]["bag_messages"]
    assert counts["/ems/observation"] == HOURS and counts["/clock"] == HOURS
    assert counts["/ems/plan"] == HOURS - 1 and counts["/ems/forecast"] == HOURS - 1
    assert counts["/ems/metrics"] == HOURS
    from mcap.reader import make_reader

    with open(
        next((tmp_path / "graph" / "bag").glob("*.mcap")), "rb"
    ) as f:  # the file reads whole
        assert sum(1 for _ in make_reader(f).iter_messages()) == sum(counts.values())
    assert (tmp_path / "graph" / "report.png").stat().st_size > 10_000
    assert (tmp_path / "graph" / "calibration.png").exists() == (forecast == "scenarios")
    saved = yaml.safe_load((tmp_path / "graph" / "config.yaml").read_text())["/**"][
        "ros__parameters"
    ]
    assert saved["forecast"] == forecast and saved["hours"] == HOURS


def test_missing_optimizer_falls_back_and_keeps_the_bag(tmp_path):
    """No optimiser in the graph: every hour times out to 0 kWh, the community runs on,
    the bag is whole."""
    from ems_bringup.config import load_config
    from ems_bringup.graph import NODES, run_graph_processes, write_node_params

    cfg = load_config(
        None, {"forecast": "perfect", "start_step": 100, "hours": 6, "plan_timeout_s": 0.3}
    )
    bag = tmp_path / "bag"
    params = write_node_params(
        tmp_path,
        {
            **cfg,
            "bag_path": str(bag),
            "timeseries_path": str(tmp_path / "ts.csv"),
            "expected_subscribers": 2,
            "discovery_timeout_s": 10.0,
        },
    )
    nodes = [n for n in NODES if n[1] != "optimizer_node"]
    run_graph_processes(params, tmp_path / "logs", 6, 100, progress=False, nodes=nodes)
    ts = pd.read_csv(tmp_path / "ts.csv")
    controlled = ts[ts.step > 100]
    assert (controlled.requested_energy_kwh == 0).all()
    assert controlled.plan_status.str.contains("no plan within 0.3 s").all()
    with Reader(bag) as reader:
        topics = [c.topic for c, _, _ in reader.messages()]
    assert topics.count("/ems/observation") == 6 and topics.count("/ems/metrics") == 6
    assert "hour 101: fallback" in (tmp_path / "logs" / "community_node.log").read_text()


def test_config_errors_name_the_key(tmp_path):
    for args, needle in [
        (["--set", "phase=9"], "phase"),
        (["--set", "buildings=11,4"], "Building_4"),
        (["--set", "v_o=3", "--set", "v_f=2"], "v_o"),
        (["--set", "hours=abc"], "hours: expected int"),
        (["--set", "colour=blue"], "colour: unknown key"),
        (["--set", "forecast=crystal_ball"], "forecast"),
    ]:
        proc = ems("run", "--out", str(tmp_path / "x"), *args, check=False)
        assert proc.returncode == 2 and needle in proc.stderr, (args, proc.stderr)
    broken = tmp_path / "broken.yaml"
    broken.write_text("/**:\n  ros__parameters: [1, 2\n")
    proc = ems("run", "--config", str(broken), "--out", str(tmp_path / "y"), check=False)
    assert proc.returncode == 2 and "not valid YAML" in proc.stderr


def test_bad_plans_are_rejected_and_the_run_goes_on(tmp_path, monkeypatch):
    """A rogue optimiser sends plans of the wrong length, with NaN, or reporting a failed solve:
    each is rejected by name, the community falls back to 0 kWh at once (no timeout), and the bag
    keeps every hour."""
    from ems_bringup.config import load_config
    from ems_bringup.graph import NODES, graph_env, run_graph_processes, write_node_params
    from ems_core.contract import OBSERVATION, PLAN
    from ems_msgs.msg import BatteryPlan, CommunityObservation

    env = graph_env()
    monkeypatch.setenv("ROS_DOMAIN_ID", env["ROS_DOMAIN_ID"])
    cfg = load_config(
        None, {"forecast": "perfect", "start_step": 300, "hours": 6, "plan_timeout_s": 20.0}
    )
    bag = tmp_path / "bag"
    params = write_node_params(
        tmp_path, {**cfg, "bag_path": str(bag), "timeseries_path": str(tmp_path / "ts.csv")}
    )

    def on_obs(msg):
        if msg.done:
            return
        kind = msg.step % 3
        energy = {0: [float("nan")] * 7 * 24, 1: [1.0] * 3, 2: []}[kind]
        status = "Infeasible_Problem_Detected" if kind == 2 else "optimal"
        pub.publish(
            BatteryPlan(
                origin_step=msg.step,
                horizon=24,
                commit_steps=1,
                status=status,
                building_ids=list(msg.building_ids),
                energy_kwh=energy,
            )
        )

    with spinning_node("rogue_optimizer") as node:
        pub = node.create_publisher(BatteryPlan, "/ems/plan", PLAN.qos())
        node.create_subscription(
            CommunityObservation, "/ems/observation", on_obs, OBSERVATION.qos()
        )
        t0 = time.monotonic()
        run_graph_processes(
            params,
            tmp_path / "logs",
            6,
            300,
            progress=False,
            env=env,
            nodes=[n for n in NODES if n[1] != "optimizer_node"],
        )
        assert time.monotonic() - t0 < 20.0  # no hour waited for the 20 s timeout

    ts = pd.read_csv(tmp_path / "ts.csv")
    controlled = ts[ts.step > 300]
    assert (controlled.requested_energy_kwh == 0).all()
    status = controlled.groupby("step").plan_status.first()
    assert (
        status[status.index % 3 == 0].str.contains("rejected plan: energy_kwh: non-finite").all()
    )
    assert (
        status[status.index % 3 == 1]
        .str.contains("rejected plan: energy_kwh: expected 7\\*24")
        .all()
    )
    assert (
        status[status.index % 3 == 2].str.contains("optimiser: Infeasible_Problem_Detected").all()
    )
    with Reader(bag) as reader:
        topics = [c.topic for c, _, _ in reader.messages()]
    assert topics.count("/ems/observation") == 6 and topics.count("/ems/plan") == 5


@pytest.mark.parametrize("lookahead", [True, False])
def test_the_lookahead_forecasts_the_next_hour_while_this_one_waits(
    tmp_path, small_model, lookahead
):
    """With lookahead the community announces hour k's measured inputs while it still waits on
    hour k's plan, and the forecaster issues forecast k + 1 from them: paced hours (--rate) leave
    time for it, so the bag logs it in hour k (mostly: on a loaded machine a few may come late).
    Without, it comes only after observation k + 1.
    The plans are the same either way; the announcements are not recorded."""
    from ems_sim.bag import ems_typestore, read_bag

    out = tmp_path / "run"
    hours, start = 10, 3000
    ems(
        "run", "--mode", "graph", "--out", str(out), "--quiet", "--rate", "8",
        "--set", f"start_step={start}", "--set", f"hours={hours}",
        "--set", f"model_path={small_model}", "--set", f"lookahead={str(lookahead).lower()}",
    )  # fmt: skip
    store = ems_typestore()
    hour_of = {}
    for m in read_bag(out / "bag", ["/ems/forecast"]):
        origin = int(store.deserialize_cdr(m.data, m.msgtype).origin_step)
        hour_of[origin] = m.log_time_ns // 3_600_000_000_000
    assert sorted(hour_of) == list(range(start + 1, start + hours))
    assert all(h >= k - 1 for k, h in hour_of.items()), hour_of  # never more than a step early
    early = [k for k, h in hour_of.items() if h == k - 1]
    if lookahead:  # the first forecast has no announcement before it; timing may miss a few
        assert start + 1 not in early and len(early) >= (hours - 2) // 2, hour_of
    else:
        assert early == [] and all(h == k for k, h in hour_of.items()), hour_of
    counts = json.loads((out / "kpis.json").read_text())["timings"]["bag_messages"]
    assert "/ems/measurement" not in counts
    ts = pd.read_csv(out / "timeseries.csv")
    assert (ts.plan_status.iloc[7:] == "plan").all(), ts.plan_status.value_counts()
