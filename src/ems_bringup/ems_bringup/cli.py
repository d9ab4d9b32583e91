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
        result = write_outputs(out, cfg, res["timeseries"], res["metrics"], res["timings"], "inproc", res["forecasts"],
                               res["points"])
    else:
        from .graph import NODES

        nodes, extra = NODES, {"rate": args.rate}
        if args.live:
            nodes = (*NODES[:-1], ("ems_bringup", "live_view_node"), NODES[-1])
            extra.update(live_port=args.live, live_host=args.live_host)
        result = _graph_run(cfg, out, args.quiet, nodes, extra)
    k = result["kpis"]
    print(json.dumps({"score": k["score"], "cost": k["cost"], "carbon": k["carbon"], "grid": k["grid"],
                      "mae": result["forecast"]["effective"].get("mae"),
                      "wall_s": round(result["timings"]["wall_s"], 1), "out": str(out)}))
    return 0


def _graph_run(cfg: dict, out: pathlib.Path, quiet: bool, nodes=None, node_params: dict | None = None) -> dict:
    """Run the graph (default: the four nodes) and write the run's outputs from its bag(s).

    A community that dies mid-run is restarted from its bag (repaired first): it resumes at the
    last recorded hour with the recorded SOC, recording to bag_1, bag_2, ...; the run's timeseries
    is the killed parts' (rebuilt from their bags) followed by the last part's."""
    import pandas as pd

    from ems_sim.bag import repair_bag

    from .bag_summary import read_run_bag
    from .graph import NODES, run_graph_processes, write_node_params
    from .offline import timeseries_from_bag
    from .outputs import write_outputs

    nodes = nodes or NODES
    for old in [out / "bag", *out.glob("bag_[0-9]*")]:
        if old.exists():
            shutil.rmtree(old)
    bags, parts = [out / "bag"], [out / "timeseries.csv"]
    params = write_node_params(out, {**cfg, "bag_path": str(bags[0]), "timeseries_path": str(parts[0]),
                                     **(node_params or {})})

    def resume_community(n: int):
        if nodes[-1][1] != "community_node" or not bags[-1].exists():
            return None
        repair_bag(bags[-1])
        bags.append(out / f"bag_{n + 1}")
        parts.append(out / f"timeseries_{n + 1}.csv")
        return ["-p", f"resume_bag:={bags[-2]}", "-p", f"bag_path:={bags[-1]}", "-p", f"timeseries_path:={parts[-1]}"]

    timings = run_graph_processes(params, out / "logs", cfg["hours"], cfg["start_step"], not quiet, nodes=nodes,
                                  resume_owner=resume_community)
    summaries = [read_run_bag(bag, cfg["start_step"]) for bag in bags]
    summary = summaries[-1]
    for s in summaries[:-1]:
        summary["forecasts"] = {**s["forecasts"], **summary["forecasts"]}
        summary["points"] = {**s["points"], **summary["points"]}
    counts = {}
    for s in summaries:
        for topic, n in s["counts"].items():
            counts[topic] = counts.get(topic, 0) + n
    timings.update(bag_messages=counts, solve_s=sum(s["solve_s"] for s in summaries),
                   n_solves=sum(s["n_solves"] for s in summaries), bags=[b.name for b in bags])
    end = cfg["start_step"] + cfg["hours"]
    if summary["metrics_step"] != end:
        print(f"ems: warning: the bag's newest metrics report is of hour {summary['metrics_step']}, "
              f"not {end}: forecast metrics in kpis.json are partial", file=sys.stderr)
    ts = pd.read_csv(parts[-1])
    if len(bags) > 1:  # the killed parts, up to where the next part resumed
        killed = [timeseries_from_bag(bag) for bag in bags[:-1]]
        firsts = [int(pd.read_csv(p).step.min()) if p.exists() else None for p in parts[1:]]
        pieces = [k[k.step < first] for k, first in zip(killed, firsts)]
        ts = pd.concat([*pieces, ts], ignore_index=True)
        for p in parts[1:]:
            p.unlink(missing_ok=True)
    return write_outputs(out, cfg, ts, summary["metrics"], timings, "graph", summary["forecasts"], summary["points"])


