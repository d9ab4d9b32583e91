"""The FHC problem of fhc.py solved by an interior point method written for its structure.

fhc.py states the problem and prepares its pieces; this module solves it for any number of
buildings without a general sparse solver or a symbolic build. Three facts make that possible:

1. Per building the problem is a chain in time. With the SOC s as a variable and the discharge
   eliminated through the dynamics, d_t = eta_t (s_{t-1} - s_t) + eta_t^2 c_t, every row of
   building b in hour t touches only (c_t, s_t, s_{t-1}). Its Newton matrix is block
   tridiagonal with 2 x 2 blocks, factored hour by hour (`_chain_factor`).
2. Buildings meet only in X_t = sum_b x_bt, x = c - d (cost and ramping terms): a Schur
   complement in the H multipliers of that equality, an H x H system per Newton step.
3. An epigraph variable u >= max_j (a_j phi + b_j) is eliminated in closed form (`_Group`), so a
   piecewise-linear term adds one curvature along phi whatever its number of pieces.

So the work per Newton step is linear in buildings x hours x scenarios; every loop over those
runs compiled (numba). The method is Mehrotra's predictor-corrector from an infeasible start,
with separate primal and dual step lengths and one step of iterative refinement per direction.
(Gondzio's correctors cost more in directions than they saved in iterations; docs/results.md.)
The tie-break epsilon * sum(c^2 + d^2) of fhc.py is kept, so the optimum is the same unique plan
PIQP finds: tests/test_fhc.py checks it against the plain LP in HiGHS, tests/test_ipm.py against
PIQP on districts.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from numba import njit, prange

SOLVED = "solved"
MAX_ITER = 200
STEP = 0.99  # fraction of the way to the boundary
GAP_TOL = 1e-9  # duality gap, relative to the objective
PRIMAL_TOL = 1e-9  # rows, kWh (and the scaled objective's units for the epigraph rows)
DUAL_TOL = 1e-7  # marginals are ~1 per kWh once the objective is scaled by B H
STALL = 8  # iterations without halving the merit before the best iterate is judged ...
STALL_FROM = 1e3  # ... once it is within this many times the tolerances
LOOSE = 1e3  # how much looser than the tolerances a stalled iterate may be and still count
PARALLEL_FROM = 20_000
PARALLEL_FROM_BH = 2_000  # building-hours: from here the building loops run on all cores

_jit = njit(cache=True, error_model="numpy")
_pjit = njit(cache=True, error_model="numpy", parallel=True)


@dataclass(frozen=True)
class Result:
    """A solve's plan and how it ended."""

    charge: np.ndarray  # c (B, H)
    discharge: np.ndarray  # d (B, H)
    soc: np.ndarray  # s (B, H)
    status: str  # SOLVED, or the reason it is not
    iterations: int


def solve(
    soc0,
    capacity,
    power,
    eta,
    cost_pieces,
    carbon_pieces,
    ramp_pieces=None,
    terminal=None,
    power_curve: tuple[float, float] | None = (4.2, 4.0),
    epsilon: float = 0.0,
) -> Result:
    """Minimise the FHC problem of fhc.py (without its peak term).

    cost_pieces (slopes, intercepts), each (H, P): the cost of hour t is the maximum of the
    pieces at X_t; carbon_pieces (B, H, P) the same of x_bt; ramp_pieces (H, P) of
    X_t - X_{t-1} (X_{-1} = 0), None without switching costs. Each must include the pieces that
    bound it below (fhc's (0, 0) piece). terminal (B,): value per kWh of SOC at the end.
    power_curve (A, B): c, d <= P (A - B s_{t-1} / C), None for c, d <= P only. epsilon weighs
    the tie-break sum(c^2 + d^2), as in fhc.py.
    """
    core = _Core(
        np.asarray(soc0, float),
        np.asarray(capacity, float),
        np.asarray(power, float),
        np.ascontiguousarray(eta, float),
        power_curve,
        terminal,
        float(epsilon),
    )
    return core.run(cost_pieces, carbon_pieces, ramp_pieces)


