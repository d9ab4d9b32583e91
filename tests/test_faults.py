"""Faults on one host, each through the real graph: the optimiser killed and restarted by
`ems run`'s supervision, a rogue forecaster (NaN, inf, wrong buildings, negative length, late,
twice), and a solver past its time budget. Each run finishes, keeps every hour in the bag, and
says in kpis.json and the bag which fallback acted."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from conftest import ems, spinning_node
from ems_sim.bag import ems_typestore, read_bag

pytestmark = pytest.mark.graph

START, HOURS = 1000, 150
BASE = [
    "--set",
    "forecast=perfect",
    "--set",
    f"start_step={START}",
    "--set",
    f"hours={HOURS}",
    "--set",
    "plan_timeout_s=0.5",
]


def observations(bag):
    store = ems_typestore()
    return [store.deserialize_cdr(m.data, m.msgtype) for m in read_bag(bag, ["/ems/observation"])]


def run_and_kill(out, node: str, topic: str, after: int, extra: tuple = ()) -> str:
    """`ems run` of BASE (+ ``extra``) at 15 h/s; SIGKILL ``node`` once the bag holds ``after``
    messages on ``topic``; the run must still finish. Returns its stderr."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ems_bringup.cli",
            "run",
            "--out",
            str(out),
            "--quiet",
            *BASE,
            *extra,
            "--rate",
            "15",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        time.sleep(0.5)
        if (out / "bag").exists() and sum(1 for _ in read_bag(out / "bag", [topic])) >= after:
            break
    pids = subprocess.run(
        ["pgrep", "-f", f"{node}.*{out}"], capture_output=True, text=True
    ).stdout.split()
    assert len(pids) == 1, f"{node} not found"
    os.kill(int(pids[0]), 9)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return err


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    out = tmp_path_factory.mktemp("undisturbed") / "run"
    ems("run", "--out", str(out), "--quiet", *BASE)
    return {**json.loads((out / "kpis.json").read_text()), "out": out}


def test_optimizer_killed_and_restarted(tmp_path, undisturbed):
    out = tmp_path / "run"
    err = run_and_kill(
        out, "optimizer_node", "/ems/plan", 30
    )  # once it has planned a few dozen hours
    assert "optimizer_node exited with code -9" in err and "restarting it" in err
    kpis = json.loads((out / "kpis.json").read_text())
    (restart,) = kpis["timings"]["restarts"]
    assert restart["node"] == "optimizer_node" and restart["exit_code"] == -9
    # the community applied the previous plan meanwhile, then the new optimiser took over
    assert 1 <= kpis["fallback_hours"] <= 20, kpis["fallback_reasons"]
    assert all("past its commitment" in reason for reason in kpis["fallback_reasons"])
    ts = pd.read_csv(out / "timeseries.csv").groupby("step").plan_status.first()
    assert (ts.iloc[-50:] == "plan").all()
    obs = observations(out / "bag")
    assert [o.step for o in obs] == list(range(START + 1, START + HOURS + 1))  # no hour lost
    assert (
        sum(o.plan_status.startswith("fallback") for o in obs) == kpis["fallback_hours"]
    )  # the bag says so too
    assert abs(kpis["kpis"]["score"] - undisturbed["kpis"]["score"]) < 0.02


