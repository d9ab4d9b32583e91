"""Planner and forecast service: the commitment protocol of docs/design.md section 4,
and input checks."""

import numpy as np
import pytest

from ems_core.schedule import ReplanSchedule
from ems_forecaster.online import PerfectForecaster
from ems_forecaster.service import ForecastService
from ems_msgs.msg import CommunityObservation, ScenarioForecast
from ems_optimizer.fhc import FhcProblem
from ems_optimizer.optimizer_node import effective_forecast
from ems_optimizer.planner import EffectiveForecast, Planner, PlanningState

B, H = 2, 4


def state(step, **changes):
    values = dict(
        step=step,
        soc_kwh=np.full(B, 1.0),
        capacity_kwh=np.full(B, 6.4),
        nominal_power_kw=np.full(B, 5.0),
        efficiency=np.full(B, 0.9),
        price_per_kwh=np.linspace(0.2, 0.5, 24),
        carbon_kg_per_kwh=np.full(24, 0.3),
        net_consumption_kwh=np.array([1.0, -0.5]),
    )
    values.update(changes)
    return CommunityObservation(
        **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in values.items()}
    )


def forecast(origin, v_f, value=1.0):
    scen = np.full((1, B, H + v_f - 1), value) + np.arange(H + v_f - 1)
    return EffectiveForecast(origin, origin + v_f, scen, np.ones(1))


def test_replans_on_schedule_with_the_effective_forecast():
    planner = Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(10, 2))
    assert (
        planner.on_state(PlanningState.from_observation(state(10))) is None
    )  # waits for the forecast
    plan = planner.on_forecast(forecast(10, v_f=4))
    assert plan.origin_step == 10 and plan.forecast_origin_step == 10 and plan.ok
    assert plan.energy_kwh.shape == (B, H) and plan.commit_steps == 2
    assert (
        planner.on_state(PlanningState.from_observation(state(11))) is None
    )  # not a re-plan hour
    plan = planner.on_state(
        PlanningState.from_observation(state(12))
    )  # reuses forecast 10, leads 2..5
    assert plan.forecast_origin_step == 10
    assert planner.effective_forecast(14) is None  # forecast 10 is due for revision at 14


def test_plans_a_scenario_forecast_with_a_sibling_problem():
    """A planner built for point forecasts plans a 5-scenario forecast exactly as
    a 5-scenario problem."""
    planner = Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(0, 1))
    rng = np.random.default_rng(0)
    scen = 1.0 + rng.normal(size=(5, B, H))
    planner.on_forecast(EffectiveForecast(0, 1, scen, np.full(5, 0.2)))
    plan = planner.on_state(PlanningState.from_observation(state(0)))
    assert plan.ok
    direct = FhcProblem(B, H, 5, 0.5).solve(
        soc0=np.full(B, 1.0),
        capacity=np.full(B, 6.4),
        nominal_power=np.full(B, 5.0),
        efficiency=np.sqrt(np.full(B, 0.9)),
        forecast=scen,
        weights=np.full(5, 0.2),
        price=np.linspace(0.2, 0.5, 24)[:H],
        carbon=np.full(H, 0.3),
        prev_district_net=0.5,
    )
    assert plan.objective == pytest.approx(direct.objective, rel=1e-9)
    np.testing.assert_allclose(plan.energy_kwh, direct.energy_kwh, atol=1e-7)


def test_effective_forecast_slices_the_leads():
    problem = FhcProblem(B, H, 1, 0.5)
    seen = []
    real = problem.solve
    problem.solve = lambda **kw: (seen.append(kw["forecast"]), real(**kw))[1]
    planner = Planner(problem, ReplanSchedule(0, 1))
    planner.on_forecast(forecast(0, v_f=3))
    planner.on_state(PlanningState.from_observation(state(2)))
    np.testing.assert_array_equal(seen[0][0, 0], [3.0, 4.0, 5.0, 6.0])  # leads 2..5 of origin 0


