"""FhcProblem against an independently written LP solved by scipy's HiGHS."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ems_optimizer import fhc
from ems_optimizer.fhc import FhcProblem, pwl_pieces
from reference_lp import reference_lp

ETA = np.sqrt(0.9)


def random_instance(rng, B, H, N):
    cap = rng.uniform(2.0, 10.0, B)
    return dict(
        soc0=cap * rng.choice([0.0, 1.0, rng.uniform()], B),
        capacity=cap,
        nominal_power=rng.uniform(1.0, 6.0, B),
        efficiency=np.full(B, ETA),
        forecast=rng.normal(0.5, 3.0, (N, B, H)),
        weights=rng.dirichlet(np.ones(N)),
        price=rng.uniform(0.05, 0.6, H),
        carbon=rng.uniform(0.1, 0.5, H),
        prev_district_net=float(rng.normal(0.0, 5.0)),
    )


def assert_feasible(sol, inst, curve, tol=1e-6):
    """The plan is realisable: SOC within [0, C] and each hour's (energy, ΔSOC) pair comes from
    c, d in [0, limit] (c - d = energy, ΔSOC = η c - d / η has exactly one solution in c, d)."""
    cap, power, eta = (inst[k][:, None] for k in ("capacity", "nominal_power", "efficiency"))
    soc = sol.soc_kwh
    assert np.all(soc >= -tol) and np.all(soc <= cap + tol)
    soc_prev = np.hstack([inst["soc0"][:, None], soc[:, :-1]])
    delta = soc - soc_prev
    c = (delta - sol.energy_kwh / eta) / (eta - 1 / eta)
    d = c - sol.energy_kwh
    limit = np.minimum(power, power * (4.2 - 4.0 * soc_prev / cap)) if curve else power
    for x in (c, d):
        assert np.all(x >= -tol) and np.all(x <= limit + tol)


CASES = [
    (seed, lam, curve)
    for seed in range(12)
    for lam, curve in [(0.0, True), (0.5, False), (0.5, True)]
]


@pytest.mark.parametrize("seed,lam,curve", CASES)
@pytest.mark.parametrize("solver", ["ipopt", "piqp", "ipm"])
def test_matches_reference_lp(seed, lam, curve, solver):
    rng = np.random.default_rng(seed)
    B, H, N = int(rng.integers(1, 8)), int(rng.integers(1, 25)), int(rng.integers(1, 6))
    if seed == 0:  # the smallest problem: one battery, one hour
        B, H = 1, 1
    inst = random_instance(rng, B, H, N)
    sol = FhcProblem(B, H, N, switching_weight=lam, solver=solver, power_curve=curve).solve(**inst)
    assert sol.status == "optimal"
    assert sol.energy_kwh.shape == sol.soc_kwh.shape == (B, H)
    ref = reference_lp(inst, lam, curve)
    assert sol.objective == pytest.approx(ref, rel=1e-6, abs=1e-9)
    assert_feasible(sol, inst, curve)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("solver", ["ipopt", "piqp"])
def test_peak_term_matches_reference_lp(seed, solver):
    """The peak term against the reference's rows, with references that bind, that do not, and
    hours left out of the term (a window that has not started)."""
    rng = np.random.default_rng(100 + seed)
    B, H, N = int(rng.integers(1, 5)), int(rng.integers(2, 13)), int(rng.integers(1, 5))
    inst = random_instance(rng, B, H, N)
    district = inst["forecast"].sum(axis=1)
    ref = np.full(H, np.quantile(district, rng.uniform(0.3, 1.0)) + rng.choice([0.0, 2.0]))
    ref[int(rng.integers(1, H + 1)) :] = np.inf
    inst["peak_ref"] = ref
    weight = float(rng.choice([0.3, 3.0, 30.0]))
    sol = FhcProblem(B, H, N, switching_weight=0.5, solver=solver, peak_weight=weight).solve(
        **inst
    )
    assert sol.status == "optimal"
    expected = reference_lp(inst, 0.5, peak_weight=weight)
    assert sol.objective == pytest.approx(expected, rel=1e-6, abs=1e-9)
    assert expected > reference_lp(inst, 0.5) - 1e-9  # the term can only add
    assert_feasible(sol, inst, True)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("solver", ["ipopt", "piqp", "ipm"])
def test_terminal_value_matches_reference_lp(seed, solver):
    rng = np.random.default_rng(200 + seed)
    B, H, N = int(rng.integers(1, 5)), int(rng.integers(1, 13)), int(rng.integers(1, 5))
    inst = random_instance(rng, B, H, N)
    value = float(rng.choice([0.3, 0.8, 1.0]))
    sol = FhcProblem(B, H, N, 0.5, solver=solver, terminal_value=value).solve(**inst)
    assert sol.status == "optimal"
    expected = reference_lp(inst, 0.5, terminal_value=value)
    assert sol.objective == pytest.approx(expected, rel=1e-6, abs=1e-9)
    assert_feasible(sol, inst, True)


def test_a_terminal_value_trades_around_an_average_hour():
    """Full batteries, dear and cheap hours alternating: without a value the plan spends all the
    energy by the end; with it, energy is worth an average hour's saving, so the plan charges in
    the cheap hours and discharges in the dear ones, at the power limit, and ends nearly full."""
    B, H, power, eta = 2, 6, 1.0, 0.9
    inst = dict(
        soc0=np.full(B, 5.0),
        capacity=np.full(B, 5.0),
        nominal_power=np.full(B, power),
        efficiency=np.full(B, eta),
        forecast=np.full((1, B, H), 3.0),
        weights=np.ones(1),
        price=np.array([0.5, 0.1, 0.5, 0.1, 0.5, 0.1]),
        carbon=np.full(H, 0.0),
        prev_district_net=6.0,
    )
    cut = FhcProblem(B, H, 1, 0.0, solver="piqp", power_curve=False).solve(**inst)
    kept = FhcProblem(B, H, 1, 0.0, solver="piqp", power_curve=False, terminal_value=1.0)
    kept = kept.solve(**inst)
    np.testing.assert_allclose(cut.soc_kwh[:, -1], 0.0, atol=1e-5)
    np.testing.assert_allclose(kept.energy_kwh, np.tile([-power, power], (B, 3)), atol=1e-5)
    np.testing.assert_allclose(kept.soc_kwh[:, -1], 5.0 - 3 * power / eta + 3 * power * eta)


def test_a_heavy_peak_term_shaves_the_peak():
    """A large weight lowers the district's planned peak against the plan without the term."""
    rng = np.random.default_rng(7)
    B, H = 3, 24
    inst = random_instance(rng, B, H, 1)
    inst["soc0"] = inst["capacity"]  # full batteries: energy to shave with
    inst["forecast"] = np.abs(inst["forecast"])
    inst["forecast"][0, :, 18] += 4.0  # an evening peak
    district = inst["forecast"][0].sum(axis=0)
    plain = FhcProblem(B, H, 1, solver="piqp").solve(**inst)
    inst["peak_ref"] = np.full(H, np.median(district))
    shaved = FhcProblem(B, H, 1, solver="piqp", peak_weight=100.0).solve(**inst)
    peak = [(district + s.energy_kwh.sum(axis=0)).max() for s in (plain, shaved)]
    assert peak[1] < peak[0] - 0.5, peak


