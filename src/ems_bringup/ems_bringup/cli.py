"""The ``ems`` command: run the closed loop (graph or in-process) and train the forecaster."""
from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys

from .config import ConfigError, load_config


def _run(args) -> int:
    cfg = load_config(args.config, args.set)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from ems_forecaster.factory import prepare

    cfg["model_path"] = prepare(cfg, progress=not args.quiet)  # train (once, cached) before any node starts
    from .outputs import save_config, write_outputs

    save_config(out, cfg)
    if args.mode == "inproc":
        from .inproc import run_inproc

        res = run_inproc(cfg, progress=not args.quiet)
        result = write_outputs(out, cfg, res["timeseries"], res["metrics"], res["timings"], "inproc", res["forecasts"])
    else:
        import pandas as pd

        from .bag_summary import read_run_bag
        from .graph import run_graph_processes, write_node_params

        bag = out / "bag"
        if bag.exists():
            shutil.rmtree(bag)
        raw_ts = out / "timeseries.csv"
        params = write_node_params(out, {**cfg, "bag_path": str(bag), "timeseries_path": str(raw_ts)})
        timings = run_graph_processes(params, out / "logs", cfg["hours"], cfg["start_step"], not args.quiet)
        summary = read_run_bag(bag, cfg["start_step"])
        timings.update(bag_messages=summary["counts"], solve_s=summary["solve_s"], n_solves=summary["n_solves"])
        end = cfg["start_step"] + cfg["hours"]
        if summary["metrics_step"] != end:
            print(f"ems: warning: the bag's newest metrics report is of hour {summary['metrics_step']}, "
                  f"not {end}: forecast metrics in kpis.json are partial", file=sys.stderr)
        result = write_outputs(out, cfg, pd.read_csv(raw_ts), summary["metrics"], timings, "graph",
                               summary["forecasts"])
    k = result["kpis"]
    print(json.dumps({"score": k["score"], "cost": k["cost"], "carbon": k["carbon"], "grid": k["grid"],
                      "mae": result["forecast"]["effective"].get("mae"),
                      "wall_s": round(result["timings"]["wall_s"], 1), "out": str(out)}))
    return 0


def _report(args) -> int:
    """Redraw a run folder's figures from its timeseries.csv, kpis.json and (if there) bag."""
    import pandas as pd

    from .report import plot_figures

    out = pathlib.Path(args.dir)
    result = json.loads((out / "kpis.json").read_text())
    forecasts = None
    if (out / "bag" / "metadata.yaml").exists():
        from .bag_summary import read_run_bag

        forecasts = read_run_bag(out / "bag", result["config"]["start_step"])["forecasts"]
    plot_figures(out, pd.read_csv(out / "timeseries.csv"), result, forecasts)
    print(out / "report.png")
    return 0


def _sweep(args) -> int:
    from .config import split_setting
    from .sweep import parse_grid, run_sweep

    sets = dict(split_setting(item) for item in args.set)
    try:
        table = run_sweep(args.config, sets, parse_grid(args.grid), args.out, args.scheduler, args.workers,
                          progress=not args.quiet)
    except RuntimeError as exc:
        print(f"ems sweep: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"cells": len(table), "out": args.out}))
    return 0


def _compare(args) -> int:
    import pandas as pd

    from .report import plot_net_load_comparison

    runs = {}
    for item in args.runs:
        label, sep, folder = item.partition("=")
        folder = folder if sep else label
        path = pathlib.Path(folder) / "timeseries.csv"
        if not path.exists():
            raise ConfigError(f"runs: {path} does not exist")
        runs[label] = pd.read_csv(path)
    plot_net_load_comparison(args.out, runs, args.week_start)
    print(args.out)
    return 0


def _theory(args) -> int:
    from .theory import write_theory

    fits = write_theory(args.dir)
    print(json.dumps({name: {k: round(v, 6) for k, v in fit.items() if k not in ("v", "score")}
                      for name, fit in fits.items()}, indent=2))
    return 0


def _train(args) -> int:
    from ems_forecaster.factory import default_model_path
    from ems_forecaster.training import evaluate, train_from_phase

    path = pathlib.Path(args.model) if args.model else default_model_path(args.leads, args.seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = train_from_phase("1", n_leads=args.leads, seed=args.seed, path=path, progress=True)
    report = evaluate(model, phase="3")
    print(json.dumps({"model": str(path), "phase3": report}, default=float))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="ems", description=__doc__)
    sub = parser.add_subparsers(dest="verb", required=True)
    run = sub.add_parser("run", help="run the closed loop and write bag, kpis.json, timeseries.csv, report.png")
    run.add_argument("--config", help="params YAML (default: ems_bringup's config/params.yaml)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    run.add_argument("--mode", choices=("graph", "inproc"), default="graph")
    run.add_argument("--out", required=True)
    run.add_argument("--quiet", action="store_true", help="no progress bars")
    run.set_defaults(func=_run)
    sweep = sub.add_parser("sweep", help="run the cross product of --grid values (in-process cells on Dask)")
    sweep.add_argument("--config", help="params YAML (default: ems_bringup's config/params.yaml)")
    sweep.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2|A..B", help="a grid key")
    sweep.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    sweep.add_argument("--scheduler", help="address of a running Dask scheduler (default: a local cluster)")
    sweep.add_argument("--workers", type=int, help="local cluster workers (default: one per core)")
    sweep.add_argument("--out", required=True)
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(func=_sweep)
    compare = sub.add_parser("compare", help="net load of several runs in one figure (e.g. oracle vs EMS)")
    compare.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR", help="run folders with timeseries.csv")
    compare.add_argument("--out", default="compare.png")
    compare.add_argument("--week-start", type=int, help="first hour of the week shown (default: mid-run)")
    compare.set_defaults(func=_compare)
    theory = sub.add_parser("theory", help="fit the study's performance bound to a diagonal sweep (theory.json, .png)")
    theory.add_argument("dir", help="an ems sweep --grid v=... output folder")
    theory.set_defaults(func=_theory)
    report = sub.add_parser("report", help="redraw report.png of a run folder")
    report.add_argument("dir")
    report.set_defaults(func=_report)
    train = sub.add_parser("train", help="fit the global forecaster on buildings 1-5 and evaluate on 11-17")
    train.add_argument("--leads", type=int, default=24)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--model", help="where to save it (default: the cache that `ems run` uses)")
    train.set_defaults(func=_train)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"ems: config error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