def test_bad_observation_and_forecast_name_the_field():
    with pytest.raises(ValueError, match="soc_kwh: non-finite"):
        PlanningState.from_observation(state(0, soc_kwh=np.array([np.nan, 1.0])))
    with pytest.raises(ValueError, match="capacity_kwh: expected 2 values"):
        PlanningState.from_observation(state(0, capacity_kwh=np.array([6.4])))
    planner = Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(0, 1))
    with pytest.raises(ValueError, match="price_per_kwh: 3 hours, need 4"):
        planner.on_state(PlanningState.from_observation(state(0, price_per_kwh=np.ones(3))))
    msg = ScenarioForecast(
        origin_step=0,
        horizon=H,
        next_origin_step=1,
        n_scenarios=1,
        building_ids=["a", "b"],
        scenarios=[1.0] * (B * H - 1),
        weights=[1.0],
    )
    with pytest.raises(ValueError, match="scenarios: expected 1\\*2\\*4 values, got 7"):
        effective_forecast(msg)
    msg.scenarios = [float("nan")] * (B * H)
    with pytest.raises(ValueError, match="scenarios: non-finite"):
        effective_forecast(msg)


def test_solver_failure_is_a_status_not_an_exception(monkeypatch):
    from ems_optimizer import fhc

    monkeypatch.setitem(fhc._IPOPT_OPTS, "ipopt.max_iter", 1)
    planner = Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(0, 1))
    planner.on_forecast(forecast(0, v_f=1))
    plan = planner.on_state(PlanningState.from_observation(state(0)))
    assert (
        not plan.ok and plan.status == "Maximum_Iterations_Exceeded" and plan.energy_kwh.size == 0
    )


def test_forecast_service_revises_every_v_f_hours():
    net = np.arange(100.0)[:, None] * np.ones(B)
    service = ForecastService(
        PerfectForecaster(net), v_f=3, horizon=H, first_step=5, method="perfect"
    )
    issued = {
        k: service.on_observation(k, np.zeros(B), np.zeros(B), np.zeros(20)) for k in range(5, 12)
    }
    assert [k for k, f in issued.items() if f is not None] == [5, 8, 11]
    f = issued[8]
    assert f.horizon == H + 2 and f.next_origin_step == 11
    np.testing.assert_array_equal(f.point[0], np.arange(8.0, 14.0))
    assert f.scenarios.shape == (1, B, H + 2) and f.weights.tolist() == [1.0]


def test_revision_blend_keeps_lead_one_and_smooths_far_leads():
    class Ramp:  # each issue forecasts origin + lead, plus a jump of 10 at every origin
        def observe(self, *args):
            pass

        def forecast(self, origin, n):
            return np.tile(10.0 * origin + np.arange(n, dtype=float), (B, 1))

    plain = ForecastService(Ramp(), v_f=1, horizon=4, first_step=1, method="x")
    blended = ForecastService(
        Ramp(), v_f=1, horizon=4, first_step=1, method="x", revision_blend=0.6
    )
    exog = np.zeros(20)
    for step in (1, 2):
        a = plain.on_observation(step, np.ones(B), np.zeros(B), exog)
        b = blended.on_observation(step, np.ones(B), np.zeros(B), exog)
    np.testing.assert_array_equal(b.point[:, 0], a.point[:, 0])  # lead 1: the fresh forecast
    # lead j (0-based) of issue 2 blends with lead j + 1 of issue 1 with weight 0.6 j / 3
    prev = 10.0 + np.arange(4.0)
    fresh = 20.0 + np.arange(4.0)
    w = 0.6 * np.arange(3) / 3
    np.testing.assert_allclose(b.point[0, :3], (1 - w) * fresh[:3] + w * prev[1:])
    assert b.point[0, 3] == fresh[3]  # the last lead has no overlap with issue 1
    assert (
        np.abs(b.point[0, :3] - prev[1:]).mean() < np.abs(a.point[0, :3] - prev[1:]).mean()
    )  # MAC_V falls
    with pytest.raises(ValueError, match="revision_blend"):
        ForecastService(Ramp(), 1, 4, 1, "x", revision_blend=1.0)


def test_a_repeated_or_out_of_order_forecast_is_refused_and_the_held_one_stays():
    planner = Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(10, 1))
    planner.on_forecast(forecast(10, v_f=2))
    rogue = forecast(10, v_f=2, value=50.0)
    with pytest.raises(ValueError, match="origin_step: 10 is not after"):
        planner.on_forecast(rogue)
    with pytest.raises(ValueError, match="origin_step: 9 is not after"):
        planner.on_forecast(forecast(9, v_f=2, value=50.0))
    assert planner.effective_forecast(11).scenarios[0, 0, 0] == 1.0  # the first, valid one
    planner.on_state(PlanningState.from_observation(state(10)))
    planner.on_state(PlanningState.from_observation(state(11)))
    with pytest.raises(
        ValueError, match="origin_step: 11 came after hour 11 was planned without it"
    ):
        planner.on_forecast(forecast(11, v_f=2, value=50.0))


