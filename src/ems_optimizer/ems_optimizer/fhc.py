"""Fixed Horizon Control battery schedule as one parametric CasADi problem (no ROS here).

The LP of DESIGN.md section 5 is built once, symbolically in every input that changes from one
solve to the next (forecast, prices, initial SOC, battery data, normalisers); each `solve` only
evaluates the already-built solver with a new parameter vector and new variable bounds.

Decision vector x = [c, d, soc, u_p, u_e, u_r] (each flattened row-major from the shapes below):
  c, d, soc  (B, H)     charge / discharge (building side, kWh per hour), SOC at the end of hour t
  u_p        (N, H)     epigraph of max(0, p_t * sum_b net[s, b, t])
  u_e        (N, B, H)  epigraph of max(0, e_t * net[s, b, t])
  u_r        (N, H)     epigraph of |sum_b net[s, :, t] - sum_b net[s, :, t-1]| (if lambda > 0)
Without switching costs the ramp epigraph is left out: a variable with no cost and no upper
bound would send an interior-point solver's barrier term to infinity.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

# "piqp" (sparse proximal interior point, via casadi.qpsol) is exact and ~5-10x faster than
# Ipopt here. Not offered: "osqp" (first order, not exact enough) and "highs", whose QP solver
# cycles on this problem, printing "dimension mismatch" forever (cf. ERGO-Code/HiGHS#1583).
SOLVERS = ("ipopt", "piqp")
_SUCCESS = {"ipopt": "Solve_Succeeded", "piqp": "solved"}

# CityLearn's capacity-power curve [[0, 1], [0.8, 1], [1, 0.2]]: above 80 % SOC the power limit
# falls linearly to 20 % of nominal, i.e. limit / P = CURVE_A - CURVE_B * SOC / C (and <= 1).
CURVE_A, CURVE_B = 4.2, 4.0

_IPOPT_OPTS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "error_on_fail": False,
    "ipopt.tol": 1e-10,
    "ipopt.mu_strategy": "adaptive",
    # Mehrotra's predictor-corrector (for convex problems): ~19 instead of ~26 iterations here.
    "ipopt.mehrotra_algorithm": "yes",
    # The problem is a QP: tell Ipopt so it evaluates derivatives once per solve.
    "ipopt.hessian_constant": "yes",
    "ipopt.jac_c_constant": "yes",
    "ipopt.jac_d_constant": "yes",
}
_CONIC_OPTS = {
    # 250 iterations (PIQP's default) fell short on 2 of 8759 hours of a year; 1000 leaves margin.
    "piqp": {"piqp.eps_abs": 1e-10, "piqp.eps_rel": 1e-12, "piqp.max_iter": 1000, "piqp.verbose": False},
}


@dataclass(frozen=True)
class FhcSolution:
    """One FHC plan. Arrays are (B, H); `objective` is the LP objective (no epsilon term)."""

    energy_kwh: np.ndarray  # c - d: building-side battery energy, + charge
    soc_kwh: np.ndarray  # planned SOC at the end of each hour
    objective: float
    status: str  # "optimal", or the solver's reason for failing
    solve_time_s: float
    solver: str


class FhcProblem:
    """Parametric FHC problem for `n_buildings` batteries, built once and solved many times.

    `epsilon` weighs the tie-breaking term epsilon * sum(c^2 + d^2) (kWh^-2, against an objective
    normalised to about 1 per term). The LP's marginal costs are around 1e-3 per kWh, so the
    default 1e-7 selects one LP optimum without moving the LP objective (exact regularisation);
    1e-6 already shifted it by up to 4e-7 relative in the tests, 1e-4 by up to 4e-3.
    """

    def __init__(self, n_buildings: int, horizon: int = 24, n_scenarios: int = 1,
                 switching_weight: float = 0.5, solver: str = "ipopt", epsilon: float = 1e-7,
                 power_curve: bool = True):
        if solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {SOLVERS}, got {solver!r}")
        if min(n_buildings, horizon, n_scenarios) < 1:
            raise ValueError("n_buildings, horizon and n_scenarios must be >= 1")
        if not (np.isfinite(switching_weight) and switching_weight >= 0):
            raise ValueError(f"switching_weight: expected a finite value >= 0, "
                             f"got {switching_weight}")
        if not (np.isfinite(epsilon) and epsilon > 0):
            raise ValueError(f"epsilon: expected a finite value > 0, got {epsilon}")
        B, H, N = n_buildings, horizon, n_scenarios
        self.n_buildings, self.horizon, self.n_scenarios = B, H, N
        self.switching_weight = float(switching_weight)
        self.solver, self.epsilon, self.power_curve = solver, float(epsilon), power_curve
        ramp = self.switching_weight > 0

        # Parameter vector, in this order; `solve` fills it from the same names.
        self._p_sizes = {"forecast": N * B * H, "price": H, "carbon": H, "prev": 1, "soc0": B,
                         "eta": B, "power": B, "inv_capacity": B, "k_p": N, "k_e": N, "k_r": N}
        p = ca.SX.sym("p", sum(self._p_sizes.values()))
        par, i = {}, 0
        for name, size in self._p_sizes.items():
            par[name], i = p[i:i + size], i + size

        def mat(v, rows, cols):  # row-major flat vector -> (rows, cols)
            return ca.reshape(v, cols, rows).T

        def col(v):  # (B,) -> (B, H) repeated along the horizon
            return ca.repmat(v, 1, H)

        x_sizes = [B * H] * 3 + [N * H, N * B * H] + ([N * H] if ramp else [])
        x = ca.SX.sym("x", sum(x_sizes))
        parts = ca.vertsplit(x, list(np.cumsum([0] + x_sizes)))
        c, d, soc = (mat(v, B, H) for v in parts[:3])
        price, carbon = par["price"].T, par["carbon"].T
        eta = col(par["eta"])
        soc_prev = ca.horzcat(par["soc0"], soc[:, :-1])

        g_eq = [ca.vec((soc - soc_prev - eta * c + d / eta).T)]
        g_le = []  # each entry <= 0
        if power_curve:
            limit = col(par["power"]) * (CURVE_A - CURVE_B * soc_prev * col(par["inv_capacity"]))
            g_le += [ca.vec((c - limit).T), ca.vec((d - limit).T)]
        f = self.epsilon * (ca.sumsqr(c) + ca.sumsqr(d))
        forecast = mat(par["forecast"], N * B, H)
        for s in range(N):
            net = forecast[s * B:(s + 1) * B, :] + c - d
            district = ca.sum1(net)
            u_p = parts[3][s * H:(s + 1) * H].T
            u_e = mat(parts[4][s * B * H:(s + 1) * B * H], B, H)
            g_le += [ca.vec(price * district - u_p),
                     ca.vec((ca.repmat(carbon, B, 1) * net - u_e).T)]
            f += par["k_p"][s] * ca.sum2(u_p) + par["k_e"][s] * ca.sum1(ca.sum2(u_e))
            if ramp:
                u_r = parts[5][s * H:(s + 1) * H].T
                step = district - ca.horzcat(par["prev"], district[:, :-1])
                g_le += [ca.vec(step - u_r), ca.vec(-step - u_r)]
                f += par["k_r"][s] * ca.sum2(u_r)
        g = ca.vertcat(*g_eq, *g_le)
        n_eq = B * H
        self._lbg = np.concatenate([np.zeros(n_eq), np.full(g.numel() - n_eq, -np.inf)])
        self._ubg = np.zeros(g.numel())
        self._nx = x.numel()
        self._x0 = np.zeros(self._nx)

        problem = {"x": x, "p": p, "f": f, "g": g}
        if solver == "ipopt":
            self._solver = ca.nlpsol("fhc", "ipopt", problem, _IPOPT_OPTS)
        else:
            opts = {"print_time": False, "error_on_fail": False, **_CONIC_OPTS[solver]}
            self._solver = ca.qpsol("fhc", solver, problem, opts)

    def solve(self, soc0, capacity, nominal_power, efficiency, forecast, weights, price, carbon,
              prev_district_net: float) -> FhcSolution:
        """Plan the next `horizon` hours.

        forecast[s, b, t] is scenario s's uncontrollable net load of building b in hour t (kWh);
        weights[s] > 0 its weight in the objective (1/N for equiprobable scenarios);
        prev_district_net the last measured district net consumption (the ramp before hour 0).
        soc0 is clipped into [0, capacity]: capacity fade can leave SOC a hair above capacity.
        A solver failure is reported in `status`, never raised.
        """
        B, H, N = self.n_buildings, self.horizon, self.n_scenarios
        soc0, capacity, power, eta = (_array(name, v, (B,)) for name, v in (
            ("soc0", soc0), ("capacity", capacity), ("nominal_power", nominal_power),
            ("efficiency", efficiency)))
        forecast = _array("forecast", forecast, (N, B, H))
        weights = _array("weights", weights, (N,))
        price, carbon = _array("price", price, (H,)), _array("carbon", carbon, (H,))
        prev = float(_array("prev_district_net", prev_district_net, ()))
        _positive("capacity", capacity)
        _positive("nominal_power", nominal_power)
        _positive("weights", weights)
        if np.any(eta <= 0) or np.any(eta > 1):
            raise ValueError(f"efficiency: expected values in (0, 1], got {eta}")
        soc0 = np.clip(soc0, 0.0, capacity)

        base_p, base_e, base_r = (np.where(np.abs(v) < 1e-12, 1.0, v) for v in
                                  lp_terms(forecast, price, carbon, prev))
        values = {"forecast": forecast.ravel(), "price": price, "carbon": carbon, "prev": [prev],
                  "soc0": soc0, "eta": eta, "power": power, "inv_capacity": 1.0 / capacity,
                  "k_p": weights / base_p, "k_e": weights / base_e,
                  "k_r": self.switching_weight * weights / base_r}
        p = np.concatenate([np.asarray(values[k], float) for k in self._p_sizes])
        ubx = np.full(self._nx, np.inf)
        ubx[:2 * B * H] = np.tile(np.repeat(power, H), 2)
        ubx[2 * B * H:3 * B * H] = np.repeat(capacity, H)

        start = time.perf_counter()
        result = self._solver(x0=self._x0, p=p, lbx=0.0, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        solve_time = time.perf_counter() - start
        stats = self._solver.stats()
        xs = np.asarray(result["x"]).ravel()
        c, d, soc = (xs[k * B * H:(k + 1) * B * H].reshape(B, H) for k in range(3))
        energy = c - d
        status = str(stats.get("return_status", "failed"))
        if status == _SUCCESS[self.solver]:
            status = "optimal" if np.all(np.isfinite(xs)) else "non-finite solution"
        terms = lp_terms(forecast + energy, price, carbon, prev)
        objective = float(weights @ (terms[0] / base_p + terms[1] / base_e
                                     + self.switching_weight * terms[2] / base_r))
        return FhcSolution(energy, soc, objective, status, solve_time, self.solver)


def lp_terms(net: np.ndarray, price: np.ndarray, carbon: np.ndarray, prev_district_net: float):
    """Per-scenario cost, carbon and ramping sums of net[s, b, t] (the normalisers on ŷ alone)."""
    district = net.sum(axis=1)
    cost = np.maximum(0.0, price * district).sum(axis=1)
    emissions = np.maximum(0.0, carbon * net).sum(axis=(1, 2))
    steps = np.diff(district, axis=1, prepend=prev_district_net)
    return cost, emissions, np.abs(steps).sum(axis=1)


def _array(name, value, shape):
    # C order always: numpy's sums depend on memory layout in the last bits, and the solver
    # magnifies those bits, so equal inputs must also be laid out alike (graph == inproc).
    a = np.array(value, dtype=float, order="C")
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite values")
    return a


def _positive(name, a):
    if np.any(a <= 0):
        raise ValueError(f"{name}: expected values > 0, got {a}")
