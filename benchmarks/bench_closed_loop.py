"""Wall time of the closed loop: the ROS 2 graph run beside the in-process run of the same config.

    source scripts/env.sh
    python benchmarks/bench_closed_loop.py                      # full year, phase 3, v = 1
    python benchmarks/bench_closed_loop.py --hours 720 --set solver=piqp

The in-process run is the reference: it is the same cores without DDS and processes, so the gap
is what the distribution costs. Prints one table; each run's outputs stay under --out.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time


def run(mode: str, out: pathlib.Path, sets: list[str]) -> dict:
    args = [
        sys.executable,
        "-m",
        "ems_bringup.cli",
        "run",
        "--mode",
        mode,
        "--out",
        str(out),
        "--quiet",
    ]
    for s in sets:
        args += ["--set", s]
    t0 = time.perf_counter()
    subprocess.run(args, check=True)
    wall = time.perf_counter() - t0
    result = json.loads((out / "kpis.json").read_text())
    return {
        "mode": mode,
        "command_s": wall,
        "loop_s": result["timings"]["wall_s"],
        "score": result["kpis"]["score"],
        "mae": result["forecast"]["effective"].get("mae"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--hours", type=int, default=8760)
    parser.add_argument("--set", action="append", default=[])
    parser.add_argument("--out", default="runs/bench_closed_loop")
    args = parser.parse_args()
    sets = [f"hours={args.hours}", *args.set]
    out = pathlib.Path(args.out)
    rows = [run(mode, out / mode, sets) for mode in ("inproc", "graph")]
    print(f"\nclosed loop, {args.hours} h, {' '.join(args.set) or 'defaults'}")
    print(f"{'mode':8} {'loop s':>9} {'command s':>10} {'score':>8} {'MAE':>8}")
    for r in rows:
        mae = f"{r['mae']:.4f}" if r["mae"] is not None else "-"
        print(
            f"{r['mode']:8} {r['loop_s']:9.1f} {r['command_s']:10.1f} {r['score']:8.4f} {mae:>8}"
        )
    print(f"graph / inproc loop time: {rows[1]['loop_s'] / rows[0]['loop_s']:.2f}x")


if __name__ == "__main__":
    main()
