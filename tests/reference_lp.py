"""The FHC problem of docs/design.md section 5 written independently as an LP for scipy's HiGHS.

Shared by tests/test_fhc.py (optimum check) and benchmarks/bench_fhc.py (reference timing);
it uses nothing of ems_optimizer.
"""

import numpy as np
import scipy.optimize
import scipy.sparse


def build_reference_lp(
    soc0,
    cap,
    power,
    eta,
    yhat,
    w,
    price,
    carbon,
    prev,
    lam,
    curve,
    peak_weight=0.0,
    peak_ref=None,
    terminal_value=0.0,
):
    """The FHC LP (no epsilon) as matrices for linprog,
    built loop by loop from docs/design.md section 5. With ``peak_weight`` > 0 it adds the peak
    term: scenario k pays peak_weight * w_k * max(0, max_t (D_kt - M_t)) / max_t |M_t| over the
    hours t with a finite reference M_t = peak_ref[t]. With ``terminal_value`` f > 0 each kWh left
    in battery b at the end earns f * eta_b * (1/H) sum_t sum_k w_k (p_t / bp_k + e_t / be_k)."""
    N, B, H = yhat.shape
    n = {"c": B * H, "d": B * H, "s": B * H, "up": N * H, "ue": N * B * H, "ur": N * H, "uk": N}
    off = dict(zip(n, np.cumsum([0] + list(n.values()))))
    nx = sum(n.values())

    def c(b, t):
        return off["c"] + b * H + t

    def d(b, t):
        return off["d"] + b * H + t

    def s(b, t):
        return off["s"] + b * H + t

    def up(k, t):
        return off["up"] + k * H + t

    def ue(k, b, t):
        return off["ue"] + (k * B + b) * H + t

    def ur(k, t):
        return off["ur"] + k * H + t

    def uk(k):
        return off["uk"] + k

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
    hour_value = 0.0  # sum_t sum_k w_k (p_t / bp_k + e_t / be_k)
    for k in range(N):
        dist = yhat[k].sum(axis=0)
        bp = nonzero(sum(max(0.0, price[t] * dist[t]) for t in range(H)))
        be = nonzero(sum(max(0.0, carbon[t] * yhat[k, b, t]) for b in range(B) for t in range(H)))
        br = nonzero(sum(abs(dist[t] - (dist[t - 1] if t else prev)) for t in range(H)))
        hour_value += sum(w[k] * (price[t] / bp + carbon[t] / be) for t in range(H))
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
        # the peak: D_kt - M_t <= uk, D = dist + sum_b (c - d), for the hours with a reference
        active = [t for t in range(H) if peak_ref is not None and np.isfinite(peak_ref[t])]
        scale = nonzero(max([abs(peak_ref[t]) for t in active], default=0.0))
        cost[uk(k)] = peak_weight * w[k] / scale
        for t in active if peak_weight else []:
            row = {uk(k): -1.0}
            for b in range(B):
                row[c(b, t)] = 1.0
                row[d(b, t)] = -1.0
            A_ub.append(row)
            b_ub.append(peak_ref[t] - dist[t])
    for b in range(B):
        cost[s(b, H - 1)] -= terminal_value * eta[b] * hour_value / H
    bounds = (
        [(0, power[b]) for b in range(B) for _ in range(H)] * 2
        + [(0, cap[b]) for b in range(B) for _ in range(H)]
        + [(0, None)] * (n["up"] + n["ue"] + n["ur"] + n["uk"])
    )
    return dict(
        c=cost, A_ub=_sparse(A_ub, nx), b_ub=b_ub, A_eq=_sparse(A_eq, nx), b_eq=b_eq, bounds=bounds
    )


INSTANCE_KEYS = (
    "soc0",
    "capacity",
    "nominal_power",
    "efficiency",
    "forecast",
    "weights",
    "price",
    "carbon",
    "prev_district_net",
)
"""The FHC's inputs by name (``FhcProblem.solve``), in ``build_reference_lp``'s order."""


def instance_lp(inst: dict, lam: float, curve: bool = True, **terms) -> dict:
    """``build_reference_lp`` of an FHC instance (a dict of INSTANCE_KEYS, and ``peak_ref``
    if ``peak_weight`` > 0); ``terms``: peak_weight, terminal_value."""
    return build_reference_lp(
        *(inst[k] for k in INSTANCE_KEYS), lam, curve, peak_ref=inst.get("peak_ref"), **terms
    )


def reference_lp(inst: dict, lam: float, curve: bool = True, **terms) -> float:
    """The optimum of an FHC instance's plain LP by scipy's HiGHS (``terms``: instance_lp's)."""
    lp = instance_lp(inst, lam, curve, **terms)
    res = scipy.optimize.linprog(**lp, method="highs")
    assert res.status == 0, res.message
    return res.fun


def timed_reference(inst: dict, method: str = "highs-ipm", lam: float = 0.5):
    """(ms, objective) of an FHC instance's plain LP by scipy's HiGHS ``method``, switching
    weight ``lam``, power curve on.
    """
    import time

    lp = instance_lp(inst, lam)
    t0 = time.perf_counter()
    res = scipy.optimize.linprog(**lp, method=method)
    ms = 1e3 * (time.perf_counter() - t0)
    if res.status != 0:
        raise RuntimeError(f"HiGHS {method}: {res.message}")
    return ms, float(res.fun)


def _sparse(rows, nx):
    i = [r for r, row in enumerate(rows) for _ in row]
    j = [col for row in rows for col in row]
    v = [val for row in rows for val in row.values()]
    return scipy.sparse.csr_matrix((v, (i, j)), shape=(len(rows), nx))