def warm() -> None:
    """Compile every kernel, serial and parallel, on a toy problem. numba keeps them on disk
    (cache=True), so scripts/setup.sh runs this once and no node's first plan waits on the
    compiler (about ten seconds).
    """
    global PARALLEL_FROM, PARALLEL_FROM_BH
    rng = np.random.default_rng(0)
    B, H, P = 2, 3, 3
    slopes = np.sort(rng.uniform(0.0, 1.0, (B, H, P)), -1)
    icpts = rng.uniform(-1.0, 1.0, (B, H, P))
    district = (np.sort(rng.uniform(0.0, 1.0, (H, P)), -1), rng.uniform(-1.0, 1.0, (H, P)))
    ramp = (np.array([-1.0, 1.0]) * np.ones((H, 2)), np.zeros((H, 2)))
    saved = PARALLEL_FROM, PARALLEL_FROM_BH
    try:
        for PARALLEL_FROM, PARALLEL_FROM_BH in (saved, (0, 0)):
            solve(np.ones(B), np.full(B, 2.0), np.ones(B), np.full((B, H), 0.9), district,
                  (slopes, icpts), ramp, np.full(B, 0.1), epsilon=1e-7)  # fmt: skip
    finally:
        PARALLEL_FROM, PARALLEL_FROM_BH = saved


class _Group:
    """Epigraph variables u_i >= max_j (a_ij phi_i + b_ij), one per i, eliminated in closed form.

    Rows a phi - u + s = -b with slacks s >= 0 and duals z >= 0; objective sum_i u_i. Eliminating
    du from the Newton step leaves the curvature S2 - S1^2 / S0 along phi (S_k = sum_j D a^k).
    Functions are rows of (M, P) arrays, written in place: at a thousand buildings each is
    megabytes, and fresh ones each iteration cost more than the arithmetic on them.
    """

    def __init__(self, slopes, icpts, scale):
        a = np.asarray(slopes, float)
        self.shape = a.shape[:-1]
        self.a = np.ascontiguousarray(scale * a.reshape(-1, a.shape[-1]))
        self.b = np.ascontiguousarray(scale * np.asarray(icpts, float).reshape(self.a.shape))
        self.size = self.a.size
        self.par = self.size >= PARALLEL_FROM
        M = self.a.shape[0]
        self.rp, self.rho = np.empty_like(self.a), np.empty_like(self.a)
        self.rd_u, self.r_u = np.empty(M), np.empty(M)
        self.S0, self.S1, self.curv = np.empty(M), np.empty(M), np.empty(M)
        # two directions live at once: the affine one and the corrected one
        self.buffers = [(np.zeros_like(self.a), np.zeros_like(self.a), np.zeros(M)) for _ in "ac"]

    def start(self, phi, reach):
        self.u, self.s, self.z = _g_start(self.a, self.b, _flat(phi), _flat(reach))
        self.pending = (0, 0.0, 0.0)  # (slot, ap, ad) of the step `residuals` takes first

    def residuals(self, phi):
        """Take the step `move` left pending, then the primal and dual residuals and the
        curvature at phi; returns this term's dual part along phi.
        """
        fn = _g_residuals_p if self.par else _g_residuals
        adual = np.empty(self.a.shape[0])
        ds, dz, du = self.buffers[self.pending[0]]
        self.primal_res, self.dual_res, self.complementarity = fn(
            self.a, self.b, self.u, self.s, self.z, _flat(phi),
            self.rp, self.rd_u, adual, self.S0, self.S1, self.curv,
            ds, dz, du, self.pending[1], self.pending[2],
        )  # fmt: skip
        self.pending = (0, 0.0, 0.0)
        return adual.reshape(self.shape)

    def curvature(self):
        return self.curv.reshape(self.shape)

    def rhs(self, sigma_mu=None, aff=None):
        """psi, this term's right-hand side along phi once du is eliminated. The complementarity
        target is s z (the affine direction) or, given the affine step `aff`, the corrector's
        s z + ds dz - sigma mu.
        """
        fn = _g_rhs_p if self.par else _g_rhs
        corrected = aff is not None
        ds_a, dz_a = (aff[0], aff[1]) if corrected else (self.s, self.z)
        psi = np.empty(self.a.shape[0])
        fn(
            self.a, self.s, self.z, self.rp, self.rd_u, self.S0, self.S1,
            corrected, ds_a, dz_a, sigma_mu or 0.0, self.rho, self.r_u, psi,
        )  # fmt: skip
        return psi.reshape(self.shape)

    def step(self, dphi, slot):
        """(ds, dz, du, largest primal step, largest dual step, sums), in buffer `slot`."""
        fn = _g_step_p if self.par else _g_step
        ds, dz, du = self.buffers[slot]
        ap, ad, sums = fn(
            self.a, self.s, self.z, self.rp, self.rho, self.S0, self.S1, self.r_u, _flat(dphi),
            ds, dz, du,
        )  # fmt: skip
        return ds, dz, du, ap, ad, sums, slot

    def gap(self):
        return self.complementarity  # sum s z, kept by `residuals`

    def gap_after(self, ap, ad, step):
        """The complementarity sum (s + ap ds)(z + ad dz) after `step`, from its kernel's sums."""
        q = step[5]
        return self.complementarity + ad * q[0] + ap * q[1] + ap * ad * q[2]

    def move(self, ap, ad, step):
        self.pending = (step[6], ap, ad)  # taken by the next `residuals`, in the same pass

    def objective(self):
        return float(self.u.sum())


