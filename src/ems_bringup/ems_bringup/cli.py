"""The ``ems`` command: run the closed loop (graph or in-process) and train the forecaster."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import sys

from .config import ConfigError, load_config


class CliError(ValueError):
    """An argument the verb cannot use: printed as ``ems: <verb>: <what>: <why>``, exit code 2."""


def _output_dir(path) -> pathlib.Path:
    """``path`` if a folder can be there (it is one, or can be made); made after every check."""
    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise CliError(f"{path}: is not a folder")
    if not path.exists():
        _check_parent(path)
    return path


def _output_file(path) -> pathlib.Path:
    """``path`` if a file can be written there (no folder in the way, its parent can be made)."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise CliError(f"{path}: is a folder")
    _check_parent(path)
    return path


def _check_parent(path: pathlib.Path) -> None:
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise CliError(f"{parent}: is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CliError(f"{parent}: is not writable")


def _input_dir(path) -> pathlib.Path:
    path = pathlib.Path(path)
    if not path.exists():
        raise CliError(f"{path}: does not exist")
    if not path.is_dir():
        raise CliError(f"{path}: is not a folder")
    return path


def _read(path: pathlib.Path, read, columns: tuple[str, ...] = ()):
    """``read(path)`` of a file a verb needs (a table: with ``columns``); CliError naming it."""
    if not path.exists():
        raise CliError(f"{path}: does not exist")
    try:
        data = read(path)
    except (OSError, ValueError) as exc:  # a folder, unreadable, not UTF-8, not CSV or JSON
        raise CliError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    missing = [c for c in columns if c not in data]
    if missing:
        raise CliError(f"{path}: lacks column(s) {', '.join(missing)}")
    return data


def _run(args) -> int:
    _output_dir(args.out)
    if args.site:
        _input_dir(args.site)
        args.set = [*args.set, f"site={args.site}"]
    cfg = load_config(args.config, args.set)
    if args.extra_readers < 0:
        raise ConfigError(f"--extra-readers: expected 0 or more, got {args.extra_readers}")
    if args.mode == "graph":  # a bad namespace stops before anything is written
        from .graph import GraphError, namespace_args

        try:
            namespace_args(args.namespace)
        except GraphError as exc:
            raise ConfigError(str(exc)) from None
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from ems_forecaster.factory import prepare

    cfg["model_path"] = prepare(
        cfg, progress=not args.quiet
    )  # train (once, cached) before any node starts
    from .outputs import save_config, write_outputs

    save_config(out, cfg)
    if args.mode == "inproc":
        from .inproc import run_inproc

        res = run_inproc(cfg, progress=not args.quiet)
        result = write_outputs(
            out,
            cfg,
            res["timeseries"],
            res["metrics"],
            res["timings"],
            "inproc",
            res["forecasts"],
            res["points"],
        )
    else:
        from .graph import NODES, observation_readers

        nodes, extra = NODES, {"rate": args.rate}
        if args.live:
            nodes = (*NODES[:-1], ("ems_bringup", "live_view_node"), NODES[-1])
            extra.update(live_port=args.live, live_host=args.live_host)
        extra["expected_subscribers"] = observation_readers(nodes) + args.extra_readers
        result = _graph_run(cfg, out, args.quiet, nodes, extra, args.namespace)
    k = result["kpis"]
    print(
        json.dumps(
            {
                "score": k["score"],
                "cost": k["cost"],
                "carbon": k["carbon"],
                "grid": k["grid"],
                "mae": result["forecast"]["effective"].get("mae"),
                "wall_s": round(result["timings"]["wall_s"], 1),
                "out": str(out),
            }
        )
    )
    return 0


def _graph_run(
    cfg: dict,
    out: pathlib.Path,
    quiet: bool,
    nodes=None,
    node_params: dict | None = None,
    namespace: str = "/",
) -> dict:
    """Run the graph (default: the four nodes) and write the run's outputs from its bag(s).

    A community that dies mid-run is restarted from its bag (repaired first): it resumes at the
    last recorded hour with the recorded SOC, recording to bag_1, bag_2, ...; the run's timeseries
    is the killed parts' (rebuilt from their bags) followed by the last part's.
    """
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
    params = write_node_params(
        out,
        {**cfg, "bag_path": str(bags[0]), "timeseries_path": str(parts[0]), **(node_params or {})},
    )

    def resume_community(n: int):
        if nodes[-1][1] != "community_node" or not bags[-1].exists():
            return None
        repair_bag(bags[-1])
        bags.append(out / f"bag_{n + 1}")
        parts.append(out / f"timeseries_{n + 1}.csv")
        return [
            "-p",
            f"resume_bag:={bags[-2]}",
            "-p",
            f"bag_path:={bags[-1]}",
            "-p",
            f"timeseries_path:={parts[-1]}",
        ]

    timings = run_graph_processes(
        params,
        out / "logs",
        cfg["hours"],
        cfg["start_step"],
        not quiet,
        nodes=nodes,
        resume_owner=resume_community,
        namespace=namespace,
    )
    summaries = [read_run_bag(bag, cfg["start_step"]) for bag in bags]
    summary = summaries[-1]
    for s in summaries[:-1]:
        summary["forecasts"] = {**s["forecasts"], **summary["forecasts"]}
        summary["points"] = {**s["points"], **summary["points"]}
    counts = {}
    for s in summaries:
        for topic, n in s["counts"].items():
            counts[topic] = counts.get(topic, 0) + n
    timings.update(
        bag_messages=counts,
        solve_s=sum(s["solve_s"] for s in summaries),
        n_solves=sum(s["n_solves"] for s in summaries),
        bags=[b.name for b in bags],
    )
    end = cfg["start_step"] + cfg["hours"]
    if summary["metrics_step"] != end:
        print(
            f"ems: warning: the bag's newest metrics report is of hour {summary['metrics_step']}, "
            f"not {end}: forecast metrics in kpis.json are partial",
            file=sys.stderr,
        )
    ts = pd.read_csv(parts[-1])
    if len(bags) > 1:  # the killed parts, up to where the next part resumed
        killed = [timeseries_from_bag(bag) for bag in bags[:-1]]
        firsts = [int(pd.read_csv(p).step.min()) if p.exists() else None for p in parts[1:]]
        pieces = [k[k.step < first] for k, first in zip(killed, firsts)]
        ts = pd.concat([*pieces, ts], ignore_index=True)
        for p in parts[1:]:
            p.unlink(missing_ok=True)
    return write_outputs(
        out, cfg, ts, summary["metrics"], timings, "graph", summary["forecasts"], summary["points"]
    )


def _replay(args) -> int:
    """Replay a bag into live nodes: a forecaster (open loop) or an optimiser (re-plan)."""
    from ems_sim.bag import bag_custom_data, open_bag_folder

    from .replay import compare_forecasts, compare_plans, replay_config

    bag = open_bag_folder(args.bag)
    out = _output_dir(args.out)
    try:
        cfg = replay_config(args.config, bag_custom_data(bag), args.set, args.feed, bag)
    except ConfigError:
        raise
    except ValueError as exc:  # what the bag holds cannot be replayed (DatasetError)
        raise CliError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    from ems_forecaster.factory import prepare

    from .graph import write_node_params
    from .outputs import save_config

    cfg["model_path"] = prepare(cfg, progress=not args.quiet)
    save_config(out, cfg)
    if args.feed == "optimizer":
        nodes = (
            ("ems_forecaster", "forecaster_node"),
            ("ems_optimizer", "optimizer_node"),
            ("ems_metrics", "metrics_node"),
            ("ems_sim", "community_node"),
        )
        _graph_run(cfg, out, args.quiet, nodes, {"data_bag": str(bag), "replay_bag": str(bag)})
        comparison = compare_plans(bag, out)
    else:
        from .graph import run_graph_processes

        new_bag = out / "bag"
        if new_bag.exists():
            shutil.rmtree(new_bag)
        params = write_node_params(
            out,
            {
                **cfg,
                "bag": str(bag),
                "bag_path": str(new_bag),
                "rate": args.rate,
                "topics": "/ems/observation",
                "wait_for": "forecast",
                "expected_subscribers": 2,
            },
        )
        nodes = (
            ("ems_forecaster", "forecaster_node"),
            ("ems_metrics", "metrics_node"),
            ("ems_sim", "bag_player"),
        )
        run_graph_processes(
            params, out / "logs", cfg["hours"], cfg["start_step"], not args.quiet, nodes=nodes
        )
        comparison = compare_forecasts(bag, new_bag)
    (out / "replay.json").write_text(json.dumps(comparison, indent=1))
    print(json.dumps(comparison["summary"]))
    return 0


def _report(args) -> int:
    """Redraw a run's figures from its files (timeseries.csv, kpis.json, bag)
    or from a bag alone.
    """
    import pandas as pd

    from ems_sim.bag import NotABagFolder, open_bag_folder

    from .report import plot_figures

    out = pathlib.Path(args.dir)
    neither = f"{out}: holds neither a run (timeseries.csv, kpis.json) nor a bag"
    if not out.exists():
        raise CliError(f"{neither} (it does not exist)")
    _input_dir(out)
    figures = _output_dir(args.out) if args.out else None
    try:
        fan_hours = [int(h) for h in args.hours.split(",")] if args.hours else None
    except ValueError:
        raise CliError(f"--hours: expected comma-separated hours, got {args.hours!r}") from None
    try:
        bag = open_bag_folder(out)
    except NotABagFolder:  # a run folder: its bag, if any, inside
        bag = out / "bag"
    has_bag = bag.is_dir()
    if has_bag and bag != out:
        open_bag_folder(bag)
    if (out / "timeseries.csv").exists() and (out / "kpis.json").exists():
        ts = _read(out / "timeseries.csv", pd.read_csv, ("step",))
        result = _read(
            out / "kpis.json", lambda p: json.loads(p.read_text()), ("kpis", "forecast")
        )
    elif has_bag:  # the bag alone
        from .offline import metrics_from_bag, timeseries_from_bag
        from .outputs import KPI_KEYS, forecast_summary

        try:
            data = _site_data(args)
            final = metrics_from_bag(bag, data)["final"]
            ts, result = (
                timeseries_from_bag(bag, data),
                {"kpis": {k: final[k] for k in KPI_KEYS}, "forecast": forecast_summary(final)},
            )
        except ValueError as exc:  # the bag lacks what the figures need
            raise CliError(str(exc)) from None
    else:
        raise CliError(neither)
    forecasts = points = None
    if has_bag:
        from .bag_summary import read_run_bag

        summary = read_run_bag(bag, int(ts["step"].min()), fan_hours)
        forecasts, points = summary["forecasts"], summary["points"]
    figures = figures or (out if out != bag else out.parent)
    figures.mkdir(parents=True, exist_ok=True)
    plot_figures(figures, ts, result, forecasts, points, fan_hours)
    print(figures / "report.png")
    return 0


def _site_data(args):
    """``--site``: the site's CommunityData (its windows, export price, local time), else None."""
    if not getattr(args, "site", None):
        return None
    from ems_site.source import community_data

    return community_data(args.site)


def _metrics(args) -> int:
    """Recompute every metric and KPI from a bag alone: metrics.json, daily.csv, daily.png."""
    from ems_sim.bag import open_bag_folder

    from .offline import metrics_from_bag, plot_daily

    bag = open_bag_folder(args.bag)
    out = _output_dir(args.out if args.out else bag.parent / "offline")
    try:
        res = metrics_from_bag(bag, _site_data(args))
    except ValueError as exc:  # the bag lacks what the metrics need
        raise CliError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    keys = sorted(set(res["final"]) | set(res["online"]))
    differ = [
        k
        for k in keys
        if k not in res["online"]
        or k not in res["final"]
        or abs(res["final"][k] - res["online"][k]) > 1e-9 * max(1.0, abs(res["online"][k]))
    ]
    (out / "metrics.json").write_text(
        json.dumps(
            {
                "offline": res["final"],
                "online": res["online"],
                "online_step": res["online_step"],
                "differ_from_online": differ,
            },
            indent=1,
        )
    )
    res["daily"].to_csv(out / "daily.csv", index=False)
    plot_daily(res["daily"], out / "daily.png")
    f = res["final"]
    print(
        json.dumps(
            {
                k: f.get(k)
                for k in ("score", "cost", "carbon", "grid", "mae", "mac_v", "es")
                if k in f
            }
            | {"days": len(res["daily"]), "differ_from_online": differ, "out": str(out)}
        )
    )
    return 0


def _repair(args) -> int:
    from ems_sim.bag import repair_bag

    print(json.dumps(repair_bag(args.bag)))
    return 0


def _sweep(args) -> int:
    from .config import split_setting
    from .sweep import parse_grid, run_sweep

    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers: must be >= 1, got {args.workers}")
    _output_dir(args.out)
    sets = dict(split_setting(item) for item in args.set)
    try:
        table = run_sweep(
            args.config,
            sets,
            parse_grid(args.grid),
            args.out,
            args.scheduler,
            args.workers,
            progress=not args.quiet,
        )
    except RuntimeError as exc:
        print(f"ems sweep: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"cells": len(table), "out": args.out}))
    return 0


def _tune(args) -> int:
    from .config import split_setting
    from .tune import Search, read_space, trial_id

    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers: must be >= 1, got {args.workers}")
    finals = [p.strip() for p in (args.final_phases or "").split(",") if p.strip()]
    bad = [p for p in finals if p not in ("1", "2", "3")]
    if bad:
        raise CliError(f"--final-phases: {bad[0]!r} is not a phase (1, 2 or 3)")
    _output_dir(args.out)
    sets = dict(split_setting(item) for item in args.set)
    search = Search(read_space(args.space), args.out, args.config, sets, args.phase, args.passes)
    try:
        chosen = search.run(args.scheduler, args.workers, progress=not args.quiet)
        result = {"chosen": chosen, "score": search.score(trial_id(chosen)), "out": args.out}
        if finals:
            result.update(search.final(chosen, finals, args.scheduler, args.workers))
    except RuntimeError as exc:
        print(f"ems tune: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result, default=str))
    return 0


def _compare(args) -> int:
    import pandas as pd

    from .report import plot_net_load_comparison

    _output_file(args.out)
    runs = {}
    for item in args.runs:
        label, sep, folder = item.partition("=")
        folder = pathlib.Path(folder if sep else label)
        path = folder / "timeseries.csv"
        if folder.exists() and not folder.is_dir():
            raise CliError(f"{folder}: is not a folder")
        if not path.exists():
            raise CliError(f"runs: {path} does not exist")
        runs[label] = _read(
            path, pd.read_csv, ("step", "net_consumption_kwh", "net_consumption_no_battery_kwh")
        )
    plot_net_load_comparison(args.out, runs, args.week_start)
    print(args.out)
    return 0


def _theory(args) -> int:
    import pandas as pd

    from .theory import write_theory

    folder = _input_dir(args.dir)
    _read(folder / "results.csv", pd.read_csv, ("v", "study_score"))
    try:
        fits = write_theory(folder)
    except ValueError as exc:  # a table the bound cannot be fitted to
        raise CliError(str(exc)) from None
    print(
        json.dumps(
            {
                name: {k: round(v, 6) for k, v in fit.items() if k not in ("v", "score")}
                for name, fit in fits.items()
            },
            indent=2,
        )
    )
    return 0


def _train(args) -> int:
    from ems_forecaster import store
    from ems_forecaster.training import evaluate, train_from_phase

    if args.leads is not None and args.leads < 1:
        raise CliError("--leads: must be >= 1")
    if args.trees is not None and args.trees < 1:
        print("ems train: --trees: must be >= 1", file=sys.stderr)
        return 2
    if args.trees is not None and not args.model and not args.site:
        print(
            "ems train: --trees needs --model (the cache holds the default settings only)",
            file=sys.stderr,
        )
        return 2
    options = {} if args.trees is None else {"n_estimators": args.trees}
    if args.site:
        return _train_site(args, options)
    args.leads = 24 if args.leads is None else args.leads
    path = _output_file(store.model_path(args.leads, args.seed, args.model))
    path.parent.mkdir(parents=True, exist_ok=True)
    model = train_from_phase(
        store.TRAINING_PHASE,
        store.TRAINING_BUILDINGS,
        n_leads=args.leads,
        seed=args.seed,
        path=path,
        progress=True,
        **options,
    )
    report = evaluate(model, phase="3")
    print(json.dumps({"model": str(path), "phase3": report}, default=float))
    return 0


def _train_site(args, options) -> int:
    from ems_forecaster import store
    from ems_forecaster.training import train_on_site
    from ems_site.loader import load_site

    data = load_site(_input_dir(args.site))
    leads = args.leads if args.leads is not None else 24 * data.steps_per_hour
    if args.model:
        path = _output_file(args.model)
    else:
        path = store.site_model_path(data, leads, args.seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        _, report = train_on_site(data, leads, args.seed, path, True, **options)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps({"model": str(path), "leads": leads, **report}, default=float))
    return 0


def _config(args) -> int:
    """Print the standard keys (type, default, unit, range, meaning), or a run's config."""
    from ems_core import settings

    if args.config or args.set:
        print(json.dumps(load_config(args.config, args.set), indent=1))
    else:
        print(settings.table())
    return 0


# verb -> (module whose main(argv) takes the rest of the command line, help)
DELEGATED = {
    "gateway": (
        "ems_gateway.commission",
        "commission a device: scan its SunSpec models, read it, test-write a setpoint",
    ),
    "retrain": (
        "ems_forecaster.retrain",
        "retrain the site's forecaster from the gateway's bags; swap it in if it validates",
    ),
}


def main(argv=None) -> int:
    """The ``ems`` command: parse the verb and its arguments, run it, and return the exit code."""
    import importlib

    from ems_core import settings

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] and argv[0] in DELEGATED:
        return importlib.import_module(DELEGATED[argv[0]][0]).main(argv[1:])

    parser = argparse.ArgumentParser(prog="ems", description=__doc__)
    sub = parser.add_subparsers(dest="verb", required=True)
    run = sub.add_parser(
        "run",
        help="run the closed loop and write bag, kpis.json, timeseries.csv, report.png",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="keys for --set (and the params YAML):\n"
        + "\n".join(
            f"  {name:22} {spec.kind.__name__:5} {spec.default!s:22.22} {spec.describe()}"
            for name, spec in settings.SPECS.items()
        ),
    )
    run.add_argument("--config", help="params YAML (default: ems_bringup's config/params.yaml)")
    run.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    run.add_argument("--mode", choices=("graph", "inproc"), default="graph")
    run.add_argument("--site", help="a site folder (docs/site-format.md); same as --set site=")
    run.add_argument("--out", required=True)
    run.add_argument("--quiet", action="store_true", help="no progress bars")
    run.add_argument(
        "--live",
        type=int,
        metavar="PORT",
        help="graph mode: serve the topics to Foxglove on ws://HOST:PORT",
    )
    run.add_argument(
        "--live-host", default="127.0.0.1", help="address the live view listens on (0.0.0.0: all)"
    )
    run.add_argument(
        "--rate",
        type=float,
        default=0.0,
        help="graph mode: at most this many simulated hours per second",
    )
    run.add_argument(
        "--namespace",
        default="/",
        help="graph mode: the ROS namespace of the run's nodes and topics "
        "(e.g. /site_a; sites share a DDS domain apart)",
    )
    run.add_argument(
        "--extra-readers",
        type=int,
        default=0,
        metavar="N",
        help="graph mode: observation readers of your own (a probe, a recorder) that the first "
        "hour waits for, beside the run's nodes",
    )
    run.set_defaults(func=_run)
    sweep = sub.add_parser(
        "sweep", help="run the cross product of --grid values (in-process cells on Dask)"
    )
    sweep.add_argument("--config", help="params YAML (default: ems_bringup's config/params.yaml)")
    sweep.add_argument(
        "--grid", action="append", default=[], metavar="KEY=V1,V2|A..B", help="a grid key"
    )
    sweep.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    sweep.add_argument(
        "--scheduler", help="address of a running Dask scheduler (default: a local cluster)"
    )
    sweep.add_argument("--workers", type=int, help="local cluster workers (default: one per core)")
    sweep.add_argument("--out", required=True)
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(func=_sweep)
    tune = sub.add_parser(
        "tune",
        help="choose settings on phase 1 or 2 (coordinate search, trials on Dask); "
        "phase 3 only once, after",
    )
    tune.add_argument("space", help="YAML: config key -> candidate values, searched in order")
    tune.add_argument("--phase", default="2", help="validation phase the search runs on (1, 2)")
    tune.add_argument("--config", help="params YAML (default: ems_bringup's config/params.yaml)")
    tune.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    tune.add_argument("--passes", type=int, default=2, help="coordinate passes at most")
    tune.add_argument(
        "--final-phases",
        metavar="P,Q",
        help="after the search, run the chosen settings once on these phases (e.g. 1,3)",
    )
    tune.add_argument(
        "--scheduler", help="address of a running Dask scheduler (default: a local cluster)"
    )
    tune.add_argument("--workers", type=int, help="local cluster workers (default: one per core)")
    tune.add_argument("--out", required=True)
    tune.add_argument("--quiet", action="store_true", help="no progress bars")
    tune.set_defaults(func=_tune)
    compare = sub.add_parser(
        "compare", help="net load of several runs in one figure (e.g. oracle vs EMS)"
    )
    compare.add_argument(
        "runs", nargs="+", metavar="LABEL=RUN_DIR", help="run folders with timeseries.csv"
    )
    compare.add_argument("--out", default="compare.png")
    compare.add_argument(
        "--week-start", type=int, help="first hour of the week shown (default: mid-run)"
    )
    compare.set_defaults(func=_compare)
    theory = sub.add_parser(
        "theory", help="fit the study's performance bound to a diagonal sweep (theory.json, .png)"
    )
    theory.add_argument("dir", help="an ems sweep --grid v=... output folder")
    theory.set_defaults(func=_theory)
    report = sub.add_parser(
        "report", help="draw a run's figures from its folder or from a bag alone"
    )
    report.add_argument("dir", help="a run folder, or a bag folder")
    report.add_argument(
        "--hours", help="comma-separated forecast origins for the fan chart (default: every 12 h)"
    )
    report.add_argument("--out", help="folder for the figures (default: the run folder)")
    report.add_argument(
        "--site", help="a bag alone: the site it ran on (local time, export price, windows)"
    )
    report.set_defaults(func=_report)
    metrics = sub.add_parser(
        "metrics", help="recompute every metric and KPI offline from a bag (with a daily table)"
    )
    metrics.add_argument("bag")
    metrics.add_argument(
        "--out", help="folder for metrics.json, daily.csv, daily.png (default: beside the bag)"
    )
    metrics.add_argument(
        "--site", help="the site the bag ran on (its KPI windows and export price)"
    )
    metrics.set_defaults(func=_metrics)
    replay = sub.add_parser(
        "replay",
        help="replay a bag into live nodes: a forecaster (open loop) or an optimiser (re-plan)",
    )
    replay.add_argument("bag")
    replay.add_argument(
        "--feed",
        choices=("forecaster", "optimizer"),
        required=True,
        help="forecaster: recorded observations into a new forecaster; optimizer: the recorded "
        "hours and forecasts into an optimiser (closed loop on the recorded data)",
    )
    replay.add_argument(
        "--config", help="params YAML (default: ems_bringup's; the bag's run settings override it)"
    )
    replay.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    replay.add_argument(
        "--rate",
        type=float,
        default=0.0,
        help="at most this many simulated hours per second (0: full speed)",
    )
    replay.add_argument("--out", required=True)
    replay.add_argument("--quiet", action="store_true", help="no progress bars")
    replay.set_defaults(func=_replay)
    repair = sub.add_parser("repair", help="rewrite a bag whose writer died into a complete one")
    repair.add_argument("bag")
    repair.set_defaults(func=_repair)
    config = sub.add_parser(
        "config",
        help="print the standard keys (type, default, range, meaning), "
        "or with --config/--set the checked config of a run",
    )
    config.add_argument("--config", help="params YAML to check")
    config.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    config.set_defaults(func=_config)
    train = sub.add_parser(
        "train",
        help="fit the global forecaster on buildings 1-5 (evaluated on 11-17), or a site's own",
    )
    train.add_argument(
        "--leads", type=int, help="forecast leads in steps (default: 24 h of the data's steps)"
    )
    train.add_argument(
        "--site", help="train on this site's own history (time-ordered split) instead"
    )
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--model", help="where to save it (default: the cache that `ems run` uses)")
    train.add_argument(
        "--trees", type=int, help="LightGBM trees per lead (default: 600; with --site 100)"
    )
    train.set_defaults(func=_train)
    _site_parser(sub)
    args = parser.parse_args(argv)
    from ems_sim.bag import BagError
    from ems_site.data import SiteError

    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"ems: config error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except (CliError, BagError, SiteError) as exc:
        print(f"ems: {args.verb}: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a path no check foresaw: still one line, no traceback
        why = _one_line(exc.strerror or exc)
        print(f"ems: {args.verb}: {exc.filename or '-'}: {why}", file=sys.stderr)
        return 2


def _site_parser(sub) -> None:
    # verbs with their own command line (DELEGATED), listed here for `ems -h`
    sub.add_parser("gateway", help=DELEGATED["gateway"][1])
    sub.add_parser("retrain", help=DELEGATED["retrain"][1])
    site = sub.add_parser("site", help="site folders: import a CityLearn dataset, check a site")
    verbs = site.add_subparsers(dest="site_verb", required=True)
    imp = verbs.add_parser(
        "import-citylearn", help="write a site folder from a CityLearn dataset folder"
    )
    imp.add_argument("dir", help="a CityLearn dataset folder (schema.json and its CSVs)")
    imp.add_argument("--out", required=True, help="the site folder to write (new or empty)")
    imp.add_argument("--name", help="the site's name (default: the dataset folder's)")
    imp.add_argument("--buildings", help="comma-separated building ids (default: all included)")
    imp.add_argument(
        "--start", help="the first row's start, ISO 8601 (default: inferred from the calendar)"
    )
    imp.add_argument("--time-zone", default="UTC", help="IANA zone of the files' clock")
    imp.add_argument(
        "--days",
        metavar="FIRST,N",
        help="only N days from day FIRST (0: the first), e.g. 0,28 for four weeks",
    )
    imp.add_argument(
        "--step-minutes",
        type=int,
        default=60,
        help="write the site at this finer step (hourly energy split evenly, weather "
        "interpolated)",
    )
    imp.add_argument(
        "--price-per-kwh", type=float, help="flat import price where there is no pricing file"
    )
    imp.add_argument(
        "--carbon-kg-per-kwh", type=float, help="flat carbon intensity where there is no file"
    )
    imp.set_defaults(func=_site_import)
    chk = verbs.add_parser("check", help="validate a site and print its summary")
    chk.add_argument("dir", help="a site folder")
    chk.add_argument("--json", action="store_true", help="the summary as JSON")
    chk.set_defaults(func=_site_check)


def _site_import(args) -> int:
    from ems_site.citylearn import read_dataset, write_site
    from ems_site.source import building_list

    folder = _input_dir(args.dir)
    out = _output_dir(args.out)
    if out.exists() and any(out.iterdir()):
        raise CliError(f"{out}: exists and is not empty")
    site = read_dataset(
        folder,
        name=args.name,
        buildings=building_list(args.buildings),
        start=args.start,
        time_zone=args.time_zone,
        price_per_kwh=args.price_per_kwh,
        carbon_kg_per_kwh=args.carbon_kg_per_kwh,
    )
    if args.days:
        first, _, n = args.days.partition(",")
        try:
            site = site.days(int(first), int(n))
        except ValueError:
            raise CliError(f"--days: {args.days!r}: expected FIRST,N (whole days)") from None
    site = site.at_step(args.step_minutes)
    site.assemble()  # the site loads before anything is written
    write_site(site, out)
    print(
        f"ems: site: wrote {out} ({len(site.spec.buildings)} buildings); check it with "
        f"`ems site check {out}`"
    )
    return 0


def _site_check(args) -> int:
    import dataclasses

    from ems_site.check import check

    summary = check(_input_dir(args.dir))
    if args.json:
        print(json.dumps(dataclasses.asdict(summary), indent=1))
    else:
        print("\n".join(summary.lines()))
    return 0


def _one_line(exc) -> str:
    """An error message on one line (a YAML parser's runs over several)."""
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())