def test_rogue_forecasts_are_refused_and_the_previous_valid_one_is_used(tmp_path, monkeypatch):
    """A rogue forecaster sends, by hour: a valid forecast covering 6 h, then NaN, inf, wrong
    buildings, next_origin before origin, a late copy of an old origin or a repeat of the last one.
    The optimiser refuses each by name and keeps planning with the valid forecast."""
    from ems_bringup.config import load_config
    from ems_bringup.graph import NODES, graph_env, run_graph_processes, write_node_params
    from ems_core.contract import FORECAST, OBSERVATION
    from ems_forecaster.online import PerfectForecaster
    from ems_msgs.msg import CommunityObservation, ScenarioForecast
    from ems_sim.dataset import load_phase

    env = graph_env()
    monkeypatch.setenv("ROS_DOMAIN_ID", env["ROS_DOMAIN_ID"])
    start, hours, h = 200, 24, 24
    cfg = load_config(
        None,
        {
            "forecast": "perfect",
            "start_step": start,
            "hours": hours,
            "plan_timeout_s": 5.0,
            "v_f": 6,
            "v_o": 1,
        },
    )
    params = write_node_params(
        tmp_path,
        {**cfg, "bag_path": str(tmp_path / "bag"), "timeseries_path": str(tmp_path / "ts.csv")},
    )
    oracle = PerfectForecaster(load_phase("3").uncontrollable_net_load_kwh)
    sent = []

    def forecast(origin, next_origin, ids, value=None):
        point = oracle.forecast(origin, h + 5)
        if value is not None:
            point = np.full_like(point, value)
        return ScenarioForecast(
            origin_step=origin,
            next_origin_step=next_origin,
            horizon=h + 5,
            n_scenarios=1,
            building_ids=ids,
            point=point.ravel().tolist(),
            scenarios=point.ravel().tolist(),
            weights=[1.0],
            method="rogue",
        )

    def on_obs(msg):
        k, ids = msg.step, list(msg.building_ids)
        if msg.done:
            return
        if (k - start - 1) % 6 == 0:  # the valid issue of each 6-hour revision period
            pub.publish(forecast(k, k + 6, ids))
            sent.append((k, "valid"))
            return
        # one message per hour: the optimiser acts on the newest forecast only (latest-value QoS),
        # so a burst would hide all but its last.
        # Slot 5 is a late one, or, in odd periods, a repeat.
        valid = k - (k - start - 1) % 6
        late = (
            forecast(k - 4, k + 2, ids)
            if (k - start - 1) // 6 % 2 == 0
            else forecast(valid, valid + 6, ids, 99.0)
        )
        bad = {
            1: forecast(k, k + 6, ids, float("nan")),
            2: forecast(k, k + 6, ids, float("inf")),
            3: forecast(k, k + 6, ids[:-1] + ["Building_99"]),
            4: forecast(k, k - 1, ids),
            5: late,
        }[(k - start - 1) % 6]
        pub.publish(bad)
        sent.append((k, "bad"))

    with spinning_node("rogue_forecaster") as node:
        pub = node.create_publisher(ScenarioForecast, "/ems/forecast", FORECAST.qos())
        node.create_subscription(
            CommunityObservation, "/ems/observation", on_obs, OBSERVATION.qos()
        )
        run_graph_processes(
            params,
            tmp_path / "logs",
            hours,
            start,
            progress=False,
            env=env,
            nodes=[n for n in NODES if n[1] != "forecaster_node"],
        )
    ts = pd.read_csv(tmp_path / "ts.csv").groupby("step").plan_status.first()
    assert (ts.iloc[1:] == "plan").all(), (
        ts.value_counts()
    )  # every hour planned with a valid forecast
    log = (tmp_path / "logs" / "optimizer_node.log").read_text()
    for needle in (
        "scenarios: non-finite",
        "building_ids: ['Building_11'",
        "next_origin_step:",
        "is not after the newest forecast's",
        "(a repeat or out of order)",
        "(late): ignored",
    ):
        assert needle in log, needle
    # the plans used the valid forecasts only: none saw the 99 kWh repeats
    store = ems_typestore()
    plans = [
        store.deserialize_cdr(m.data, m.msgtype) for m in read_bag(tmp_path / "bag", ["/ems/plan"])
    ]
    valid = {k for k, kind in sent if kind == "valid"}
    assert all(p.forecast_origin_step in valid for p in plans), sorted(
        {p.forecast_origin_step for p in plans}
    )


def test_a_solver_past_its_time_budget_is_not_applied(tmp_path):
    out = tmp_path / "run"
    ems(
        "run",
        "--out",
        str(out),
        "--quiet",
        "--set",
        "forecast=perfect",
        "--set",
        "start_step=300",
        "--set",
        "hours=12",
        "--set",
        "solve_budget_s=1e-7",
    )
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["fallback_hours"] == 11
    assert all("over time budget" in reason for reason in kpis["fallback_reasons"])
    ts = pd.read_csv(out / "timeseries.csv")
    assert (ts[ts.step > 300].requested_energy_kwh == 0).all()
    assert "over time budget" in (out / "logs" / "optimizer_node.log").read_text()


@pytest.mark.parametrize("budget, fallbacks", [(1e-7, 11), (0.0, 0)])
def test_the_solve_budget_holds_in_process_too(budget, fallbacks):
    """Sweeps run in process: the budget is the planner's, so it acts there as in the graph."""
    from ems_bringup.config import load_config
    from ems_bringup.inproc import run_inproc
    from ems_bringup.outputs import fallback_hours, fallback_reasons

    cfg = load_config(
        None, {"forecast": "perfect", "start_step": 300, "hours": 12, "solve_budget_s": budget}
    )
    ts = run_inproc(cfg, progress=False)["timeseries"]
    assert fallback_hours(ts) == fallbacks
    assert all("over time budget" in reason for reason in fallback_reasons(ts))