@pytest.mark.parametrize(
    "change,needle",
    [
        ({"next_origin_step": 5}, "next_origin_step: 5 must follow"),
        ({"horizon": 0, "point": [], "scenarios": []}, "expected >= 1 each"),
        ({"weights": [0.0]}, "weights: expected 1 finite values > 0"),
        ({"scenarios": [float("inf")] * (B * 24)}, "scenarios: non-finite"),
        ({"scenarios": [1.0] * 3}, "scenarios: expected 1*2*24 values"),
    ],
)
def test_malformed_forecast_messages_are_refused_by_name(change, needle):
    fields = dict(
        origin_step=5,
        next_origin_step=6,
        horizon=24,
        n_scenarios=1,
        building_ids=["a", "b"],
        point=[1.0] * (B * 24),
        scenarios=[1.0] * (B * 24),
        weights=[1.0],
    )
    fields.update(change)
    with pytest.raises(ValueError, match=needle.replace("*", "\\*")):
        effective_forecast(ScenarioForecast(**fields))


def test_adaptive_commitment_keeps_the_plan_while_the_forecast_holds_still():
    """theta = 0.5 kWh: an unrevised forecast re-issues the committed plan (no solve), a revision
    above theta or the age limit re-solves."""
    planner = Planner(
        FhcProblem(B, H, 1, 0.5),
        ReplanSchedule(10, 1),
        adaptive_revision_kwh=0.5,
        adaptive_max_v=3,
    )
    base = np.full((1, B, 30), 1.0) + np.arange(30) % 5

    def issue(origin, bump=0.0):
        scen = base[:, :, origin - 10 : origin - 10 + H].copy()
        scen[:, :, 1:] += bump
        planner.on_forecast(EffectiveForecast(origin, origin + 1, scen, np.ones(1)))
        return planner.on_state(PlanningState.from_observation(state(origin)))

    first = issue(10)
    assert first.ok and first.solver != "committed"
    kept = issue(11)  # the same numbers, one hour on
    assert kept.solver == "committed" and kept.origin_step == 11 and kept.solve_time_s == 0.0
    np.testing.assert_array_equal(kept.energy_kwh[:, : H - 1], first.energy_kwh[:, 1:])
    assert issue(12, bump=0.2 / B).solver == "committed"  # 0.2 kWh for the district: below theta
    assert issue(13).solver != "committed"  # three hours old: re-solve
    assert issue(14, bump=1.0).solver != "committed"  # revised by 2 kWh > theta: re-solve
    with pytest.raises(ValueError, match="adaptive_revision_kwh"):
        Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(10, 2), adaptive_revision_kwh=0.5)


def test_a_forecast_a_step_early_leaves_the_hour_before_it_its_own():
    """With the community's lookahead, forecast k + 1 can reach the planner before hour k is
    planned (even before its state): hour k still plans with forecast k, never with k + 1."""
    planner = Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(10, 1))
    assert planner.on_forecast(forecast(10, v_f=1, value=1.0)) is None
    assert planner.on_forecast(forecast(11, v_f=1, value=2.0)) is None  # before state 10
    plan = planner.on_state(PlanningState.from_observation(state(10)))
    assert plan.ok and plan.origin_step == 10 and plan.forecast_origin_step == 10
    plan = planner.on_state(PlanningState.from_observation(state(11)))
    assert plan.ok and plan.forecast_origin_step == 11
    assert planner.on_forecast(forecast(12, v_f=1)) is None
    assert [f.origin_step for f in planner.forecasts] == [12]  # the planned ones are let go
    assert planner.on_state(PlanningState.from_observation(state(12))).forecast_origin_step == 12


def test_hours_that_are_never_planned_do_not_pile_up_forecasts():
    """Rejected observations plan nothing; the forecasts held stay the newest two at most."""
    planner = Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(10, 1))
    for k in range(10, 60):
        planner.on_forecast(forecast(k, v_f=1))
    assert [f.origin_step for f in planner.forecasts] == [58, 59]
    plan = planner.on_state(PlanningState.from_observation(state(59)))
    assert plan.ok and plan.forecast_origin_step == 59