def _flat(v):
    return np.ascontiguousarray(np.asarray(v, float).reshape(-1))


class _Core:
    """Variables: (c_t, s_t) per building and hour, X_t, the epigraph variables, slacks, duals."""

    def __init__(self, soc0, capacity, power, eta, power_curve, terminal, epsilon):
        B, H = eta.shape
        self.B, self.H = B, H
        # The objective is ~1 per term, so a building-hour's marginal is ~1 / (B H): scaled by
        # B H the marginals are ~1 per kWh, the kWh rows' own scale.
        self.scale = float(B * H)
        self.eps2 = 2.0 * self.scale * epsilon  # the tie-break's curvature, scaled
        self.soc0 = np.clip(soc0, 0.0, capacity)
        one, zero = np.ones((B, H)), np.zeros((B, H))
        e2 = eta**2
        # Local coordinates of hour t: (c_t, s_t, s_{t-1}); s_{-1} = soc0 is data.
        # d = eta (s_{t-1} - s_t) + eta^2 c and x = c - d
        self.g_d = np.ascontiguousarray(np.stack([e2, -eta, eta], -1))
        self.g_x = np.ascontiguousarray(np.stack([1 - e2, eta, -eta], -1))
        g_c = np.stack([one, zero, zero], -1)
        g_s = np.stack([zero, one, zero], -1)
        P, C = power[:, None] * one, capacity[:, None] * one
        rows = [(-g_c, zero), (g_c, P), (-g_s, zero), (g_s, C), (-self.g_d, zero), (self.g_d, P)]
        if power_curve is not None:
            a, b = power_curve
            k = np.stack([zero, zero, P * b / C], -1)
            rows += [(g_c + k, P * a), (self.g_d + k, P * a)]
        self.G = np.ascontiguousarray(np.stack([r[0] for r in rows]))  # (R, B, H, 3)
        self.h = np.ascontiguousarray(np.stack([r[1] for r in rows]))  # G loc + slack = h
        self.terminal = None if terminal is None else self.scale * np.asarray(terminal, float)
        self.E = _e_columns(self.g_x)  # E' as H right-hand sides
        self.k = _PARALLEL if B * H >= PARALLEL_FROM_BH else _SERIAL

    def local(self, w, values=True):
        return _local(w, self.soc0 if values else np.zeros(self.B))

    def x_of(self, loc):
        return _x_of(self.g_x, loc)

    def _phis(self, loc, X):
        return {"cost": X, "carbon": self.x_of(loc), "ramp": X - np.concatenate([[0.0], X[:-1]])}

    def run(self, cost, carbon, ramp):
        B, H, F = self.B, self.H, self.scale
        groups = {"cost": _Group(*cost, F), "carbon": _Group(*carbon, F)}
        if ramp is not None:
            groups["ramp"] = _Group(*ramp, F)
        w = np.zeros((B, H, 2))
        w[..., 1] = 0.5 * self.h[3]  # c = 0, s at half capacity
        loc = self.local(w)
        X = self.x_of(loc).sum(0)
        k = self.k
        sl = np.maximum(self.h - k.rows_apply(self.G, loc), 1.0)
        zl = 0.1 / sl
        reach = {"carbon": self.h[1], "cost": self.h[1].sum(0), "ramp": 2 * self.h[1].sum(0)}
        phi0 = self._phis(loc, X)
        for name, g in groups.items():
            g.start(phi0[name], reach[name])
        mu_eq = np.zeros(H)
        m = sl.size + sum(g.size for g in groups.values())
        best, best_merit, since = None, np.inf, 0
        status, it = "iteration limit", 0
        ramped = "ramp" in groups
        try:
            for it in range(1, MAX_ITER + 1):
                loc = self.local(w)
                phi = self._phis(loc, X)
                rp_l = k.rows_apply(self.G, loc) + sl - self.h
                dual_phi = {n: g.residuals(phi[n]) for n, g in groups.items()}
                grad_loc = k.rows_adjoint(self.G, zl)
                grad_loc += (dual_phi["carbon"] - mu_eq)[..., None] * self.g_x
                if self.eps2:
                    grad_loc += self.eps2 * _tie_gradient(self.g_d, loc)
                rd_w = _scatter(grad_loc)
                if self.terminal is not None:
                    rd_w[:, -1, 1] -= self.terminal
                rd_X = dual_phi["cost"] + mu_eq
                if ramped:
                    rd_X += _diff_t(dual_phi["ramp"])
                r_e = X - self.x_of(loc).sum(0)
                gap = float(_dot_all(sl, zl) + sum(g.gap() for g in groups.values()))
                pobj = sum(g.objective() for g in groups.values())
                if self.terminal is not None:
                    pobj -= float(self.terminal @ w[:, -1, 1])
                res = (
                    gap / max(1.0, abs(pobj)) / GAP_TOL,
                    max(
                        np.abs(rp_l).max(),
                        np.abs(r_e).max() / max(1.0, np.abs(X).max()),
                        *(g.primal_res for g in groups.values()),
                    )
                    / PRIMAL_TOL,
                    max(
                        np.abs(rd_w).max(),
                        np.abs(rd_X).max(),
                        *(g.dual_res for g in groups.values()),
                    )
                    / DUAL_TOL,
                )
                merit = max(res)
                if merit <= 1.0:
                    status, best = SOLVED, (w, X)
                    break
                diverging = best_merit <= STALL_FROM and merit > 10 * best_merit
                if diverging or not np.isfinite(merit):
                    status = "stalled"  # rounding has taken over near the optimum
                    break
                if merit < 0.5 * best_merit or merit > STALL_FROM:
                    best_merit, since = min(merit, best_merit), 0
                else:
                    since += 1
                if merit <= best_merit * 1.0000001:
                    best = (w, X)
                if since >= STALL:
                    status = "stalled"
                    break
                mu = gap / m
                Dl = zl / sl
                newton = _Newton(self, Dl, {n: g.curvature() for n, g in groups.items()})

                def direction(rc_l, slot, sigma_mu=None, aff=None):
                    """The Newton direction for the linear rows' complementarity target rc_l (the
                    groups' from `aff`), with the largest steps (primal, dual) it allows.
                    """
                    rho_l = (zl * rp_l - rc_l) / sl
                    psi = {n: g.rhs(sigma_mu, aff and aff[5][n]) for n, g in groups.items()}
                    r_loc = grad_loc + k.rows_adjoint(self.G, rho_l)
                    r_loc += (psi["carbon"] - dual_phi["carbon"])[..., None] * self.g_x
                    r_w = _scatter(r_loc)
                    if self.terminal is not None:
                        r_w[:, -1, 1] -= self.terminal
                    r_X = rd_X - dual_phi["cost"] + psi["cost"]
                    if ramped:
                        r_X += _diff_t(psi["ramp"] - dual_phi["ramp"])
                    dw, dX, dmu = newton.solve(r_w, r_X, r_e)
                    dloc = self.local(dw, values=False)
                    dphi = self._phis(dloc, dX)
                    Gd = k.rows_apply(self.G, dloc)
                    steps = {n: g.step(dphi[n], slot) for n, g in groups.items()}
                    dsl, dzl = -rp_l - Gd, rho_l + Dl * Gd
                    ap, ad = _ratio2(sl, dsl, zl, dzl)
                    ap = min([ap] + [st[3] for st in steps.values()])
                    ad = min([ad] + [st[4] for st in steps.values()])
                    return dw, dX, dmu, dsl, dzl, steps, ap, ad

                aff = direction(sl * zl, 0)
                ap, ad = min(1.0, aff[6]), min(1.0, aff[7])
                mu_aff = (
                    _gap_after(sl, zl, aff[3], aff[4], ap, ad)
                    + sum(g.gap_after(ap, ad, aff[5][n]) for n, g in groups.items())
                ) / m
                sigma_mu = (mu_aff / mu) ** 3 * mu  # Mehrotra's centring
                rc_l = sl * zl + aff[3] * aff[4] - sigma_mu
                dw, dX, dmu, dsl, dzl, steps, ap, ad = direction(rc_l, 1, sigma_mu, aff)
                ap, ad = min(1.0, STEP * ap), min(1.0, STEP * ad)
                w, X, sl = w + ap * dw, X + ap * dX, sl + ap * dsl
                mu_eq, zl = mu_eq + ad * dmu, zl + ad * dzl
                for n, g in groups.items():
                    g.move(ap, ad, steps[n])
        except np.linalg.LinAlgError as exc:  # a singular Schur complement: keep the best
            status = f"numerical breakdown ({exc})"
        if status != SOLVED and best is not None and best_merit <= LOOSE:
            status = SOLVED  # stalled within LOOSE times the tolerances: rounding, not the LP
        if best is None:
            nan = np.full((B, H), np.nan)
            return Result(nan, nan.copy(), nan.copy(), "numerical breakdown", it)
        w = best[0]
        loc = self.local(w)
        d = np.einsum("bhk,bhk->bh", self.g_d, loc)
        return Result(loc[..., 0].copy(), d, w[..., 1].copy(), status, it)


