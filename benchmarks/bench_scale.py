"""FHC solve time against district size, beside the same LP solved by scipy's HiGHS.

    source scripts/env.sh
    python benchmarks/bench_scale.py --sizes 7,28,112 --instances 3
    python benchmarks/bench_scale.py --sizes 7,14,28,56,112 --reference-max 56 \
        --figure docs/figures/scale/scaling.png --json docs/figures/scale/scaling.json

Districts come from the real buildings (`ems_site.district.tile` of CityLearn 2022 phase 3, the
`district` key of `ems run`), so every size has real load, PV and battery shapes. An instance is
the optimiser's input at an hour of the year: SOC at half capacity, the tariff and carbon of the
next H hours, and N equiprobable scenarios of each building's net load, the true one times
(1 + 0.2 z) with z seeded standard normal draws (the shape of `gaussian_proportional`). Each size
is solved by FhcProblem with --solver (default ipm; CasADi ones built once, re-solved) and, up to
--reference-max buildings, as the independently written plain LP of tests/reference_lp.py by
HiGHS's interior point (timing only linprog). Each size runs in its own process (so
its peak memory is its own): prints per size the one-off build time of the CasADi problem, the
median ms per solve, the reference's, the largest objective gap, both processes' peak memory, and
what the instances' forecasts weigh: one ScenarioForecast message (serialised by rclpy), and what
it takes in a bag (written by the run's own recorder, MCAP zstd chunks) at full precision and at
the precision a fan travels with (`ems_core.contract.fan_precision`), with that stored size times
8,760 hours; at the end the growth exponent of our time (least squares on log time against log
buildings; and of the largest two sizes, which small sizes' fixed costs do not flatten).
--also SOLVER measures a second solver beside ours on the same instances (up to --also-max
buildings). --figure draws time and memory against buildings; --json keeps every number with the
arguments.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import pathlib
import resource
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from ems_core.contract import FORECAST, fan_precision  # noqa: E402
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


def stored_mb(insts, building_ids, precise: bool) -> tuple[float, float]:
    """(serialised MB, MB in a bag) per forecast message of these instances' scenarios, at full
    precision or at the contract's fan precision (module docstring)."""
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message

    from ems_forecaster.forecaster_node import forecast_msg
    from ems_forecaster.service import IssuedForecast
    from ems_sim.bag import BagRecorder

    with tempfile.TemporaryDirectory() as tmp:
        bag = BagRecorder(pathlib.Path(tmp) / "bag", topics=[FORECAST.name])
        raw = 0
        for k, inst in enumerate(insts):
            fan = inst["forecast"] if precise else fan_precision(inst["forecast"])
            n = fan.shape[0]
            fc = IssuedForecast(k, k + 1, fan.mean(axis=0), fan, np.full(n, 1 / n), "bench")
            cdr = serialize_message(forecast_msg(fc, building_ids, Time()))
            raw += len(cdr)
            bag.write(FORECAST.name, k, cdr)
        bag.close()
        stored = sum(f.stat().st_size for f in (pathlib.Path(tmp) / "bag").glob("*.mcap"))
    return raw / len(insts) / 1e6, stored / len(insts) / 1e6


def measure_ours(b: int, args) -> dict:
    """Build and solve one size (run in a fresh process, so its peak memory is its own)."""
    data = tile(community_data(phase="3"), b, args.seed)
    insts = instances(data, *_shape(args))
    msg_mb, full_mb = stored_mb(insts, data.building_ids, precise=True)
    fan_mb = stored_mb(insts, data.building_ids, precise=False)[1]
    start = time.perf_counter()
    problem = FhcProblem(b, args.horizon, args.scenarios, SWITCHING_WEIGHT, solver=args.solver)
    build_s = time.perf_counter() - start
    sols = [problem.solve(**inst) for inst in insts]
    return dict(
        build_s=build_s,
        ms=float(np.median([1e3 * s.solve_time_s for s in sols])),
        objectives=[s.objective for s in sols],
        statuses=[s.status for s in sols],
        peak_mb=peak_mb(),
        message_mb=msg_mb,
        stored_mb_full=full_mb,
        stored_mb_fan=fan_mb,
    )


def measure_reference(b: int, args) -> dict:
    """The same instances by HiGHS (a fresh process too)."""
    insts = instances(tile(community_data(phase="3"), b, args.seed), *_shape(args))
    refs = [reference(inst) for inst in insts]
    return dict(
        ms=float(np.median([r[0] for r in refs])),
        objectives=[r[1] for r in refs],
        peak_mb=peak_mb(),
    )


def _shape(args):
    return args.scenarios, args.horizon, args.instances, args.seed


def in_child(fn, *args):
    """fn(*args) in a spawned process: its result dict."""
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args)


