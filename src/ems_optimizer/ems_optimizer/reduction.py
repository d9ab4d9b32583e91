"""Scenario reduction for the plan: fewer scenarios that keep the forecast's spread (pure core).

The FHC's solve time grows with the number of scenarios (one row per scenario, building and hour
in the carbon term alone), while a plan is one decision. Fast forward selection (Heitsch and
Roemisch, 2003) picks K of the N scenarios greedily: each pick is the one that most lowers the
weighted distance of every scenario to its nearest kept one. Each dropped scenario's weight then
moves to its nearest kept one, so the weights still sum to theirs. The distance is Euclidean over
the planning window's per-building trajectories, the inputs the plan sees.
"""

from __future__ import annotations

import numpy as np


def distances(scenarios: np.ndarray) -> np.ndarray:
    """[N, N] Euclidean distances between the scenarios [N, ...] (flattened)."""
    x = scenarios.reshape(scenarios.shape[0], -1)
    # the differences themselves, not |a|^2 + |b|^2 - 2ab: that cancels (d(a, a) != 0)
    return np.sqrt(np.square(x[:, None, :] - x[None, :, :]).sum(axis=2))


def forward_selection(scenarios: np.ndarray, weights: np.ndarray, k: int):
    """(kept indices in order of selection, their weights) of K scenarios out of [N, ...].

    K <= 0 or K >= N keeps them all, as they are. Ties go to the lowest index.
    """
    n = scenarios.shape[0]
    weights = np.asarray(weights, dtype=float)
    if k <= 0 or k >= n:
        return np.arange(n), weights
    d = distances(scenarios)
    nearest = np.full(n, np.inf)  # each scenario's distance to its nearest kept one
    kept: list[int] = []
    for _ in range(k):
        # cost of keeping u next: sum_i w_i min(nearest_i, d[i, u]); kept ones cost 0 already
        cost = weights @ np.minimum(nearest[:, None], d)
        cost[kept] = np.inf
        u = int(np.argmin(cost))
        kept.append(u)
        nearest = np.minimum(nearest, d[:, u])
    idx = np.array(kept)
    owner = idx[np.argmin(d[:, idx], axis=1)]  # each scenario's nearest kept one
    owner[idx] = idx  # a kept scenario owns itself (a duplicate could be nearer)
    new_weights = np.array([weights[owner == i].sum() for i in idx])
    return idx, new_weights