class _Newton:
    """One iteration's Newton system, reduced to (c, s) per building and X:
    M dw - E' dmu = -r_w, MX dX + dmu = -r_X, dX - E dw = -r_e. M is the buildings' block chain,
    MX the district terms' curvature in X; one H x H Schur complement joins them.
    """

    def __init__(self, core, Dl, curv):
        H = core.H
        self.core = core
        k = self.k = core.k
        self.M3, diag, self.off = k.newton_blocks(
            Dl, core.G, curv["carbon"], core.g_x, core.g_d, core.eps2
        )
        self.inv = _chain_factor(diag, self.off)
        self.MX = np.diag(curv["cost"])
        if "ramp" in curv:
            Dm = np.eye(H) - np.eye(H, k=-1)
            self.MX += Dm.T @ (curv["ramp"][:, None] * Dm)
        self.Einv = k.chain_solve(self.inv, self.off, core.E)  # M^-1 E'
        self.schur = np.eye(H) + self.MX @ k.apply_e(core.g_x, self.Einv)

    def _reduced(self, r_w, r_X, r_e):
        core = self.core
        Mr = self.k.chain_solve(self.inv, self.off, r_w[..., None])[..., 0]
        rhs = -r_X + self.MX @ (r_e + self.k.apply_e(core.g_x, Mr[..., None])[:, 0])
        dmu = np.linalg.solve(self.schur, rhs)  # LinAlgError if singular: `run` catches it
        dw = self.k.combine(Mr, self.Einv, dmu)
        dX = -r_e + core.x_of(core.local(dw, values=False)).sum(0)
        return dw, dX, dmu

    def solve(self, r_w, r_X, r_e):
        """(dw, dX, dmu), with one step of iterative refinement."""
        core = self.core
        dw, dX, dmu = self._reduced(r_w, r_X, r_e)
        dloc = core.local(dw, values=False)
        R_w = _scatter(_apply_m3(self.M3, dloc, core.g_x, dmu)) + r_w
        R_X = self.MX @ dX + dmu + r_X
        R_e = dX - core.x_of(dloc).sum(0) + r_e
        cw, cX, cmu = self._reduced(R_w, R_X, R_e)
        return dw + cw, dX + cX, dmu + cmu


