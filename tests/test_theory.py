"""The performance bound: its regimes, and a fit that recovers known parameters."""

import numpy as np
import pandas as pd
import pytest

from ems_bringup.theory import fit_bound, fit_sweep, performance_bound, plot_theory

V = np.arange(1, 13)


def test_bound_regimes():
    low = performance_bound(V, 0.8, A=0.001, B=0.1, a=0.95)  # low switching cost: grows with v
    assert np.all(np.diff(low) > 0)
    high = performance_bound(V, 0.8, A=0.05, B=0.1, a=0.95)  # high: an interior best v (3)
    assert int(np.argmin(high)) + 1 == 3
    stochastic = performance_bound(
        V, 0.8, A=0.05, B=0.05, a=0.95
    )  # smaller B: the best v moves out (5)
    assert int(np.argmin(stochastic)) + 1 == 5
    # hand case: v = 1, a = 0.5: opt + A + B sqrt(1 - 0.5^4)
    assert performance_bound(1, 1.0, 2.0, 3.0, 0.5) == pytest.approx(
        1 + 2 + 3 * np.sqrt(1 - 0.0625)
    )
    with pytest.raises(ValueError, match="a: must lie"):
        performance_bound(V, 0, 0, 0, 1.0)
    with pytest.raises(ValueError, match="v: commitment"):
        performance_bound([0.5], 0, 0, 0, 0.5)


def test_fit_recovers_the_parameters():
    truth = dict(opt=0.85, A=0.04, B=0.03, a=0.7)
    score = performance_bound(V, **truth)
    fit = fit_bound(V, score)
    assert fit["rmse"] < 1e-7
    np.testing.assert_allclose(
        performance_bound(V, fit["opt"], fit["A"], fit["B"], fit["a"]), score, atol=1e-6
    )
    noisy = score + np.random.default_rng(0).normal(0, 5e-4, V.size)
    assert fit_bound(V, noisy)["rmse"] < 1e-3
    with pytest.raises(ValueError, match="at least 4"):
        fit_bound([1, 2], [0.9, 0.8])


def test_fit_sweep_reads_a_diagonal_sweep(tmp_path):
    rows = [
        {
            "v": v,
            "switching_costs": sc,
            "study_score": performance_bound(v, 0.85, 0.05 if sc else 0.0, 0.02, 0.8),
        }
        for v in V
        for sc in (True, False)
    ]
    pd.DataFrame(rows).to_csv(tmp_path / "results.csv", index=False)
    fits = fit_sweep(tmp_path)
    assert set(fits) == {"switching_costs=False", "switching_costs=True"}
    assert fits["switching_costs=True"]["A"] > fits["switching_costs=False"]["A"]
    plot_theory(tmp_path / "theory.png", fits)
    assert (tmp_path / "theory.png").stat().st_size > 10_000