def figure(rows: list[dict], path: pathlib.Path, args) -> None:
    """Time per solve and peak memory against buildings, ours beside the reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.2))

    def series(ax, key, field, style, label, scale=1.0):
        """One line of the rows that measured `key` (ours, also, reference)."""
        picked = [r for r in rows if r.get(key)]
        if picked:
            x = [r["buildings"] for r in picked]
            ax.loglog(x, [r[key][field] * scale for r in picked], style, label=label)

    series(ax_t, "ours", "ms", "o-", f"ours ({args.solver}), solve", 1e-3)
    if max(r["ours"]["build_s"] for r in rows) >= 1e-2:  # ipm has nothing to build
        series(ax_t, "ours", "build_s", "s--", "ours, one-off build")
    series(ax_t, "also", "ms", "d-", f"{args.also}, solve", 1e-3)
    series(ax_t, "also", "build_s", "d:", f"{args.also}, one-off build")
    series(ax_t, "reference", "ms", "^-", "HiGHS interior point, solve", 1e-3)
    ax_t.loglog([1000], [2.0], "k*", ms=10, label="goal: 1,000 buildings in 2 s")
    ax_t.set(xlabel="buildings", ylabel="seconds", title="time per FHC solve")
    ax_t.legend(fontsize=8)
    series(ax_m, "ours", "peak_mb", "o-", "ours (process peak)")
    series(ax_m, "also", "peak_mb", "d-", f"{args.also} (process peak)")
    series(ax_m, "reference", "peak_mb", "^-", "HiGHS (process peak)")
    ax_m.set(xlabel="buildings", ylabel="MB", title="peak memory of one size")
    ax_m.legend(fontsize=8)
    fig.suptitle(
        f"N = {args.scenarios} scenarios, H = {args.horizon} h, switching costs, "
        f"median of {args.instances} instances (districts tiled from phase 3)",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", default="7,28,112", help="buildings, comma-separated")
    parser.add_argument("--instances", type=int, default=3)
    parser.add_argument("--scenarios", type=int, default=75)
    parser.add_argument("--horizon", type=int, default=24)
    parser.add_argument("--solver", default="ipm")
    parser.add_argument("--also", help="a second solver measured beside, e.g. piqp")
    parser.add_argument("--also-max", type=int, default=10**9, help="--also up to this size")
    parser.add_argument("--reference-max", type=int, default=112, help="HiGHS up to this size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--figure", help="write the scaling figure (PNG) here")
    parser.add_argument("--json", help="write every measurement and these arguments here")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    n, h = args.scenarios, args.horizon
    print(
        f"FHC {args.solver} vs HiGHS interior point, N={n} scenarios, H={h} h, switching costs, "
        f"{args.instances} instances per size (districts tiled from phase 3), "
        "each size in its own process",
        flush=True,
    )
    also = argparse.Namespace(**{**vars(args), "solver": args.also}) if args.also else None
    print(
        f"{'buildings':>9} {'build s':>8} {'ours ms':>9} {'HiGHS ms':>10} {'ratio':>7} "
        f"{'max rel gap':>12} {'ours MB':>8} {'HiGHS MB':>9} {'msg MB':>8} {'bag MB':>7} "
        f"{'fan prec.':>9} {'GB/year':>8}"
        + (
            f" {args.also + ' ms':>10} {args.also + ' gap':>10} {args.also + ' MB':>9}"
            if also
            else ""
        ),
        flush=True,
    )
    rows = []
    for b in sizes:
        ours = in_child(measure_ours, b, args)
        row = {"buildings": b, "ours": ours}
        extra = ""
        if also and b <= args.also_max:
            other = in_child(measure_ours, b, also)
            row["also"] = other
            pairs = zip(ours["objectives"], other["objectives"])
            row["also_max_rel_gap"] = max(abs(o - r) / max(abs(r), 1e-12) for o, r in pairs)
            extra = f" {other['ms']:10.1f} {row['also_max_rel_gap']:10.2e} {other['peak_mb']:9.0f}"
        ref_ms, gap, ratio, ref_mb = f"{'-':>10}", f"{'-':>12}", f"{'-':>7}", f"{'-':>9}"
        if b <= args.reference_max:
            ref = in_child(measure_reference, b, args)
            row["reference"] = ref
            pairs = zip(ours["objectives"], ref["objectives"])
            gaps = [abs(o - r) / max(abs(r), 1e-12) for o, r in pairs]
            row["max_rel_gap"] = max(gaps)
            ref_ms, gap = f"{ref['ms']:10.1f}", f"{max(gaps):12.2e}"
            ratio, ref_mb = f"{ref['ms'] / ours['ms']:6.1f}x", f"{ref['peak_mb']:9.0f}"
        print(
            f"{b:9d} {ours['build_s']:8.1f} {ours['ms']:9.1f} {ref_ms} {ratio} {gap} "
            f"{ours['peak_mb']:8.0f} {ref_mb} {ours['message_mb']:8.3f} "
            f"{ours['stored_mb_full']:7.3f} {ours['stored_mb_fan']:9.3f} "
            f"{ours['stored_mb_fan'] * 8760 / 1e3:8.2f}" + extra,
            flush=True,
        )
        rows.append(row)
    summary = {"args": vars(args), "sizes": rows}
    if len(sizes) > 1:
        slope = float(np.polyfit(np.log(sizes), np.log([r["ours"]["ms"] for r in rows]), 1)[0])
        summary["growth_exponent"] = slope
        print(f"growth exponent of ours, {sizes[0]} to {sizes[-1]} buildings: {slope:.2f}")
        if len(sizes) > 2:  # the small sizes are overhead-bound: the largest two say more
            top = float(np.log(rows[-1]["ours"]["ms"] / rows[-2]["ours"]["ms"]))
            top /= float(np.log(sizes[-1] / sizes[-2]))
            summary["growth_exponent_top"] = top
            print(f"growth exponent of ours, {sizes[-2]} to {sizes[-1]} buildings: {top:.2f}")
        with_also = [r for r in rows if "also" in r]
        if len(with_also) > 1:
            x = [r["buildings"] for r in with_also]
            y = [r["also"]["ms"] for r in with_also]
            slope_also = float(np.polyfit(np.log(x), np.log(y), 1)[0])
            summary["growth_exponent_also"] = slope_also
            print(f"growth exponent of {args.also}, {x[0]} to {x[-1]} buildings: {slope_also:.2f}")
    if args.json:
        pathlib.Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.json).write_text(json.dumps(summary, indent=2))
    if args.figure:
        figure(rows, pathlib.Path(args.figure), args)
        print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