def _diff_t(v):
    """D' v for the difference operator (D X)_t = X_t - X_{t-1} (X_{-1} = 0)."""
    out = v.copy()
    out[:-1] -= v[1:]
    return out


# -- compiled kernels: the building-hour coordinates ---------------------------------------------


@_jit
def _local(w, prev0):
    """(B, H, 2) core (c, s) -> (B, H, 3) local (c_t, s_t, s_{t-1}); s_{-1} = prev0."""
    B, H = w.shape[0], w.shape[1]
    out = np.empty((B, H, 3))
    for b in range(B):
        for t in range(H):
            out[b, t, 0] = w[b, t, 0]
            out[b, t, 1] = w[b, t, 1]
            out[b, t, 2] = w[b, t - 1, 1] if t else prev0[b]
    return out


@_jit
def _scatter(g):
    """Adjoint of `_local` on directions: (B, H, 3) -> (B, H, 2)."""
    B, H = g.shape[0], g.shape[1]
    out = np.empty((B, H, 2))
    for b in range(B):
        for t in range(H):
            out[b, t, 0] = g[b, t, 0]
            out[b, t, 1] = g[b, t, 1] + (g[b, t + 1, 2] if t + 1 < H else 0.0)
    return out


@_jit
def _x_of(gx, loc):
    B, H = loc.shape[0], loc.shape[1]
    out = np.empty((B, H))
    for b in range(B):
        for t in range(H):
            out[b, t] = gx[b, t, 0] * loc[b, t, 0] + gx[b, t, 1] * loc[b, t, 1]
            out[b, t] += gx[b, t, 2] * loc[b, t, 2]
    return out


