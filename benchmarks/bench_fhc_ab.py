"""The FHC solve of this tree against the same module at another git revision, interleaved.

    source scripts/env.sh
    python benchmarks/bench_fhc_ab.py --against HEAD~1 --sizes 7,56,112 --instances 12,3,3

A change to the problem's formulation should give the same optimum faster. Both versions solve the
same instances (those of benchmarks/bench_scale.py: districts tiled from phase 3, 75 scenarios,
24 h, switching costs), one after the other per instance, so a machine that speeds up or slows
down mid-run touches both alike. Prints per size the median ms per solve of each, their ratio,
the largest relative objective gap and the largest difference between the two plans (kWh).
`ems_optimizer/fhc.py` is read from the revision with `git show` and imported under another name;
everything it imports comes from this tree.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_scale import instances  # noqa: E402

from ems_optimizer.factory import SWITCHING_WEIGHT  # noqa: E402
from ems_optimizer.fhc import FhcProblem  # noqa: E402
from ems_site.district import tile  # noqa: E402
from ems_site.source import community_data  # noqa: E402

FHC = "src/ems_optimizer/ems_optimizer/fhc.py"


def module_at(revision: str, folder: pathlib.Path):
    """fhc.py as it was at ``revision``, imported as its own module."""
    try:
        text = subprocess.run(
            ["git", "show", f"{revision}:{FHC}"], cwd=ROOT, check=True, capture_output=True
        ).stdout
    except subprocess.CalledProcessError as err:
        sys.exit(f"--against: {err.stderr.decode().strip()}")
    path = folder / "fhc_reference.py"
    path.write_bytes(text)
    spec = importlib.util.spec_from_file_location("fhc_reference", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while it loads
    spec.loader.exec_module(module)
    return module


def compare(reference, b: int, count: int, args) -> dict:
    data = tile(community_data(phase="3"), b, args.seed)  # up to 7: phase 3's own buildings
    n, h = args.scenarios, args.horizon
    insts = instances(data, n, h, count, args.seed)
    ours = FhcProblem(b, h, n, SWITCHING_WEIGHT, solver="piqp")
    theirs = reference.FhcProblem(b, h, n, SWITCHING_WEIGHT, solver="piqp")
    ms_ours, ms_ref, gaps, plans = [], [], [], []
    for _ in range(args.rounds):
        for inst in insts:
            a, r = ours.solve(**inst), theirs.solve(**inst)
            if a.status != "optimal" or r.status != "optimal":
                sys.exit(f"{b} buildings: statuses {a.status!r} (ours), {r.status!r} (reference)")
            ms_ours.append(1e3 * a.solve_time_s)
            ms_ref.append(1e3 * r.solve_time_s)
            gaps.append(abs(a.objective - r.objective) / max(abs(r.objective), 1e-12))
            plans.append(float(np.abs(a.energy_kwh - r.energy_kwh).max()))
    return dict(
        ours=float(np.median(ms_ours)),
        reference=float(np.median(ms_ref)),
        gap=max(gaps),
        plan=max(plans),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", default="HEAD", help="git revision of the reference")
    parser.add_argument("--sizes", default="7,56", help="buildings, comma-separated")
    parser.add_argument("--instances", default="6", help="instances per size (or one count)")
    parser.add_argument("--rounds", type=int, default=2, help="passes over the instances")
    parser.add_argument("--scenarios", type=int, default=75)
    parser.add_argument("--horizon", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sizes = [int(v) for v in args.sizes.split(",")]
    counts = [int(v) for v in args.instances.split(",")]
    counts = counts * len(sizes) if len(counts) == 1 else counts
    if len(counts) != len(sizes):
        sys.exit("--instances: give one count, or one per size")
    with tempfile.TemporaryDirectory() as tmp:
        reference = module_at(args.against, pathlib.Path(tmp))
        print(f"ours: this tree; reference: {FHC} at {args.against}")
        head = ("buildings", "ours ms", "ref ms", "ratio", "obj gap", "plan kWh")
        print(" ".join(f"{h:>9}" for h in head))
        for b, n in zip(sizes, counts):
            r = compare(reference, b, n, args)
            ratio = r["ours"] / r["reference"]
            row = (f"{b}", f"{r['ours']:.2f}", f"{r['reference']:.2f}", f"{ratio:.3f}")
            row += (f"{r['gap']:.1e}", f"{r['plan']:.1e}")
            print(" ".join(f"{v:>9}" for v in row), flush=True)


if __name__ == "__main__":
    main()