def test_peak_term_without_references_changes_nothing():
    rng = np.random.default_rng(3)
    inst = random_instance(rng, 2, 6, 3)
    plain = FhcProblem(2, 6, 3, solver="piqp").solve(**inst)
    with_term = FhcProblem(2, 6, 3, solver="piqp", peak_weight=5.0).solve(**inst)
    assert with_term.objective == pytest.approx(plain.objective, rel=1e-7)
    with pytest.raises(ValueError, match="peak_ref"):
        FhcProblem(2, 6, 3, solver="piqp", peak_weight=5.0).solve(**inst, peak_ref=[1.0] * 5)
    with pytest.raises(ValueError, match="peak_weight"):
        FhcProblem(2, 6, 3, peak_weight=-1.0)


@pytest.mark.parametrize("solver", ["ipopt", "piqp", "ipm"])
def test_reuse_matches_fresh_build(solver):
    rng = np.random.default_rng(123)
    B, H, N = 3, 12, 2
    reused = FhcProblem(B, H, N, solver=solver)
    for _ in range(3):
        inst = random_instance(rng, B, H, N)
        a, b = reused.solve(**inst), FhcProblem(B, H, N, solver=solver).solve(**inst)
        assert a.objective == pytest.approx(b.objective, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(a.energy_kwh, b.energy_kwh, atol=1e-6)
        np.testing.assert_allclose(a.soc_kwh, b.soc_kwh, atol=1e-6)


def _good_inputs():
    return random_instance(np.random.default_rng(0), 7, 24, 1)


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("forecast", np.zeros((1, 7, 23)), "forecast: expected shape (1, 7, 24), got (1, 7, 23)"),
        ("price", np.zeros(25), "price: expected shape (24,)"),
        ("soc0", np.zeros(6), "soc0: expected shape (7,)"),
        ("weights", np.ones(2), "weights: expected shape (1,)"),
        ("carbon", np.r_[np.nan, np.ones(23)], "carbon: non-finite"),
        ("forecast", np.full((1, 7, 24), np.inf), "forecast: non-finite"),
        ("prev_district_net", np.nan, "prev_district_net: non-finite"),
        ("capacity", np.zeros(7), "capacity: expected values > 0"),
        ("efficiency", np.full(7, 1.2), "efficiency: expected values in (0, 1]"),
        ("weights", np.zeros(1), "weights: expected values > 0"),
        ("price", np.r_[-0.1, np.ones(23)], "price: expected values >= 0"),
        ("carbon", np.r_[-0.1, np.ones(23)], "carbon: expected values >= 0"),
    ],
)
def test_invalid_input_names_the_field(field, value, message):
    problem = FhcProblem(7, 24, 1)
    with pytest.raises(ValueError) as err:
        problem.solve(**{**_good_inputs(), field: value})
    assert message in str(err.value)