def _replay(args) -> int:
    """Replay a bag into live nodes: a forecaster (open loop) or an optimiser (re-plan)."""
    from ems_sim.bag import bag_custom_data

    from .replay import compare_forecasts, compare_plans, replay_config

    bag = pathlib.Path(args.bag)
    if not (bag / "metadata.yaml").exists() and not list(bag.glob("*.mcap")):
        raise ConfigError(f"bag: {bag} is not a bag folder")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = replay_config(args.config, bag_custom_data(bag), args.set, args.feed, bag)
    from ems_forecaster.factory import prepare

    from .graph import write_node_params
    from .outputs import save_config

    cfg["model_path"] = prepare(cfg, progress=not args.quiet)
    save_config(out, cfg)
    if args.feed == "optimizer":
        nodes = (("ems_forecaster", "forecaster_node"), ("ems_optimizer", "optimizer_node"),
                 ("ems_metrics", "metrics_node"), ("ems_sim", "community_node"))
        _graph_run(cfg, out, args.quiet, nodes, {"data_bag": str(bag), "replay_bag": str(bag)})
        comparison = compare_plans(bag, out)
    else:
        from .graph import run_graph_processes

        new_bag = out / "bag"
        if new_bag.exists():
            shutil.rmtree(new_bag)
        params = write_node_params(out, {**cfg, "bag": str(bag), "bag_path": str(new_bag), "rate": args.rate,
                                         "topics": "/ems/observation", "wait_for": "forecast",
                                         "expected_subscribers": 2})
        nodes = (("ems_forecaster", "forecaster_node"), ("ems_metrics", "metrics_node"), ("ems_sim", "bag_player"))
        run_graph_processes(params, out / "logs", cfg["hours"], cfg["start_step"], not args.quiet, nodes=nodes)
        comparison = compare_forecasts(bag, new_bag)
    (out / "replay.json").write_text(json.dumps(comparison, indent=1))
    print(json.dumps(comparison["summary"]))
    return 0


def _report(args) -> int:
    """Redraw a run's figures from its files (timeseries.csv, kpis.json, bag) or from a bag alone."""
    import pandas as pd

    from .report import plot_figures

    out = pathlib.Path(args.dir)
    bag = out if (out / "metadata.yaml").exists() or list(out.glob("*.mcap")) else out / "bag"
    has_bag = bag.is_dir()
    fan_hours = [int(h) for h in args.hours.split(",")] if args.hours else None
    if (out / "timeseries.csv").exists() and (out / "kpis.json").exists():
        ts, result = pd.read_csv(out / "timeseries.csv"), json.loads((out / "kpis.json").read_text())
    elif has_bag:  # the bag alone
        from .offline import metrics_from_bag, timeseries_from_bag
        from .outputs import KPI_KEYS, forecast_summary

        final = metrics_from_bag(bag)["final"]
        ts, result = timeseries_from_bag(bag), {"kpis": {k: final[k] for k in KPI_KEYS},
                                                "forecast": forecast_summary(final)}
    else:
        raise ConfigError(f"dir: {out} holds neither a run (timeseries.csv, kpis.json) nor a bag")
    forecasts = points = None
    if has_bag:
        from .bag_summary import read_run_bag

        summary = read_run_bag(bag, int(ts["step"].min()), fan_hours)
        forecasts, points = summary["forecasts"], summary["points"]
    figures = pathlib.Path(args.out) if args.out else (out if out != bag else out.parent)
    figures.mkdir(parents=True, exist_ok=True)
    plot_figures(figures, ts, result, forecasts, points, fan_hours)
    print(figures / "report.png")
    return 0


