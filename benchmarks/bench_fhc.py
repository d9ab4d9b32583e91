"""FHC solve time on real instances of a run, beside the same LP solved by scipy's HiGHS.

    source scripts/env.sh
    python benchmarks/bench_fhc.py --run runs/main --instances 30
    python benchmarks/bench_fhc.py --run runs/stochastic --instances 20   # 7 x 75 x 24
    python benchmarks/bench_fhc.py --run runs/stochastic --plan-scenarios 10,25 --solvers piqp

Instances are the optimiser's real inputs, read back from the run's bag (observation + the forecast
of the same hour, all its scenarios). Each is solved by FhcProblem with each CasADi solver (built
once, re-solved) and, as the reference, as the independently written plain LP of
tests/reference_lp.py (one epigraph variable per scenario and term) by scipy's HiGHS, with its
default choice of method and with its interior point method (timing only linprog). Prints median
ms per solve, the ratio to the faster HiGHS method, the largest objective gap, and the run's own
closed-loop wall time and solver share from its kpis.json. With --plan-scenarios K,..., each
instance is also planned with K of its scenarios (ems_optimizer.reduction, selection time
included) and the plan scored under all of them: the gap is how much worse than the optimum it
does on the full scenario set (a plan of fewer scenarios is an approximation, not the same LP).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
from rosbags.rosbag2 import Reader

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from ems_core.settings import SPECS  # noqa: E402
from ems_optimizer.factory import SWITCHING_WEIGHT  # noqa: E402
from ems_optimizer.fhc import FhcProblem, schedule_objective  # noqa: E402
from ems_optimizer.reduction import forward_selection  # noqa: E402
from ems_sim.bag import ems_typestore  # noqa: E402
from reference_lp import timed_reference  # noqa: E402

DEFAULT_MODEL_EFFICIENCY = SPECS["model_efficiency"].default  # what the optimiser plans with


def instances_from_bag(bag: pathlib.Path, count: int, horizon: int = 24):
    store = ems_typestore()
    obs, fcs = {}, {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic == "/ems/observation":
                m = store.deserialize_cdr(raw, conn.msgtype)
                obs[m.step] = m
            elif conn.topic == "/ems/forecast":
                m = store.deserialize_cdr(raw, conn.msgtype)
                fcs[m.origin_step] = m
    steps = sorted(set(obs) & set(fcs))
    picked = [steps[i] for i in np.linspace(0, len(steps) - 1, count).astype(int)]
    out = []
    for k in picked:
        o, f = obs[k], fcs[k]
        n, b = f.n_scenarios, len(f.building_ids)
        out.append(
            dict(
                soc0=np.asarray(o.soc_kwh),
                capacity=np.asarray(o.capacity_kwh),
                nominal_power=np.asarray(o.nominal_power_kw),
                efficiency=np.full(b, DEFAULT_MODEL_EFFICIENCY),
                forecast=np.asarray(f.scenarios).reshape(n, b, f.horizon)[:, :, :horizon],
                weights=np.asarray(f.weights),
                price=np.asarray(o.price_per_kwh)[:horizon],
                carbon=np.asarray(o.carbon_kg_per_kwh)[:horizon],
                prev_district_net=float(np.sum(o.net_consumption_kwh)),
            )
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", default="runs/main", help="a run folder with bag/")
    parser.add_argument("--instances", type=int, default=30)
    parser.add_argument("--solvers", default="ipopt,piqp")
    parser.add_argument("--plan-scenarios", default="", help="K,...: also plan with K scenarios")
    args = parser.parse_args()
    insts = instances_from_bag(pathlib.Path(args.run) / "bag", args.instances)
    n, b, h = insts[0]["forecast"].shape

    refs = {}  # method -> (ms, objectives)
    for method in ("highs", "highs-ipm"):
        timed = [timed_reference(inst, method, SWITCHING_WEIGHT) for inst in insts]
        ms, obj = [t[0] for t in timed], [t[1] for t in timed]
        refs[method] = (ms, obj)
    best = min(refs, key=lambda m: np.median(refs[m][0]))
    highs_ms, highs_obj = refs[best]
    print(f"{len(insts)} instances from {args.run}: B={b}, H={h}, N={n}, with switching costs")
    print(f"{'solver':12} {'median ms':>10} {'p90 ms':>9} {'vs HiGHS':>9} {'max rel gap':>12}")
    for method, (ms, _) in refs.items():
        print(
            f"{method:12} {np.median(ms):10.2f} {np.percentile(ms, 90):9.2f} "
            f"{np.median(highs_ms) / np.median(ms):8.2f}x "
            f"{'(reference)' if method == best else '':>12}"
        )
    for solver in args.solvers.split(","):
        problem = FhcProblem(b, h, n, SWITCHING_WEIGHT, solver=solver)
        ms, gaps = [], []
        for inst, ref in zip(insts, highs_obj):
            sol = problem.solve(**inst)
            ms.append(1e3 * sol.solve_time_s)
            gaps.append(abs(sol.objective - ref) / max(abs(ref), 1e-12))
        speedup = np.median(highs_ms) / np.median(ms)
        print(
            f"{solver:12} {np.median(ms):10.2f} {np.percentile(ms, 90):9.2f} "
            f"{speedup:8.2f}x {max(gaps):12.2e}"
        )
    for k in [int(v) for v in args.plan_scenarios.split(",") if v]:
        problem = FhcProblem(b, h, min(k, n), SWITCHING_WEIGHT, solver="piqp")
        ms, gaps = [], []
        for inst, ref in zip(insts, highs_obj):
            t0 = time.perf_counter()
            kept, weights = forward_selection(inst["forecast"], inst["weights"], k)
            sol = problem.solve(**{**inst, "forecast": inst["forecast"][kept], "weights": weights})
            ms.append(1e3 * (time.perf_counter() - t0))
            args_full = [inst[key] for key in ("forecast", "weights", "price", "carbon")]
            full = schedule_objective(
                sol.energy_kwh, *args_full, inst["prev_district_net"], SWITCHING_WEIGHT
            )
            gaps.append((full - ref) / max(abs(ref), 1e-12))
        print(
            f"{'piqp K=' + str(k):12} {np.median(ms):10.2f} {np.percentile(ms, 90):9.2f} "
            f"{np.median(highs_ms) / np.median(ms):8.2f}x {max(gaps):12.2e}  "
            f"(median gap {np.median(gaps):.2e}, on all {n} scenarios)"
        )
    kpis = pathlib.Path(args.run) / "kpis.json"
    if kpis.exists():
        run = json.loads(kpis.read_text())
        t = run["timings"]
        solver = (
            f", solver {t['solve_s']:.0f} s ({100 * t['solve_s'] / t['wall_s']:.0f} %) over "
            f"{t['n_solves']} solves"
            if "solve_s" in t
            else ""
        )
        print(f"closed loop of {args.run} ({run['mode']}): {t['wall_s']:.0f} s wall{solver}")


if __name__ == "__main__":
    main()