def test_invalid_constructor_arguments():
    with pytest.raises(ValueError, match="solver"):
        FhcProblem(2, solver="osqp")
    with pytest.raises(ValueError, match="peak_weight: the ipm solver has no peak term"):
        FhcProblem(2, solver="ipm", peak_weight=1.0)
    with pytest.raises(ValueError, match="switching_weight"):
        FhcProblem(2, switching_weight=-1.0)


def test_solver_failure_is_reported_not_raised(monkeypatch):
    monkeypatch.setitem(fhc._IPOPT_OPTS, "ipopt.max_iter", 1)
    sol = FhcProblem(7, 24, 1, solver="ipopt").solve(**_good_inputs())
    assert sol.status == "Maximum_Iterations_Exceeded"


@settings(max_examples=100, deadline=None)
@given(arrays(float, st.integers(1, 12), elements=st.floats(-10, 10)), st.data())
def test_pwl_pieces_max_equals_the_weighted_sum(offsets, data):
    """max_j (slope_j z + icpt_j) == sum_s w_s max(0, o_s + z) everywhere,
    with and without piece 0."""
    n = offsets.size
    weights = data.draw(arrays(float, n, elements=st.floats(0, 5)))
    z = np.linspace(-15, 15, 301)
    exact = (weights * np.maximum(0.0, offsets + z[:, None])).sum(axis=1)
    for first in (False, True):
        slopes, icpts = pwl_pieces(weights, offsets, first=first)
        assert slopes.shape == (n + first,)
        pieces = np.max(slopes * z[:, None] + icpts, axis=1)
        if not first:  # piece 0 (the zero function) is the bound u >= 0
            pieces = np.maximum(pieces, 0.0)
        np.testing.assert_allclose(pieces, exact, atol=1e-9 * (1 + np.abs(exact).max()))


def test_pwl_pieces_broadcast_over_functions():
    offsets = np.array([[[1.0, -2.0, 0.5]], [[0.0, 0.0, 3.0]]])  # (2, 1, 3): two functions
    weights = np.array([0.2, 0.3, 0.5])
    slopes, icpts = pwl_pieces(weights, offsets)
    for f in range(2):
        for z in (-4.0, -1.0, 0.3, 2.5):
            exact = (weights * np.maximum(0, offsets[f, 0] + z)).sum()
            assert max(0.0, np.max(slopes[f, 0] * z + icpts[f, 0])) == pytest.approx(exact)


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["piqp", "ipm"])
def test_full_scale_stochastic_instance_matches_reference_lp(solver):
    """7 buildings x 75 scenarios x 24 h, the study's scale (HiGHS takes seconds on this one)."""
    rng = np.random.default_rng(75)
    B, H, N = 7, 24, 75
    inst = random_instance(rng, B, H, N)
    yhat = rng.uniform(-1.0, 3.0, (B, H))
    inst["forecast"] = yhat * (
        1 + 0.4 * rng.standard_normal((N, B, H))
    )  # gaussian_proportional-like
    inst["weights"] = np.full(N, 1.0 / N)
    sol = FhcProblem(B, H, N, switching_weight=0.5, solver=solver).solve(**inst)
    assert sol.status == "optimal"
    ref = reference_lp(inst, 0.5)
    assert sol.objective == pytest.approx(ref, rel=1e-6)
    assert_feasible(sol, inst, True)