def _metrics(args) -> int:
    """Recompute every metric and KPI from a bag alone: metrics.json, daily.csv, daily.png."""
    from .offline import metrics_from_bag, plot_daily

    res = metrics_from_bag(args.bag)
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.bag).parent / "offline"
    out.mkdir(parents=True, exist_ok=True)
    keys = sorted(set(res["final"]) | set(res["online"]))
    differ = [k for k in keys if k not in res["online"] or k not in res["final"]
              or abs(res["final"][k] - res["online"][k]) > 1e-9 * max(1.0, abs(res["online"][k]))]
    (out / "metrics.json").write_text(json.dumps(
        {"offline": res["final"], "online": res["online"], "online_step": res["online_step"],
         "differ_from_online": differ}, indent=1))
    res["daily"].to_csv(out / "daily.csv", index=False)
    plot_daily(res["daily"], out / "daily.png")
    f = res["final"]
    print(json.dumps({k: f.get(k) for k in ("score", "cost", "carbon", "grid", "mae", "mac_v", "es")
                      if k in f} | {"days": len(res["daily"]), "differ_from_online": differ, "out": str(out)}))
    return 0


def _repair(args) -> int:
    from ems_sim.bag import repair_bag

    print(json.dumps(repair_bag(args.bag)))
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

    if args.trees is not None and args.trees < 1:
        print("ems train: --trees: must be >= 1", file=sys.stderr)
        return 2
    if args.trees is not None and not args.model:
        print("ems train: --trees needs --model (the cache holds the default settings only)", file=sys.stderr)
        return 2
    path = pathlib.Path(args.model) if args.model else default_model_path(args.leads, args.seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    options = {} if args.trees is None else {"n_estimators": args.trees}
    model = train_from_phase("1", n_leads=args.leads, seed=args.seed, path=path, progress=True, **options)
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
    run.add_argument("--live", type=int, metavar="PORT", help="graph mode: serve the topics to Foxglove on ws://HOST:PORT")
    run.add_argument("--live-host", default="127.0.0.1", help="address the live view listens on (0.0.0.0: all)")
    run.add_argument("--rate", type=float, default=0.0, help="graph mode: at most this many simulated hours per second")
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
    report = sub.add_parser("report", help="draw a run's figures from its folder or from a bag alone")
    report.add_argument("dir", help="a run folder, or a bag folder")
    report.add_argument("--hours", help="comma-separated forecast origins for the fan chart (default: every 12 h)")
    report.add_argument("--out", help="folder for the figures (default: the run folder)")
    report.set_defaults(func=_report)
    metrics = sub.add_parser("metrics", help="recompute every metric and KPI offline from a bag (with a daily table)")
    metrics.add_argument("bag")
    metrics.add_argument("--out", help="folder for metrics.json, daily.csv, daily.png (default: beside the bag)")
    metrics.set_defaults(func=_metrics)
    replay = sub.add_parser("replay", help="replay a bag into live nodes: a forecaster (open loop) or an optimiser (re-plan)")
    replay.add_argument("bag")
    replay.add_argument("--feed", choices=("forecaster", "optimizer"), required=True,
                        help="forecaster: recorded observations into a new forecaster; optimizer: the recorded "
                             "hours and forecasts into an optimiser (closed loop on the recorded data)")
    replay.add_argument("--config", help="params YAML (default: ems_bringup's; the bag's run settings override it)")
    replay.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    replay.add_argument("--rate", type=float, default=0.0, help="at most this many simulated hours per second (0: full speed)")
    replay.add_argument("--out", required=True)
    replay.add_argument("--quiet", action="store_true", help="no progress bars")
    replay.set_defaults(func=_replay)
    repair = sub.add_parser("repair", help="rewrite a bag whose writer died into a complete one")
    repair.add_argument("bag")
    repair.set_defaults(func=_repair)
    train = sub.add_parser("train", help="fit the global forecaster on buildings 1-5 and evaluate on 11-17")
    train.add_argument("--leads", type=int, default=24)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--model", help="where to save it (default: the cache that `ems run` uses)")
    train.add_argument("--trees", type=int, help="LightGBM trees per lead (default: the model's, 600)")
    train.set_defaults(func=_train)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"ems: config error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