@_jit
def _tie_gradient(gd, loc):
    """d/dloc of (c^2 + d^2) / 2 at loc (d = gd . loc)."""
    B, H = loc.shape[0], loc.shape[1]
    out = np.empty((B, H, 3))
    for b in range(B):
        for t in range(H):
            d = gd[b, t, 0] * loc[b, t, 0] + gd[b, t, 1] * loc[b, t, 1]
            d += gd[b, t, 2] * loc[b, t, 2]
            for k in range(3):
                out[b, t, k] = d * gd[b, t, k]
            out[b, t, 0] += loc[b, t, 0]
    return out


def _rows_apply(G, loc):
    R, B, H = G.shape[0], G.shape[1], G.shape[2]
    out = np.empty((R, B, H))
    for b in prange(B):
        for r in range(R):
            for t in range(H):
                v = 0.0
                for k in range(3):
                    v += G[r, b, t, k] * loc[b, t, k]
                out[r, b, t] = v
    return out


def _rows_adjoint(G, z):
    R, B, H = G.shape[0], G.shape[1], G.shape[2]
    out = np.zeros((B, H, 3))
    for b in prange(B):
        for r in range(R):
            for t in range(H):
                for k in range(3):
                    out[b, t, k] += G[r, b, t, k] * z[r, b, t]
    return out


def _newton_blocks(Dl, G, curv, gx, gd, eps2):
    """The local 3 x 3 Newton blocks, and the chain's 2 x 2 diagonal and off-diagonal blocks."""
    R, B, H = G.shape[0], G.shape[1], G.shape[2]
    M3 = np.zeros((B, H, 3, 3))
    for b in prange(B):
        for t in range(H):
            for k in range(3):
                for j in range(3):
                    v = curv[b, t] * gx[b, t, k] * gx[b, t, j] + eps2 * gd[b, t, k] * gd[b, t, j]
                    for r in range(R):
                        v += Dl[r, b, t] * G[r, b, t, k] * G[r, b, t, j]
                    M3[b, t, k, j] = v
            M3[b, t, 0, 0] += eps2
    diag = np.empty((B, H, 2, 2))
    off = np.empty((B, H, 2))
    for b in prange(B):
        for t in range(H):
            for k in range(2):
                for j in range(2):
                    diag[b, t, k, j] = M3[b, t, k, j]
                off[b, t, k] = M3[b, t, k, 2]
            if t + 1 < H:
                diag[b, t, 1, 1] += M3[b, t + 1, 2, 2]
    return M3, diag, off


@_jit
def _apply_m3(M3, dloc, gx, dmu):
    """M3 dloc - g_x dmu, per building and hour."""
    B, H = dloc.shape[0], dloc.shape[1]
    out = np.empty((B, H, 3))
    for b in range(B):
        for t in range(H):
            for k in range(3):
                v = -gx[b, t, k] * dmu[t]
                for j in range(3):
                    v += M3[b, t, k, j] * dloc[b, t, j]
                out[b, t, k] = v
    return out


@_jit
def _chain_factor(diag, off):
    """Inverses of the pivots S_t of the block tridiagonal matrix (block (t, t-1) is off[t] in
    the column of s_{t-1}).
    """
    B, H = diag.shape[0], diag.shape[1]
    inv = np.empty((B, H, 2, 2))
    for b in range(B):
        for t in range(H):
            a, c01 = diag[b, t, 0, 0], diag[b, t, 0, 1]
            c10, d = diag[b, t, 1, 0], diag[b, t, 1, 1]
            if t:
                p = inv[b, t - 1, 1, 1]
                o0, o1 = off[b, t, 0], off[b, t, 1]
                a -= p * o0 * o0
                c01 -= p * o0 * o1
                c10 -= p * o1 * o0
                d -= p * o1 * o1
            det = a * d - c01 * c10
            inv[b, t, 0, 0], inv[b, t, 0, 1] = d / det, -c01 / det
            inv[b, t, 1, 0], inv[b, t, 1, 1] = -c10 / det, a / det
    return inv


