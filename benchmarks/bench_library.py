"""Time to fit the residual library of `residual_trajectories`, and its scenarios' quality.

    source scripts/env.sh
    python benchmarks/bench_library.py                    # the default model's 24-lead library
    python benchmarks/bench_library.py --leads 6 --reference

Fits the library of the cached default model (trained first if missing) from scratch, in a
temporary folds folder, as the first `residual_trajectories` run does: fold models of at most
FOLD_TREES trees per lead (ems_forecaster.scenarios). With --reference it also fits, in the same
run, the library of folds with the model's own tree count (600: the library as it was fitted
before FOLD_TREES). For each library it prints the wall time and, out of sample on phase 2
(buildings 6-10, never in a library), the energy score and the 10-90 % and 5-95 % coverage of
75 scenarios drawn around the served model's forecasts at every --every-th origin.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from ems_forecaster import scenarios, store
from ems_forecaster.factory import corrections_of
from ems_forecaster.features import WINDOW
from ems_forecaster.model import load_level
from ems_metrics.forecast_metrics import energy_score, interval_coverage
from ems_sim.dataset import load_phase


def quality(library, model, phase: str, every: int, n_scenarios: int = 75) -> dict:
    """ES and interval coverage of the library's scenarios around ``model``'s forecasts."""
    served = model.with_corrections(corrections_of({}))
    data = load_phase(phase)
    load, solar, exog = data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous
    net = load - solar
    leads = library.n_leads
    origins = np.arange(WINDOW, net.shape[0] - leads + 1)
    point = served.predict_origins(load, solar, exog, origins, leads)  # [O, B, L]
    actual = net[origins[:, None] + np.arange(leads)].transpose(0, 2, 1)
    level = load_level(load, origins)
    draw = scenarios.ResidualTrajectories(library, n_scenarios, seed=0).draw
    es, c80, c90 = [], [], []
    for i in range(0, origins.size, every):
        sets = draw(int(origins[i]), point[i], level[i]).transpose(1, 0, 2)  # [B, N, L]
        es.append(energy_score(actual[i], sets))
        c80.append(interval_coverage(actual[i], sets, 0.1, 0.9))
        c90.append(interval_coverage(actual[i], sets, 0.05, 0.95))
    return {"es": np.mean(es), "coverage_80": np.mean(c80), "coverage_90": np.mean(c90)}


def fit(model, trees: int) -> tuple[float, object]:
    saved = scenarios.FOLD_TREES
    scenarios.FOLD_TREES = trees
    try:
        with tempfile.TemporaryDirectory(prefix="bench-folds-") as folds:
            start = time.perf_counter()
            library = scenarios.fit_residual_library(model, folds=folds, progress=True)
            return time.perf_counter() - start, library
    finally:
        scenarios.FOLD_TREES = saved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--leads", type=int, default=24)
    parser.add_argument("--reference", action="store_true", help="also the model's own trees")
    parser.add_argument("--every", type=int, default=3, help="every n-th origin of phase 2")
    args = parser.parse_args()
    model = store.truncated(store.load_or_train(24, 0, None, True), args.leads)
    rows = [("ours", scenarios.FOLD_TREES)]
    if args.reference:
        rows.append(("reference", model.n_estimators))
    print(f"{'library':>10} {'trees':>6} {'fit s':>8} {'ES':>8} {'cov 80':>7} {'cov 90':>7}")
    for name, trees in rows:
        seconds, library = fit(model, trees)
        q = quality(library, model, "2", args.every)
        print(
            f"{name:>10} {trees:>6} {seconds:>8.1f} {q['es']:>8.4f} "
            f"{q['coverage_80']:>7.4f} {q['coverage_90']:>7.4f}"
        )


if __name__ == "__main__":
    main()
