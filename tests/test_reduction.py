"""Scenario reduction (fast forward selection) against hand cases and brute force."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_planner import B, H, state

from ems_core.schedule import ReplanSchedule
from ems_optimizer.factory import make_planner, planned_scenarios
from ems_optimizer.fhc import FhcProblem
from ems_optimizer.planner import EffectiveForecast, Planner, PlanningState
from ems_optimizer.reduction import distances, forward_selection


def test_two_clusters_keep_one_each_with_their_weight():
    scen = np.array([0.0, 0.1, 10.0, 10.2, 10.3])[:, None]
    idx, w = forward_selection(scen, np.full(5, 0.2), 2)
    assert idx.tolist() == [2, 0]  # the weighted medoid first (10: 20.4 against 10.2's 20.6)
    np.testing.assert_allclose(w, [0.6, 0.4])


def test_all_or_none_keeps_them_as_they_are():
    scen = np.arange(6.0).reshape(3, 2)
    for k in (0, 3, 7):
        idx, w = forward_selection(scen, [0.2, 0.3, 0.5], k)
        assert idx.tolist() == [0, 1, 2] and w.tolist() == [0.2, 0.3, 0.5]


def test_duplicates_keep_their_weight_together():
    scen = np.array([[1.0], [1.0], [5.0]])
    idx, w = forward_selection(scen, [0.25, 0.25, 0.5], 2)
    assert sorted(idx.tolist())[1] == 2 and w.sum() == pytest.approx(1.0)
    assert w[idx.tolist().index(2)] == pytest.approx(0.5)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(2, 9),
    k=st.integers(1, 8),
    dim=st.integers(1, 4),
    seed=st.integers(0, 2**31 - 1),
)
def test_greedy_steps_are_brute_force_optimal_and_weights_are_conserved(n, k, dim, seed):
    rng = np.random.default_rng(seed)
    scen = rng.normal(size=(n, dim))
    weights = rng.dirichlet(np.ones(n))
    idx, w = forward_selection(scen, weights, k)
    kk = min(k, n)
    assert len(set(idx.tolist())) == len(idx) == kk
    assert w.sum() == pytest.approx(weights.sum()) and np.all(w > 0)
    d = distances(scen)
    np.testing.assert_allclose(d, np.linalg.norm(scen[:, None] - scen[None], axis=2), atol=1e-12)
    assert np.all(np.diag(d) == 0)
    if kk < n:
        # each pick minimises the weighted distance to the kept set, given the picks before
        for j in range(kk):

            def cost(extra):
                return weights @ d[:, list(idx[:j]) + [extra]].min(axis=1)

            best = min(cost(u) for u in range(n) if u not in idx[:j])
            assert cost(idx[j]) == pytest.approx(best, abs=1e-12)
        # each dropped scenario's weight went to its nearest kept one
        owner = idx[np.argmin(d[:, idx], axis=1)]
        owner[idx] = idx
        np.testing.assert_allclose(w, [weights[owner == i].sum() for i in idx])


def test_the_planner_plans_the_reduced_set():
    """K = 1 of 3 scenarios: the plan is the 1-scenario plan of the medoid, weight 1."""
    base = np.ones((1, B, H + 3)) + np.arange(H + 3)
    scen = np.concatenate([base, base + 0.1, base + 3.0])
    fc = EffectiveForecast(10, 14, scen, np.full(3, 1 / 3))
    planner = Planner(
        FhcProblem(B, H, 3, 0.5, solver="piqp"), ReplanSchedule(10, 1), 0, plan_scenarios=1
    )
    planner.on_forecast(fc)
    plan = planner.on_state(PlanningState.from_observation(state(10)))
    alone = Planner(FhcProblem(B, H, 1, 0.5, solver="piqp"), ReplanSchedule(10, 1), 0)
    alone.on_forecast(EffectiveForecast(10, 14, scen[1:2], np.ones(1)))
    ref = alone.on_state(PlanningState.from_observation(state(10)))
    assert plan.ok and ref.ok
    np.testing.assert_allclose(plan.energy_kwh, ref.energy_kwh, atol=1e-6)
    assert plan.objective == pytest.approx(ref.objective, rel=1e-9)
    with pytest.raises(ValueError, match="plan_scenarios"):
        Planner(FhcProblem(B, H, 3, 0.5), ReplanSchedule(10, 1), plan_scenarios=-1)


def test_the_settings_size_the_problem_by_the_planned_count():
    cfg = {"forecast": "scenarios", "n_scenarios": 75}
    assert make_planner({**cfg, "plan_scenarios": 20}, 2).problem.n_scenarios == 20
    assert make_planner(cfg, 2).problem.n_scenarios == 75
    full = {"forecast": "scenarios", "n_scenarios": 10, "plan_scenarios": 20}
    assert planned_scenarios(full) == 10
    assert planned_scenarios({"forecast": "point", "n_scenarios": 75, "plan_scenarios": 5}) == 1