def _chain_solve(inv, off, rhs):
    """M^-1 rhs for rhs (B, H, 2, m)."""
    B, H, m = rhs.shape[0], rhs.shape[1], rhs.shape[3]
    x = np.empty((B, H, 2, m))
    y = rhs.copy()
    for b in prange(B):
        for t in range(1, H):  # y_t -= off_t (S_{t-1}^-1 y_{t-1})[1]
            for j in range(m):
                v = inv[b, t - 1, 1, 0] * y[b, t - 1, 0, j]
                v += inv[b, t - 1, 1, 1] * y[b, t - 1, 1, j]
                y[b, t, 0, j] -= off[b, t, 0] * v
                y[b, t, 1, j] -= off[b, t, 1] * v
        for t in range(H - 1, -1, -1):  # x_t = S_t^-1 (y_t - e_1 off_{t+1}' x_{t+1})
            for j in range(m):
                r0, r1 = y[b, t, 0, j], y[b, t, 1, j]
                if t + 1 < H:
                    r1 -= off[b, t + 1, 0] * x[b, t + 1, 0, j]
                    r1 -= off[b, t + 1, 1] * x[b, t + 1, 1, j]
                x[b, t, 0, j] = inv[b, t, 0, 0] * r0 + inv[b, t, 0, 1] * r1
                x[b, t, 1, j] = inv[b, t, 1, 0] * r0 + inv[b, t, 1, 1] * r1
    return x


@_jit
def _e_columns(gx):
    """E' as H right-hand sides (B, H, 2, H): column tau is the row of X_tau = sum_b x_b."""
    B, H = gx.shape[0], gx.shape[1]
    out = np.zeros((B, H, 2, H))
    for b in range(B):
        for t in range(H):
            out[b, t, 0, t] = gx[b, t, 0]
            out[b, t, 1, t] = gx[b, t, 1]
            if t + 1 < H:
                out[b, t, 1, t + 1] += gx[b, t + 1, 2]
    return out


def _apply_e(gx, v):
    """E v for directions v (B, H, 2, m) -> (H, m)."""
    B, H, m = v.shape[0], v.shape[1], v.shape[3]
    out = np.zeros((H, m))
    for t in prange(H):
        for b in range(B):
            for j in range(m):
                e = gx[b, t, 0] * v[b, t, 0, j] + gx[b, t, 1] * v[b, t, 1, j]
                if t:
                    e += gx[b, t, 2] * v[b, t - 1, 1, j]
                out[t, j] += e
    return out


def _combine(Mr, Einv, dmu):
    """-Mr + Einv dmu: dw once the Schur complement gave dmu."""
    B, H, m = Einv.shape[0], Einv.shape[1], Einv.shape[3]
    out = np.empty((B, H, 2))
    for b in prange(B):
        for t in range(H):
            for k in range(2):
                v = -Mr[b, t, k]
                for j in range(m):
                    v += Einv[b, t, k, j] * dmu[j]
                out[b, t, k] = v
    return out


_BUILDING_KERNELS = (_rows_apply, _rows_adjoint, _newton_blocks, _chain_solve, _apply_e, _combine)
# each twice: serial, and parallel over buildings for districts from PARALLEL_FROM_BH on
_SERIAL = SimpleNamespace(**{f.__name__[1:]: _jit(f) for f in _BUILDING_KERNELS})
_PARALLEL = SimpleNamespace(**{f.__name__[1:]: _pjit(f) for f in _BUILDING_KERNELS})


# -- compiled kernels: slacks and duals ----------------------------------------------------------


@_jit
def _dot_all(s, z):
    return np.sum(s * z)


@_jit
def _gap_after(s, z, ds, dz, ap, ad):
    fs, fz, fds, fdz = s.ravel(), z.ravel(), ds.ravel(), dz.ravel()
    v = 0.0
    for i in range(fs.size):
        v += (fs[i] + ap * fds[i]) * (fz[i] + ad * fdz[i])
    return v


@_jit
def _ratio2(s, ds, z, dz):
    """The largest steps a_p, a_d with s + a_p ds >= 0 and z + a_d dz >= 0 (inf if none binds)."""
    fs, fz, fds, fdz = s.ravel(), z.ravel(), ds.ravel(), dz.ravel()
    ap, ad = np.inf, np.inf
    for i in range(fs.size):
        if fds[i] < 0:
            ap = min(ap, fs[i] / -fds[i])
        if fdz[i] < 0:
            ad = min(ad, fz[i] / -fdz[i])
    return ap, ad


# -- compiled kernels: the epigraph groups (M functions x P pieces) ------------------------------


