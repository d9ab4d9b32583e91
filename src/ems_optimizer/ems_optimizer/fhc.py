"""Fixed Horizon Control battery schedule as one parametric CasADi problem (no ROS here).

The LP of docs/design.md section 5 is built once, symbolically in every input that changes from one
solve to the next; each `solve` only evaluates the already-built solver with a new parameter
vector and new variable bounds.

The scenario mean of the objective is a sum of convex piecewise-linear functions of few scalars
(Y = district forecast, dY its hourly step, X = district battery energy, k_* = weight / base):
  cost,    hour t:         sum_s k_p[s] p_t max(0, Y[s, t] + X_t)
  carbon,  building b, t:  sum_s k_e[s] e_t max(0, yhat[s, b, t] + x[b, t])    x = c - d
  ramping, hour t:         sum_s k_r[s] |dY[s, t] + X_t - X_{t-1}|
  peak (optional):         sum_s k_k[s] max(0, max_t (Y[s, t] + X_t - M_t))
The peak term stands for the load-factor KPI, which no hourly term sees: M_t is the highest
district net consumption measured so far in hour t's load-factor window (peak.py), so only a new
peak costs, by how much it rises relative to M.
With a terminal value f > 0 the energy left in building b's battery at the horizon's end earns
  v_b = f * eta_b * mean_t sum_s w[s] (p_t / base_p[s] + e_t / base_e[s])
per kWh: the marginal value, in the objective's units, of a kWh discharged at an average hour of
the horizon while importing, instead of a hard cut where stored energy is worth nothing.
Each such function with N breakpoints is exactly the maximum of its N + 1 affine pieces
(`pwl_pieces`), so one epigraph variable with N + 1 rows per function replaces the one epigraph
variable per scenario of the plain LP: the solver's KKT systems keep the size of one schedule
whatever N is. Same LP, same optimum (tests/test_fhc.py checks it against the plain LP in HiGHS).

Decision vector x = [c, d, soc, X, x_net, u_p, u_e, u_r, u_k] (each flattened row-major):
  c, d, soc  (B, H)  charge / discharge (building side, kWh per hour), SOC at the end of hour t
  X          (H,)    sum_b (c - d)
  x_net      (B, H)  c - d, its own variable: each carbon row then reads two numbers (x_net, u_e)
                     instead of three, and those rows are most of the problem (faster solves)
  u_p        (H,)    epigraph of the cost function of hour t
  u_e        (B, H)  epigraph of the carbon function of building b in hour t
  u_r        (H,)    epigraph of the ramping function of hour t (only if lambda > 0)
  u_k        (N,)    scenario s's rise of the window's peak (only if peak_weight > 0)
Without switching costs the ramp epigraph is left out: a variable with no cost and no upper
bound would send an interior-point solver's barrier term to infinity.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ems_core import settings
from ems_core.status import SolveStatus

# "piqp" (sparse proximal interior point, via casadi.qpsol) is exact and ~5-10x faster than
# Ipopt here. "ipm" (ipm.py) solves the same problem without CasADi, by an interior point
# method that follows its structure: no build, and work per iteration linear in the district.
# Not offered: "osqp" (first order, not exact enough) and "highs", whose QP solver
# cycles on this problem, printing "dimension mismatch" forever (cf. ERGO-Code/HiGHS#1583).
SOLVERS = settings.SOLVERS  # the names are the settings'
# `auto` picks ipm from this many buildings x scenarios on: below it PIQP's sparse factorisation
# beats ipm's per-iteration overhead (docs/results.md, "A solver built for the problem").
AUTO_IPM_FROM = 200
_SUCCESS = {"ipopt": "Solve_Succeeded", "piqp": "solved", "ipm": "solved"}  # each one's word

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
    # Condensing the inequalities into the KKT system keeps it the size of the schedule: ~15 %
    # faster at 75 scenarios than the full KKT; 1e-9 is still far inside the 1e-6 objective gap.
    "piqp": {
        "piqp.eps_abs": 1e-9,
        "piqp.eps_rel": 1e-10,
        "piqp.max_iter": 1000,
        "piqp.verbose": False,
        "piqp.kkt_solver": "sparse_ldlt_ineq_cond",
    },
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

    def __init__(
        self,
        n_buildings: int,
        horizon: int = 24,
        n_scenarios: int = 1,
        switching_weight: float = 0.5,
        solver: str = "ipopt",
        epsilon: float = 1e-7,
        power_curve: bool = True,
        peak_weight: float = 0.0,
        terminal_value: float = 0.0,
    ):
        if solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {SOLVERS}, got {solver!r}")
        if min(n_buildings, horizon, n_scenarios) < 1:
            raise ValueError("n_buildings, horizon and n_scenarios must be >= 1")
        if not (np.isfinite(switching_weight) and switching_weight >= 0):
            raise ValueError(
                f"switching_weight: expected a finite value >= 0, got {switching_weight}"
            )
        if not (np.isfinite(peak_weight) and peak_weight >= 0):
            raise ValueError(f"peak_weight: expected a finite value >= 0, got {peak_weight}")
        if not (np.isfinite(terminal_value) and 0 <= terminal_value <= 1):
            raise ValueError(f"terminal_value: expected a value in [0, 1], got {terminal_value}")
        if not (np.isfinite(epsilon) and epsilon > 0):
            raise ValueError(f"epsilon: expected a finite value > 0, got {epsilon}")
        self.requested_solver = solver
        if solver == "auto":
            solver = auto_solver(n_buildings, n_scenarios, peak_weight)
        if solver == "ipm" and peak_weight > 0:
            raise ValueError("peak_weight: the ipm solver has no peak term (use piqp or ipopt)")
        B, H, N = n_buildings, horizon, n_scenarios
        self.n_buildings, self.horizon, self.n_scenarios = B, H, N
        self.switching_weight = float(switching_weight)
        self.solver, self.epsilon, self.power_curve = solver, float(epsilon), power_curve
        self.peak_weight = float(peak_weight)
        self.terminal_value = float(terminal_value)
        ramp, peak = self.switching_weight > 0, self.peak_weight > 0

        # Parameter vector, in this order; `solve` fills it from the same names. Pieces j = 1..N
        # of the cost and carbon functions (piece 0 is u >= 0, a bound); all N + 1 of the ramp's.
        self._p_sizes = {
            "soc0": B,
            "eta": B * H,
            "power": B,
            "inv_capacity": B,
            "cost_slope": H * N,
            "cost_icpt": H * N,
            "carbon_slope": B * H * N,
            "carbon_icpt": B * H * N,
        }
        if ramp:
            self._p_sizes.update(ramp_slope=H * (N + 1), ramp_icpt=H * (N + 1))
        if peak:  # rows X_t + (Y[s, t] - M_t) - u_k[s] <= 0, cost k_k[s] u_k[s]
            self._p_sizes.update(peak_icpt=N * H, peak_cost=N)
        if self.terminal_value:  # the value per kWh left in each battery at the end
            self._p_sizes.update(terminal=B)
        if solver == "ipm":  # nothing to build
            self._nx = 0
            return
        # MX, not SX: building from an SX graph of every scalar grew about quadratically with the
        # district; MX gave the same plans bit for bit wherever compared (docs/results.md).
        p = ca.MX.sym("p", sum(self._p_sizes.values()))
        par, i = {}, 0
        for name, size in self._p_sizes.items():
            par[name], i = p[i : i + size], i + size

        def mat(v, rows, cols):  # row-major flat vector -> (rows, cols)
            return ca.reshape(v, cols, rows).T

        def col(v):  # (B,) -> (B, H) repeated along the horizon
            return ca.repmat(v, 1, H)

        def pieces(z, name, n):  # rows a_j z_i + b_j - u_i <= 0 for the functions i of z (flat)
            a, b = mat(par[name + "_slope"], z.numel(), n), mat(par[name + "_icpt"], z.numel(), n)
            return ca.vec((a * ca.repmat(z, 1, n) + b).T)

        def epigraph(u, n):
            return ca.vec(ca.repmat(u, 1, n).T)

        x_sizes = (
            [B * H] * 3 + [H, B * H, H, B * H] + ([H] if ramp else []) + ([N] if peak else [])
        )
        x = ca.MX.sym("x", sum(x_sizes))
        parts = ca.vertsplit(x, list(np.cumsum([0] + x_sizes)))
        c, d, soc = (mat(v, B, H) for v in parts[:3])
        X, x_net, u_p, u_e = parts[3:7]
        eta = mat(par["eta"], B, H)
        soc_prev = ca.horzcat(par["soc0"], soc[:, :-1])

        net = c - d
        g_eq = [
            ca.vec((soc - soc_prev - eta * c + d / eta).T),
            ca.sum1(net).T - X,
            ca.vec(net.T) - x_net,
        ]
        g_le = []  # each entry <= 0
        if power_curve:
            limit = col(par["power"]) * (CURVE_A - CURVE_B * soc_prev * col(par["inv_capacity"]))
            g_le += [ca.vec((c - limit).T), ca.vec((d - limit).T)]
        g_le += [
            pieces(X, "cost", N) - epigraph(u_p, N),
            pieces(x_net, "carbon", N) - epigraph(u_e, N),
        ]
        f = self.epsilon * (ca.sumsqr(c) + ca.sumsqr(d)) + ca.sum1(u_p) + ca.sum1(u_e)
        if ramp:
            u_r = parts[7]
            step = (
                X - ca.vertcat(0, X[: H - 1]) if H > 1 else X
            )  # X[:-1] of a 1-vector is not empty
            g_le += [pieces(step, "ramp", N + 1) - epigraph(u_r, N + 1)]
            f += ca.sum1(u_r)
        if peak:
            u_k = parts[-1]
            rise = ca.repmat(X.T, N, 1) + mat(par["peak_icpt"], N, H) - ca.repmat(u_k, 1, H)
            g_le += [ca.vec(rise.T)]
            f += ca.dot(par["peak_cost"], u_k)
        if self.terminal_value:
            f -= ca.dot(par["terminal"], soc[:, H - 1])
        g = ca.vertcat(*g_eq, *g_le)
        n_eq = 2 * B * H + H
        self._lbg = np.concatenate([np.zeros(n_eq), np.full(g.numel() - n_eq, -np.inf)])
        self._ubg = np.zeros(g.numel())
        self._nx = x.numel()
        self._x0 = np.zeros(self._nx)
        self._lbx = np.zeros(self._nx)
        self._lbx[3 * B * H : 4 * B * H + H] = -np.inf  # X and x_net are free (within power)

        problem = {"x": x, "p": p, "f": f, "g": g}
        if solver == "ipopt":
            self._solver = ca.nlpsol("fhc", "ipopt", problem, _IPOPT_OPTS)
        else:
            opts = {"print_time": False, "error_on_fail": False, **_CONIC_OPTS[solver]}
            self._solver = ca.qpsol("fhc", solver, problem, opts)

    def with_scenarios(self, n_scenarios: int) -> "FhcProblem":
        """The same problem for another number of scenarios (built anew)."""
        if n_scenarios == self.n_scenarios:
            return self
        return FhcProblem(
            self.n_buildings,
            self.horizon,
            n_scenarios,
            self.switching_weight,
            self.requested_solver,
            self.epsilon,
            self.power_curve,
            self.peak_weight,
            self.terminal_value,
        )

    def solve(
        self,
        soc0,
        capacity,
        nominal_power,
        efficiency,
        forecast,
        weights,
        price,
        carbon,
        prev_district_net: float,
        peak_ref=None,
    ) -> FhcSolution:
        """Plan the next `horizon` hours.

        forecast[s, b, t] is scenario s's uncontrollable net load of building b in hour t (kWh);
        weights[s] > 0 its weight in the objective (1/N for equiprobable scenarios);
        price and carbon >= 0; prev_district_net the last measured district net consumption
        (the ramp before hour 0). peak_ref[t] is M_t of the peak term, the window's measured
        peak so far; inf (or None for all hours) leaves hour t out of it. soc0 is clipped into
        [0, capacity]: capacity fade can leave SOC a hair above capacity. efficiency is one-way,
        per building (B,) or per building and hour (B, H) (a plant-aware planner's
        power-dependent efficiency). A solver failure is reported in `status`, never raised.
        """
        B, H, N = self.n_buildings, self.horizon, self.n_scenarios
        soc0, capacity, power = (
            _array(name, v, (B,))
            for name, v in (
                ("soc0", soc0),
                ("capacity", capacity),
                ("nominal_power", nominal_power),
            )
        )
        eta = np.array(efficiency, dtype=float)
        if eta.shape == (B,):
            eta = np.repeat(eta[:, None], H, axis=1)
        eta = _array("efficiency", eta, (B, H))
        forecast = _array("forecast", forecast, (N, B, H))
        weights = _array("weights", weights, (N,))
        price, carbon = _array("price", price, (H,)), _array("carbon", carbon, (H,))
        prev = float(_array("prev_district_net", prev_district_net, ()))
        ref = np.full(H, np.inf) if peak_ref is None else np.array(peak_ref, dtype=float)
        if ref.shape != (H,) or np.any(np.isnan(ref)) or np.any(ref == -np.inf):
            raise ValueError(f"peak_ref: expected {H} values, finite or inf, got {ref}")
        _positive("capacity", capacity)
        _positive("nominal_power", power)
        _positive("weights", weights)
        for name, v in (("price", price), ("carbon", carbon)):
            if np.any(v < 0):  # the pieces of max(0, p * net) assume p >= 0
                raise ValueError(f"{name}: expected values >= 0, got {v.min()}")
        if np.any(eta <= 0) or np.any(eta > 1):
            raise ValueError(f"efficiency: expected values in (0, 1], got {eta}")
        soc0 = np.clip(soc0, 0.0, capacity)

        base_p, base_e, base_r = (
            np.where(np.abs(v) < 1e-12, 1.0, v) for v in lp_terms(forecast, price, carbon, prev)
        )
        district = forecast.sum(axis=1)  # (N, H)
        values = {"soc0": soc0, "eta": eta, "power": power, "inv_capacity": 1.0 / capacity}
        values["cost_slope"], values["cost_icpt"] = pwl_pieces(
            price[:, None] * (weights / base_p), district.T
        )
        values["carbon_slope"], values["carbon_icpt"] = pwl_pieces(
            carbon[None, :, None] * (weights / base_e), forecast.transpose(1, 2, 0)
        )
        if "ramp_slope" in self._p_sizes:
            k_r = self.switching_weight * weights / base_r
            steps = np.diff(district, axis=1, prepend=prev).T  # (H, N)
            values["ramp_slope"], values["ramp_icpt"] = pwl_pieces(2.0 * k_r, steps, first=True)
            values["ramp_slope"] -= k_r.sum()
            values["ramp_icpt"] -= (steps @ k_r)[:, None]
        if "peak_cost" in self._p_sizes:
            base_k = peak_base(ref)
            # an hour out of the term gets a reference it can never reach (X <= sum of power)
            out = district.max() + power.sum() + 1.0
            values["peak_icpt"] = district - np.where(np.isfinite(ref), ref, out)
            values["peak_cost"] = self.peak_weight * weights / base_k
        if "terminal" in self._p_sizes:  # also what the objective below subtracts
            values["terminal"] = terminal_values(
                self.terminal_value, eta, weights, price, carbon, base_p, base_e
            )
        run = self._run_ipm if self.solver == "ipm" else self._run_casadi
        energy, soc, status, finite, solve_time = run(values, power, capacity)
        if status == _SUCCESS[self.solver]:
            status = SolveStatus.OPTIMAL.value if finite else "non-finite solution"
        objective = schedule_objective(
            energy, forecast, weights, price, carbon, prev, self.switching_weight
        )
        if self.peak_weight:
            rise = (forecast.sum(axis=1) + energy.sum(axis=0) - ref).max(axis=1, initial=0.0)
            objective += self.peak_weight * float(weights @ rise) / peak_base(ref)
        if self.terminal_value:
            objective -= float(values["terminal"] @ soc[:, -1])
        return FhcSolution(energy, soc, objective, status, solve_time, self.solver)

    def _run_casadi(self, values, power, capacity):
        """(energy, soc, the plugin's status, all values finite, seconds) of CasADi's solve."""
        B, H = self.n_buildings, self.horizon
        p = np.concatenate([np.asarray(values[k], float).ravel() for k in self._p_sizes])
        ubx = np.full(self._nx, np.inf)
        ubx[: 2 * B * H] = np.tile(np.repeat(power, H), 2)
        ubx[2 * B * H : 3 * B * H] = np.repeat(capacity, H)
        start = time.perf_counter()
        result = self._solver(
            x0=self._x0, p=p, lbx=self._lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg
        )
        solve_time = time.perf_counter() - start
        status = str(self._solver.stats().get("return_status", "failed"))
        xs = np.asarray(result["x"]).ravel()
        c, d, soc = (xs[k * B * H : (k + 1) * B * H].reshape(B, H) for k in range(3))
        return c - d, soc, status, bool(np.all(np.isfinite(xs))), solve_time

    def _run_ipm(self, values, power, capacity):
        """The same from ipm.py (numba compiles it on first use; piqp users never pay)."""
        from ems_optimizer import ipm

        def with_floor(name):  # ipm wants piece 0, the (0, 0) that fhc states as u >= 0
            slopes, icpts = values[name + "_slope"], values[name + "_icpt"]
            pad = [(0, 0)] * (slopes.ndim - 1) + [(1, 0)]
            return np.pad(slopes, pad), np.pad(icpts, pad)

        ramp = "ramp_slope" in values
        start = time.perf_counter()
        result = ipm.solve(
            values["soc0"],
            capacity,
            power,
            values["eta"],
            with_floor("cost"),
            with_floor("carbon"),
            (values["ramp_slope"], values["ramp_icpt"]) if ramp else None,
            values.get("terminal"),
            (CURVE_A, CURVE_B) if self.power_curve else None,
            self.epsilon,
        )
        solve_time = time.perf_counter() - start
        energy = result.charge - result.discharge
        finite = bool(np.all(np.isfinite(energy)) and np.all(np.isfinite(result.soc)))
        return energy, result.soc, result.status, finite, solve_time


def auto_solver(n_buildings: int, n_scenarios: int, peak_weight: float = 0.0) -> str:
    """What `auto` solves with: ipm from AUTO_IPM_FROM buildings x scenarios on, unless the
    problem has a peak term (ipm has none); piqp otherwise.
    """
    big = n_buildings * n_scenarios >= AUTO_IPM_FROM
    return "ipm" if big and not peak_weight else "piqp"


def schedule_objective(energy, forecast, weights, price, carbon, prev, switching_weight) -> float:
    """The LP objective (cost, carbon and ramping terms) of battery energy [B, H] under the
    scenarios forecast [N, B, H] with weights [N]: also how a plan made with fewer scenarios
    fares under all of them.
    """
    base_p, base_e, base_r = (
        np.where(np.abs(v) < 1e-12, 1.0, v) for v in lp_terms(forecast, price, carbon, prev)
    )
    terms = lp_terms(forecast + energy, price, carbon, prev)
    return float(
        weights @ (terms[0] / base_p + terms[1] / base_e + switching_weight * terms[2] / base_r)
    )


def pwl_pieces(weights: np.ndarray, offsets: np.ndarray, first: bool = False):
    """Affine pieces of f(z) = sum_s weights[..., s] * max(0, offsets[..., s] + z).

    f is convex and piecewise linear with breakpoints at -offsets; on the j-th interval (from the
    left) exactly the j scenarios with the largest offsets contribute, so piece j is
    slope_j = sum of their weights, intercept_j = sum of weight * offset, and f = max_j piece_j.
    Returns (slopes, intercepts), each (..., N): pieces 1..N, or (..., N + 1) with piece 0
    (0, 0) when `first`. `weights` broadcasts against `offsets` (all weights >= 0).
    """
    order = np.argsort(-offsets, axis=-1, kind="stable")
    o = np.take_along_axis(offsets, order, axis=-1)
    w = np.take_along_axis(np.broadcast_to(weights, offsets.shape), order, axis=-1)
    slopes, intercepts = np.cumsum(w, axis=-1), np.cumsum(w * o, axis=-1)
    if first:
        pad = [(0, 0)] * (offsets.ndim - 1) + [(1, 0)]
        slopes, intercepts = np.pad(slopes, pad), np.pad(intercepts, pad)
    return slopes, intercepts


def lp_terms(net: np.ndarray, price: np.ndarray, carbon: np.ndarray, prev_district_net: float):
    """Per-scenario cost, carbon and ramping sums of net[s, b, t] (the normalisers on ŷ alone)."""
    district = net.sum(axis=1)
    cost = np.maximum(0.0, price * district).sum(axis=1)
    emissions = np.maximum(0.0, carbon * net).sum(axis=(1, 2))
    steps = np.diff(district, axis=1, prepend=prev_district_net)
    return cost, emissions, np.abs(steps).sum(axis=1)


def terminal_values(fraction, eta, weights, price, carbon, base_p, base_e) -> np.ndarray:
    """v_b of the module docstring: the value per kWh left in battery b at the end."""
    per_hour = price * (weights / base_p).sum() + carbon * (weights / base_e).sum()
    return fraction * eta[:, -1] * per_hour.mean()


def peak_base(peak_ref: np.ndarray) -> float:
    """The peak term's scale: the largest |M_t| of the hours in it (1 if none or all 0)."""
    active = np.abs(peak_ref[np.isfinite(peak_ref)])
    base = float(active.max()) if active.size else 0.0
    return base if base >= 1e-12 else 1.0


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
