"""FHC solve time on real instances of a run, beside the same LP solved by scipy's HiGHS.

    source scripts/env.sh
    python benchmarks/bench_fhc.py --run runs/main --instances 30

Instances are the optimiser's real inputs, read back from the run's bag (observation + the forecast
of the same hour). Each is solved by FhcProblem with each CasADi solver (built once, re-solved)
and, as the reference, as the independently written LP of tests/reference_lp.py by HiGHS
(timing only linprog). Prints median ms per solve, the ratio to HiGHS, and the largest objective gap.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np
import scipy.optimize
from rosbags.rosbag2 import Reader

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from reference_lp import build_reference_lp  # noqa: E402

from ems_optimizer.factory import DEFAULT_MODEL_EFFICIENCY, SWITCHING_WEIGHT  # noqa: E402
from ems_optimizer.fhc import FhcProblem  # noqa: E402
from ems_sim.bag import ems_typestore  # noqa: E402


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
        out.append(dict(
            soc0=np.asarray(o.soc_kwh), capacity=np.asarray(o.capacity_kwh),
            nominal_power=np.asarray(o.nominal_power_kw), efficiency=np.full(b, DEFAULT_MODEL_EFFICIENCY),
            forecast=np.asarray(f.scenarios).reshape(n, b, f.horizon)[:, :, :horizon],
            weights=np.asarray(f.weights), price=np.asarray(o.price_per_kwh)[:horizon],
            carbon=np.asarray(o.carbon_kg_per_kwh)[:horizon],
            prev_district_net=float(np.sum(o.net_consumption_kwh))))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default="runs/main", help="a run folder with bag/")
    parser.add_argument("--instances", type=int, default=30)
    parser.add_argument("--solvers", default="ipopt,piqp")
    args = parser.parse_args()
    insts = instances_from_bag(pathlib.Path(args.run) / "bag", args.instances)
    n, b, h = insts[0]["forecast"].shape

    highs_ms, highs_obj = [], []
    for inst in insts:
        lp = build_reference_lp(inst["soc0"], inst["capacity"], inst["nominal_power"], inst["efficiency"],
                                inst["forecast"], inst["weights"], inst["price"], inst["carbon"],
                                inst["prev_district_net"], SWITCHING_WEIGHT, True)
        t0 = time.perf_counter()
        res = scipy.optimize.linprog(**lp, method="highs")
        highs_ms.append(1e3 * (time.perf_counter() - t0))
        highs_obj.append(res.fun)
    print(f"{len(insts)} instances from {args.run}: B={b}, H={h}, N={n}, with switching costs")
    print(f"{'solver':10} {'median ms':>10} {'p90 ms':>8} {'vs HiGHS':>9} {'max rel gap':>12}")
    print(f"{'HiGHS LP':10} {np.median(highs_ms):10.2f} {np.percentile(highs_ms, 90):8.2f} {1.0:9.2f} {'(reference)':>12}")
    for solver in args.solvers.split(","):
        problem = FhcProblem(b, h, n, SWITCHING_WEIGHT, solver=solver)
        ms, gaps = [], []
        for inst, ref in zip(insts, highs_obj):
            sol = problem.solve(**inst)
            ms.append(1e3 * sol.solve_time_s)
            gaps.append(abs(sol.objective - ref) / max(abs(ref), 1e-12))
        speedup = np.median(highs_ms) / np.median(ms)
        print(f"{solver:10} {np.median(ms):10.2f} {np.percentile(ms, 90):8.2f} {speedup:8.2f}x {max(gaps):12.2e}")


if __name__ == "__main__":
    main()