@_jit
def _g_start(a, b, phi, reach):
    """A start: u above the maximum by as much as phi can move the pieces (reach: the range of
    phi), duals z = mu / s with sum z = 1: centred within the term and dual feasible in u.
    """
    M, P = a.shape
    u, s, z = np.empty(M), np.empty((M, P)), np.empty((M, P))
    for i in range(M):
        top, amax = -np.inf, 0.0
        for j in range(P):
            top = max(top, a[i, j] * phi[i] + b[i, j])
            amax = max(amax, abs(a[i, j]))
        u[i] = top + max(1.0, amax * reach[i])
        inv_sum = 0.0
        for j in range(P):
            s[i, j] = u[i] - (a[i, j] * phi[i] + b[i, j])
            inv_sum += 1.0 / s[i, j]
        for j in range(P):
            z[i, j] = 1.0 / (inv_sum * s[i, j])
    return u, s, z


def _residuals(a, b, u, s, z, phi, rp, rd_u, adual, S0, S1, curv, ds, dz, du, ap, ad):
    """First the step (ap, ad) along (ds, dz, du), then the residuals and curvature there."""
    M, P = a.shape
    prim, comp = np.zeros(M), np.zeros(M)
    for i in prange(M):
        zs, az, worst, s0, s1, s2, sz = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        u[i] += ap * du[i]
        for j in range(P):
            s[i, j] += ap * ds[i, j]
            z[i, j] += ad * dz[i, j]
            r = a[i, j] * phi[i] - u[i] + s[i, j] + b[i, j]
            rp[i, j] = r
            worst = max(worst, abs(r))
            zs += z[i, j]
            az += a[i, j] * z[i, j]
            sz += s[i, j] * z[i, j]
            D = z[i, j] / s[i, j]
            s0 += D
            s1 += D * a[i, j]
            s2 += D * a[i, j] * a[i, j]
        rd_u[i], adual[i], prim[i], comp[i] = 1.0 - zs, az, worst, sz
        S0[i], S1[i], curv[i] = s0, s1, s2 - s1 * s1 / s0
    return prim.max(), np.abs(rd_u).max(), comp.sum()


def _rhs(a, s, z, rp, rd_u, S0, S1, corrected, ds_a, dz_a, sigma_mu, rho, r_u, psi):
    M, P = a.shape
    for i in prange(M):
        rs, ps = 0.0, 0.0
        for j in range(P):
            rc = s[i, j] * z[i, j]
            if corrected:
                rc += ds_a[i, j] * dz_a[i, j] - sigma_mu
            r = (z[i, j] * rp[i, j] - rc) / s[i, j]
            rho[i, j] = r
            rs += r
            ps += a[i, j] * (z[i, j] + r)
        r_u[i] = rd_u[i] - rs
        psi[i] = ps + S1[i] * r_u[i] / S0[i]


def _step(a, s, z, rp, rho, S0, S1, r_u, dphi, ds, dz, du):
    """The direction's (ds, dz, du), its largest primal and dual steps, and the sums
    (sum s dz, sum ds z, sum ds dz) that give sum (s + ap ds)(z + ad dz) for any steps.
    """
    M, P = a.shape
    ap, ad = np.full(M, np.inf), np.full(M, np.inf)
    sums = np.zeros((M, 3))
    for i in prange(M):
        du[i] = (S1[i] * dphi[i] - r_u[i]) / S0[i]
        lp, ld, q0, q1, q2 = np.inf, np.inf, 0.0, 0.0, 0.0
        for j in range(P):
            Gd = a[i, j] * dphi[i] - du[i]
            d_s = -rp[i, j] - Gd
            d_z = rho[i, j] + z[i, j] / s[i, j] * Gd
            ds[i, j], dz[i, j] = d_s, d_z
            if d_s < 0:
                lp = min(lp, s[i, j] / -d_s)
            if d_z < 0:
                ld = min(ld, z[i, j] / -d_z)
            q0 += s[i, j] * d_z
            q1 += d_s * z[i, j]
            q2 += d_s * d_z
        ap[i], ad[i] = lp, ld
        sums[i, 0], sums[i, 1], sums[i, 2] = q0, q1, q2
    return ap.min(), ad.min(), sums.sum(0)


_g_residuals, _g_residuals_p = _jit(_residuals), _pjit(_residuals)
_g_rhs, _g_rhs_p = _jit(_rhs), _pjit(_rhs)
_g_step, _g_step_p = _jit(_step), _pjit(_step)
