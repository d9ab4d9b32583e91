"""The study's performance bound of FHC(v), and its fit to a sweep's diagonal (PAPER.md, "Theory").

    E[cost(FHC(v))] <= OPT + A / v + B sqrt(1 - a^(2 (v + 1)))

A = 2 T beta D grows with the switching-cost weight, B with the forecast error (stochastic
optimisation lowers it), a in (0, 1) is the decay of the forecast errors' correlation. With small A
the bound grows with v; with large A it has an interior minimum. ``fit_bound`` fits OPT, A, B and a
to measured (v, score) points by bounded least squares.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pandas as pd
import scipy.optimize


def performance_bound(v, opt: float, A: float, B: float, a: float) -> np.ndarray:
    """The bound OPT + A / v + B sqrt(1 - a^(2 (v + 1))) at commitment periods ``v``."""
    v = np.asarray(v, dtype=float)
    if np.any(v < 1):
        raise ValueError(f"v: commitment periods must be >= 1, got {v.min()}")
    if not 0.0 < a < 1.0:
        raise ValueError(f"a: must lie in (0, 1), got {a}")
    return opt + A / v + B * np.sqrt(1.0 - a ** (2.0 * (v + 1.0)))


def fit_bound(v, score) -> dict:
    """OPT, A, B >= 0 and a in (0, 1) minimising the squared gap to the points; with the RMSE."""
    v, score = np.asarray(v, dtype=float), np.asarray(score, dtype=float)
    if v.shape != score.shape or v.size < 4:
        raise ValueError(
            f"v, score: need at least 4 matching points, got {v.size} and {score.size}"
        )

    def residual(p):
        return performance_bound(v, *p) - score

    spread = float(np.ptp(score)) or 1e-3
    best = None
    for a0 in (0.3, 0.7, 0.95):  # the a-direction is not convex: a few starts
        start = [float(score.min()) - spread, spread, spread, a0]
        res = scipy.optimize.least_squares(
            residual, start, bounds=([-np.inf, 0.0, 0.0, 1e-6], [np.inf, np.inf, np.inf, 1 - 1e-6])
        )
        if best is None or res.cost < best.cost:
            best = res
    opt, A, B, a = (float(x) for x in best.x)
    return {"opt": opt, "A": A, "B": B, "a": a, "rmse": float(np.sqrt(np.mean(best.fun**2)))}


def fit_sweep(sweep_dir) -> dict:
    """Fit the bound to every setting of a diagonal sweep (results.csv with a ``v`` column)."""
    sweep_dir = pathlib.Path(sweep_dir)
    table = pd.read_csv(sweep_dir / "results.csv")
    if "v" not in table:
        raise ValueError(f"{sweep_dir}: not a diagonal sweep (run ems sweep --grid v=...)")
    keys = [k for k in ("forecast", "generator", "switching_costs", "phase") if k in table]
    groups = table.groupby(keys, sort=True) if keys else [((), table)]
    fits = {}
    for values, group in groups:
        values = values if isinstance(values, tuple) else (values,)
        name = ", ".join(f"{k}={x}" for k, x in zip(keys, values)) or "all"
        group = group.sort_values("v")
        fits[name] = {
            **fit_bound(group["v"], group["study_score"]),
            "v": group["v"].tolist(),
            "score": group["study_score"].tolist(),
        }
    return fits


def plot_theory(path, fits: dict | None = None) -> None:
    """theory.png: the bound's two regimes and, if given,
    fitted curves over the measured points.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = np.linspace(1, 12, 200)
    panels = 2 if fits else 1
    fig, axes = plt.subplots(
        1, panels, figsize=(6.5 * panels, 4.5), constrained_layout=True, squeeze=False
    )
    ax = axes[0, 0]
    for A, B, style, label in [
        (0.001, 0.1, "-", "low switching cost, deterministic"),
        (0.05, 0.1, "-", "high switching cost, deterministic"),
        (0.05, 0.05, "--", "high switching cost, stochastic (smaller B)"),
    ]:
        ax.plot(v, performance_bound(v, 0.8, A, B, 0.95), style, label=label)
    ax.set(
        title="Bound OPT + A/v + B sqrt(1 - a^(2(v+1))), a = 0.95",
        xlabel="commitment v (h)",
        ylabel="cost bound",
    )
    ax.legend(fontsize=8)
    if fits:
        ax = axes[0, 1]
        for i, (name, fit) in enumerate(fits.items()):
            color = f"C{i}"
            ax.plot(fit["v"], fit["score"], "o", color=color, label=f"{name} (measured)")
            ax.plot(
                v,
                performance_bound(v, fit["opt"], fit["A"], fit["B"], fit["a"]),
                color=color,
                label=f"fit: A={fit['A']:.3g}, B={fit['B']:.3g}, a={fit['a']:.2f}",
            )
        ax.set(title="Fitted to the sweep", xlabel="commitment v = v_F = v_O (h)", ylabel="score")
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_theory(sweep_dir) -> dict:
    """Fit the bound to a sweep's diagonal and write theory.json and theory.png next to it."""
    sweep_dir = pathlib.Path(sweep_dir)
    fits = fit_sweep(sweep_dir)
    (sweep_dir / "theory.json").write_text(json.dumps(fits, indent=2))
    plot_theory(sweep_dir / "theory.png", fits)
    return fits