def test_community_killed_and_resumed_from_its_bag(tmp_path, undisturbed):
    """The community (clock owner and bag writer) is killed: `ems run` repairs its bag, starts a
    new community at the last recorded hour with the recorded SOC (recording to bag_1), and the run
    finishes with every hour once in timeseries.csv and in the bags."""
    out = tmp_path / "run"
    run_and_kill(out, "community_node", "/ems/observation", 40)
    kpis = json.loads((out / "kpis.json").read_text())
    assert [r["node"] for r in kpis["timings"]["restarts"]] == ["community_node"]
    assert kpis["timings"]["bags"] == ["bag", "bag_1"]
    first, second = observations(out / "bag"), observations(out / "bag_1")
    steps = [o.step for o in first] + [o.step for o in second]
    assert steps == list(range(START + 1, START + HOURS + 1))  # every hour once, none lost
    assert list(second[0].soc_kwh) == list(first[-1].soc_kwh)  # resumed from the recorded SOC
    assert second[0].plan_status == "fallback: resumed after a restart, no battery energy"
    ts = pd.read_csv(out / "timeseries.csv")
    assert sorted(ts.step.unique()) == list(range(START, START + HOURS)) and len(ts) == 7 * HOURS
    assert kpis["fallback_reasons"]["fallback: resumed after a restart, no battery energy"] == 1
    print(
        f"\nresumed at hour {second[0].step - 1}: {kpis['fallback_hours']} hours under fallback, "
        f"score {kpis['kpis']['score']:.5f} vs {undisturbed['kpis']['score']:.5f}"
    )
    assert abs(kpis["kpis"]["score"] - undisturbed["kpis"]["score"]) < 0.05


def test_a_resumed_community_keeps_the_runs_replan_schedule(tmp_path):
    """With v_O = 3 the resumed community must wait for plans on the run's re-plan hours (the
    optimiser's), not on hours counted from where it resumed: otherwise it applies stale plans
    past their commitment (the defect of issue 14) and waits out timeouts on the wrong hours."""
    out = tmp_path / "run"
    run_and_kill(
        out, "community_node", "/ems/observation", 41, ("--set", "v_f=3", "--set", "v_o=3")
    )
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["timings"]["bags"] == ["bag", "bag_1"]
    resumed_at = observations(out / "bag_1")[0].step - 1
    ts = pd.read_csv(out / "timeseries.csv").groupby("step").plan_status.first()
    after = ts[ts.index > resumed_at]
    assert not after.str.contains("past its commitment").any(), after.value_counts()
    # The hours the killed community ran but had not flushed to its bag yet are simulated again;
    # their plans came before the kill, so they get none (0 kWh, said so): a short run, then plans.
    lagged = after[after != "plan"]
    assert lagged.str.startswith("fallback: no plan covers this hour").all(), lagged.value_counts()
    assert (
        list(lagged.index) == list(range(resumed_at + 1, resumed_at + 1 + len(lagged)))
        and len(lagged) <= 25
    )
    assert (after.iloc[len(lagged) :] == "plan").all()
    print(
        f"\nresumed at hour {resumed_at} ((h - {START + 1}) % 3 = "
        f"{(resumed_at - START - 1) % 3}); "
        f"{len(lagged)} re-simulated hours without a plan, then {len(after) - len(lagged)} planned"
    )


def test_a_community_resumed_off_the_schedule_asks_for_the_optimisers_hours(tmp_path, undisturbed):
    """The same rule without timing luck: a community resumed from a bag whose last hour is not a
    re-plan hour of v_O = 3 waits for plans on exactly the hours the optimiser plans."""
    import rclpy

    from ems_optimizer.factory import make_planner
    from ems_sim.bag_data import last_observation
    from ems_sim.community_node import CommunityNode

    bag = undisturbed["out"] / "bag"
    resume = int(last_observation(bag).step)
    params = {"start_step": START, "hours": HOURS + 30, "v_f": 3, "v_o": 3}
    assert (resume - START - 1) % 3 != 0  # off the schedule: counting from here would disagree
    context = rclpy.context.Context()
    rclpy.init(
        context=context,
        domain_id=150 + os.getpid() % 50,
        args=[
            "--ros-args",
            *(
                a
                for k, v in {**params, "resume_bag": str(bag)}.items()
                for a in ("-p", f"{k}:={v}")
            ),
        ],
    )
    try:
        node = CommunityNode(context=context)
        planner = make_planner(params, node.community.n_buildings)
        hours = range(resume, START + HOURS + 30)
        assert [k for k in hours if node.loop.needs_plan(k)] == [
            k for k in hours if planner.is_replan_step(k)
        ]
        node.destroy_node()
    finally:
        context.try_shutdown()
