"""FHC solve time against district size, beside the same LP solved by scipy's HiGHS.

    source scripts/env.sh
    python benchmarks/bench_scale.py --sizes 7,28,112 --instances 3
    python benchmarks/bench_scale.py --sizes 7,28,112,448,1000 --reference-max 112

Districts come from the real buildings (`ems_site.district.tile` of CityLearn 2022 phase 3, the
`district` key of `ems run`), so every size has real load, PV and battery shapes. An instance is
the optimiser's input at an hour of the year: SOC at half capacity, the tariff and carbon of the
next H hours, and N equiprobable scenarios of each building's net load, the true one times
(1 + 0.2 z) with z seeded standard normal draws (the shape of `gaussian_proportional`). Each size
is solved by FhcProblem with the default solver (built once, re-solved) and, up to
--reference-max buildings, as the independently written plain LP of tests/reference_lp.py by
HiGHS's interior point (timing only linprog). Prints per size the median ms per solve, the
reference's, the largest objective gap, the size of one forecast message (float64, and float32),
the peak memory, and at the end the growth exponent of our time (least squares on log time
against log buildings).
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from ems_core.settings import SPECS  # noqa: E402
from ems_optimizer.factory import SWITCHING_WEIGHT  # noqa: E402
from ems_optimizer.fhc import FhcProblem  # noqa: E402
from ems_site.district import tile  # noqa: E402
from ems_site.source import community_data  # noqa: E402
from reference_lp import timed_reference  # noqa: E402

DEFAULT_MODEL_EFFICIENCY = SPECS["model_efficiency"].default  # what the optimiser plans with

HOURS = (1000, 3000, 5000, 7000)  # instances at these hours of the year (cycled)


def instances(data, n_scenarios: int, horizon: int, count: int, seed: int):
    """``count`` optimiser inputs for every building of ``data`` (module docstring)."""
    rng = np.random.default_rng(seed)
    b = len(data.building_ids)
    net = data.non_shiftable_load_kwh - data.solar_generation_kwh
    cap = np.array([x.capacity_kwh for x in data.batteries])
    power = np.array([x.nominal_power_kw for x in data.batteries])
    out = []
    for i in range(count):
        k = HOURS[i % len(HOURS)] + i // len(HOURS)
        truth = net[k : k + horizon].T  # [B, H]
        z = rng.standard_normal((n_scenarios, b, horizon))
        out.append(
            dict(
                soc0=cap / 2,
                capacity=cap,
                nominal_power=power,
                efficiency=np.full(b, DEFAULT_MODEL_EFFICIENCY),
                forecast=truth[None] * (1 + 0.2 * z),
                weights=np.full(n_scenarios, 1.0 / n_scenarios),
                price=data.price_per_kwh[k : k + horizon],
                carbon=data.carbon_kg_per_kwh[k : k + horizon],
                prev_district_net=float(net[k - 1].sum()),
            )
        )
    return out


def reference(inst) -> tuple[float, float]:
    """(ms, objective) of the plain LP by HiGHS's interior point."""
    return timed_reference(inst, "highs-ipm", SWITCHING_WEIGHT)


def peak_mb() -> float:
    """This process's peak resident memory so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", default="7,28,112", help="buildings, comma-separated")
    parser.add_argument("--instances", type=int, default=3)
    parser.add_argument("--scenarios", type=int, default=75)
    parser.add_argument("--horizon", type=int, default=24)
    parser.add_argument("--solver", default="piqp")
    parser.add_argument("--reference-max", type=int, default=112, help="HiGHS up to this size")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    phase = community_data(phase="3")
    n, h = args.scenarios, args.horizon
    print(
        f"FHC {args.solver} vs HiGHS interior point, N={n} scenarios, H={h} h, switching costs, "
        f"{args.instances} instances per size (districts tiled from phase 3)"
    )
    print(
        f"{'buildings':>9} {'ours ms':>9} {'HiGHS ms':>10} {'ratio':>7} {'max rel gap':>12} "
        f"{'msg MB f64':>10} {'f32':>6} {'peak MB':>8}"
    )
    ours = []
    for b in sizes:
        insts = instances(tile(phase, b, args.seed), n, h, args.instances, args.seed)
        problem = FhcProblem(b, h, n, SWITCHING_WEIGHT, solver=args.solver)
        ms, objs = [], []
        for inst in insts:
            sol = problem.solve(**inst)
            ms.append(1e3 * sol.solve_time_s)
            objs.append(sol.objective)
        ours.append(np.median(ms))
        ref_ms, gap = "", ""
        if b <= args.reference_max:
            refs = [reference(inst) for inst in insts]
            ref_med = np.median([r[0] for r in refs])
            gaps = [abs(o - r[1]) / max(abs(r[1]), 1e-12) for o, r in zip(objs, refs)]
            ref_ms, gap = f"{ref_med:10.1f}", f"{max(gaps):12.2e}"
            ratio = f"{ref_med / np.median(ms):6.1f}x"
        else:
            ref_ms, gap, ratio = f"{'-':>10}", f"{'-':>12}", f"{'-':>7}"
        msg = b * n * h  # the scenario array of one forecast message
        print(
            f"{b:9d} {np.median(ms):9.1f} {ref_ms} {ratio} {gap} "
            f"{msg * 8 / 1e6:10.2f} {msg * 4 / 1e6:6.2f} {peak_mb():8.0f}"
        )
    if len(sizes) > 1:
        slope = np.polyfit(np.log(sizes), np.log(ours), 1)[0]
        print(f"growth exponent of ours, {sizes[0]} to {sizes[-1]} buildings: {slope:.2f}")


if __name__ == "__main__":
    main()
