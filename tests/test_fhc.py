"""FhcProblem against an independently written LP solved by scipy's HiGHS."""
import numpy as np
import pytest
import scipy.optimize
import scipy.sparse

from ems_optimizer import fhc
from ems_optimizer.fhc import FhcProblem

ETA = np.sqrt(0.9)


def reference_lp(soc0, cap, power, eta, yhat, w, price, carbon, prev, lam, curve):
    """Optimum of the FHC LP (no epsilon), built as matrices for linprog, loop by loop."""
    N, B, H = yhat.shape
    n = {"c": B * H, "d": B * H, "s": B * H, "up": N * H, "ue": N * B * H, "ur": N * H}
    off = dict(zip(n, np.cumsum([0] + list(n.values()))))
    nx = sum(n.values())

    def c(b, t): return off["c"] + b * H + t
    def d(b, t): return off["d"] + b * H + t
    def s(b, t): return off["s"] + b * H + t
    def up(k, t): return off["up"] + k * H + t
    def ue(k, b, t): return off["ue"] + (k * B + b) * H + t
    def ur(k, t): return off["ur"] + k * H + t

    def nonzero(v):
        return v if abs(v) >= 1e-12 else 1.0

    A_eq, b_eq, A_ub, b_ub = [], [], [], []
    for b in range(B):
        for t in range(H):
            row = {s(b, t): 1.0, c(b, t): -eta[b], d(b, t): 1.0 / eta[b]}
            if t > 0:
                row[s(b, t - 1)] = -1.0
            A_eq.append(row)
            b_eq.append(soc0[b] if t == 0 else 0.0)
            if curve:  # x_t <= P*(4.2 - 4*soc_{t-1}/C)
                for var in (c, d):
                    row = {var(b, t): 1.0}
                    if t > 0:
                        row[s(b, t - 1)] = 4.0 * power[b] / cap[b]
                    A_ub.append(row)
                    b_ub.append(power[b] * (4.2 - (4.0 * soc0[b] / cap[b] if t == 0 else 0.0)))
    cost = np.zeros(nx)
    for k in range(N):
        dist = yhat[k].sum(axis=0)
        bp = nonzero(sum(max(0.0, price[t] * dist[t]) for t in range(H)))
        be = nonzero(sum(max(0.0, carbon[t] * yhat[k, b, t]) for b in range(B) for t in range(H)))
        br = nonzero(sum(abs(dist[t] - (dist[t - 1] if t else prev)) for t in range(H)))
        for t in range(H):
            cost[up(k, t)] = w[k] / bp
            cost[ur(k, t)] = lam * w[k] / br
            # price * sum_b (yhat + c - d) <= up
            row = {up(k, t): -1.0}
            for b in range(B):
                row[c(b, t)] = price[t]
                row[d(b, t)] = -price[t]
            A_ub.append(row)
            b_ub.append(-price[t] * dist[t])
            for b in range(B):
                cost[ue(k, b, t)] = w[k] / be
                A_ub.append({ue(k, b, t): -1.0, c(b, t): carbon[t], d(b, t): -carbon[t]})
                b_ub.append(-carbon[t] * yhat[k, b, t])
            # +-(D_t - D_{t-1}) <= ur, with D = dist + sum_b (c - d)
            for sign in (1.0, -1.0):
                row = {ur(k, t): -1.0}
                for b in range(B):
                    row[c(b, t)] = sign
                    row[d(b, t)] = -sign
                    if t > 0:
                        row[c(b, t - 1)] = -sign
                        row[d(b, t - 1)] = sign
                A_ub.append(row)
                b_ub.append(-sign * (dist[t] - (dist[t - 1] if t else prev)))
    bounds = ([(0, power[b]) for b in range(B) for _ in range(H)] * 2
              + [(0, cap[b]) for b in range(B) for _ in range(H)]
              + [(0, None)] * (n["up"] + n["ue"] + n["ur"]))
    res = scipy.optimize.linprog(cost, A_ub=_sparse(A_ub, nx), b_ub=b_ub, A_eq=_sparse(A_eq, nx),
                                 b_eq=b_eq, bounds=bounds, method="highs")
    assert res.status == 0, res.message
    return res.fun


def _sparse(rows, nx):
    i = [r for r, row in enumerate(rows) for _ in row]
    j = [col for row in rows for col in row]
    v = [val for row in rows for val in row.values()]
    return scipy.sparse.csr_matrix((v, (i, j)), shape=(len(rows), nx))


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


CASES = [(seed, lam, curve) for seed in range(18) for lam, curve in [(0.0, True), (0.5, False)]]


@pytest.mark.parametrize("seed,lam,curve", CASES)
@pytest.mark.parametrize("solver", ["ipopt", "piqp"])
def test_matches_reference_lp(seed, lam, curve, solver):
    rng = np.random.default_rng(seed)
    B, H, N = int(rng.integers(1, 8)), int(rng.integers(2, 25)), int(rng.integers(1, 6))
    inst = random_instance(rng, B, H, N)
    sol = FhcProblem(B, H, N, switching_weight=lam, solver=solver, power_curve=curve).solve(**inst)
    assert sol.status == "optimal"
    assert sol.energy_kwh.shape == sol.soc_kwh.shape == (B, H)
    ref = reference_lp(inst["soc0"], inst["capacity"], inst["nominal_power"], inst["efficiency"],
                       inst["forecast"], inst["weights"], inst["price"], inst["carbon"],
                       inst["prev_district_net"], lam, curve)
    assert sol.objective == pytest.approx(ref, rel=1e-6, abs=1e-9)
    assert_feasible(sol, inst, curve)


@pytest.mark.parametrize("solver", ["ipopt", "piqp"])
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


@pytest.mark.parametrize("field,value,message", [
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
])
def test_invalid_input_names_the_field(field, value, message):
    problem = FhcProblem(7, 24, 1)
    with pytest.raises(ValueError) as err:
        problem.solve(**{**_good_inputs(), field: value})
    assert message in str(err.value)


def test_invalid_constructor_arguments():
    with pytest.raises(ValueError, match="solver"):
        FhcProblem(2, solver="osqp")
    with pytest.raises(ValueError, match="switching_weight"):
        FhcProblem(2, switching_weight=-1.0)


def test_solver_failure_is_reported_not_raised(monkeypatch):
    monkeypatch.setitem(fhc._IPOPT_OPTS, "ipopt.max_iter", 1)
    sol = FhcProblem(7, 24, 1, solver="ipopt").solve(**_good_inputs())
    assert sol.status == "Maximum_Iterations_Exceeded"
