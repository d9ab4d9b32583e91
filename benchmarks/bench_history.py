"""How the closed-loop score grows with days of site history (global, site and blended models).

    source scripts/env.sh
    EMS_MODEL_DIR=.venv/ems-models python benchmarks/bench_history.py            # ~30 min
    python benchmarks/bench_history.py --days 0 30 --test-days 7 --trees 20       # a quick look

The site is one the global forecaster never saw: CityLearn 2020 climate zone 1, buildings 1-4,
hourly, a flat 0.25 per kWh. The test window is the last ``--test-days`` days of the year; the
site's history is the N days right before it (at most the days that exist before the window: the
dataset has one year, so "365" is the true count, e.g. 337). For each N:

* global: the global model (trained on CityLearn 2022 phase 1) alone;
* site: a model trained on those N days only (``train_on_site``, ``--trees`` trees per lead);
* blend: ``ems_forecaster.blend.BlendedModel``, weight N / (N + half_days).

History shorter than a week and the horizon cannot train a site model (``train_on_site`` refuses),
so at 7 days the site and the blended rows are the global model's (the blend's weight with no
site model is 0): marked "too short". With N > 0 the forecaster is fed the N days of history
before the window starts, as a deployed EMS that recorded them would be (its input week and its
online residual corrections); N = 0 starts cold, the first week padded. The floor is the
perfect forecast (oracle) on the same window; "same time yesterday" is the no-model baseline.
The score is relative to no battery (1.0). Writes config.json, results.json and history.png to
--out.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np

DATASET = "citylearn_challenge_2020_climate_zone_1"
BUILDINGS = ("1", "2", "3", "4")
PRICE_PER_KWH = 0.25

# The packages from src/ (this tree), ahead of the colcon install, as the tests import them.
ROOT = pathlib.Path(__file__).resolve().parents[1]
for _pkg in sorted((ROOT / "src").iterdir()):
    if (_pkg / _pkg.name / "__init__.py").exists():
        sys.path.insert(0, str(_pkg))


def dataset_folder() -> pathlib.Path:
    import importlib.resources

    return pathlib.Path(str(importlib.resources.files("citylearn") / "data" / DATASET))


class SameTimeYesterday:
    """The no-model baseline: lead h forecasts the net load of the same time a day before the
    target that is already published at the origin (reads only rows before the origin)."""

    def __init__(self, net_load):
        self.net = np.asarray(net_load, dtype=float)  # [T, B]

    def observe(self, step, load_b, solar_b, exog_row) -> None:
        pass

    def forecast(self, origin: int, n_leads: int) -> np.ndarray:
        h = np.arange(1, n_leads + 1)
        rows = origin + h - 1 - 24 * np.ceil(h / 24).astype(int)
        assert rows.max() < origin
        return self.net[rows].T.copy()


@contextlib.contextmanager
def serving(forecaster, cfg, data, feed_steps):
    """Run the closed loop with ``forecaster`` in its forecast service; feed it the history rows
    ``feed_steps`` (the steps before the window) first."""
    from ems_bringup import inproc
    from ems_forecaster.service import ForecastService

    for step in feed_steps:
        forecaster.observe(
            int(step),
            data.non_shiftable_load_kwh[step],
            data.solar_generation_kwh[step],
            data.exogenous[step],
        )

    def make(params, progress=True):
        return ForecastService(
            forecaster,
            int(params["v_f"]),
            int(params["horizon"]),
            int(params["start_step"]) + 1,
            "bench_history",
            revision_blend=float(params["revision_blend"]),
        )

    original = inproc.make_forecast_service
    inproc.make_forecast_service = make
    try:
        yield
    finally:
        inproc.make_forecast_service = original


def closed_loop(cfg, data, forecaster=None, feed_steps=()) -> dict:
    """One closed-loop run of the window: score, KPIs, forecast MAE, wall time."""
    from ems_bringup.inproc import run_inproc

    t0 = time.perf_counter()
    if forecaster is None:  # cfg's own forecast (the oracle)
        result = run_inproc(cfg, progress=False)
    else:
        with serving(forecaster, cfg, data, feed_steps):
            result = run_inproc(cfg, progress=False)
    metrics = result["metrics"]
    return {
        "score": float(metrics["score"]),
        "kpis": {k: _num(v) for k, v in metrics.items() if _num(v) is not None},
        "mae": _num(metrics.get("mae")),
        "wall_s": time.perf_counter() - t0,
    }


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.4f}"


def _num(value):
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if np.isfinite(value) else None


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--days", type=int, nargs="+", default=[0, 7, 30, 90, 365])
    parser.add_argument("--test-days", type=int, default=28, help="the window at the year's end")
    parser.add_argument("--trees", type=int, default=100, help="trees per lead of a site model")
    parser.add_argument("--half-days", type=float, default=None, help="default: blend.HALF_DAYS")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model-path", default="", help="the global model; default: cached")
    parser.add_argument("--set", action="append", default=[], help="config key=value")
    parser.add_argument("--out", default="docs/figures/history")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()
    progress = not args.quiet
    t_start = time.perf_counter()

    from tqdm import tqdm

    from ems_bringup.config import load_config, split_setting
    from ems_forecaster import blend, store
    from ems_forecaster.online import OnlineForecaster
    from ems_forecaster.training import train_on_site
    from ems_site.citylearn import read_dataset, write_site

    half_days = blend.HALF_DAYS if args.half_days is None else args.half_days
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    site = read_dataset(dataset_folder(), buildings=BUILDINGS, price_per_kwh=PRICE_PER_KWH)
    data = site.assemble()
    steps_per_day = 24 * data.steps_per_hour
    n_days = data.n_steps // steps_per_day
    test_first_day = n_days - args.test_days
    test_start = test_first_day * steps_per_day
    history = {n: min(n, test_first_day) for n in args.days}  # requested -> true days

    workdir = tempfile.TemporaryDirectory(prefix="bench_history_")
    folder = write_site(site, pathlib.Path(workdir.name) / "site")
    overrides = {
        "site": str(folder),
        "start_step": test_start,
        "hours": args.test_days * steps_per_day,
        "seed": args.seed,
        **dict(split_setting(s) for s in args.set),
    }
    cfg = load_config(None, {**overrides, "forecast": "point"})
    n_leads = cfg["horizon"] + cfg["v_f"] - 1
    global_model = store.load_or_train(n_leads, args.seed, args.model_path or None, progress)
    config = {
        "dataset": DATASET,
        "buildings": list(BUILDINGS),
        "price_per_kwh": PRICE_PER_KWH,
        "step_minutes": data.step_minutes,
        "days_requested": args.days,
        "days_of_history": history,
        "test_days": args.test_days,
        "test_start_step": test_start,
        "test_window": [str(data.timestamps[test_start]), str(data.timestamps[-1])],
        "site_trees": args.trees,
        "half_days": half_days,
        "seed": args.seed,
        "global_model": str(store.model_path(n_leads, args.seed, args.model_path or None)),
        "global_trees": global_model.n_estimators,
        "global_training": global_model.training,
        "run": {k: v for k, v in cfg.items() if k != "site"},
        "command": " ".join([pathlib.Path(sys.executable).name, *sys.argv]),
        "python": platform.python_version(),
    }
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")

    def log(text):
        tqdm.write(text) if progress else print(text, flush=True)

    results = {"config": config, "references": {}, "by_days": []}
    n_runs = 2 + sum(1 + 2 * (n > 0) for n in args.days)
    bar = tqdm(total=n_runs, desc="bench_history runs", disable=not progress)

    oracle_cfg = load_config(None, {**overrides, "forecast": "perfect"})
    results["references"]["oracle"] = closed_loop(oracle_cfg, data)
    bar.update()
    results["references"]["same_time_yesterday"] = closed_loop(
        cfg, data, SameTimeYesterday(data.uncontrollable_net_load_kwh)
    )
    bar.update()
    for name, r in results["references"].items():
        log(f"{name:20} score {r['score']:.4f}  MAE {_fmt(r['mae'])}")

    def online(model):
        return OnlineForecaster(model, steps_per_hour=data.steps_per_hour)

    for requested in args.days:
        days = history[requested]
        feed = np.arange(test_start - days * steps_per_day, test_start)
        row = {"days_requested": requested, "days": days}
        row["global"] = closed_loop(cfg, data, online(global_model), feed)
        bar.update()
        if days == 0:
            row["site"] = row["blend"] = {**row["global"], "served_by": "global (no history)"}
            results["by_days"].append(row)
            log(f"{days:4d} days: global {row['global']['score']:.4f}")
            continue
        history_data = site.days(test_first_day - days, days).assemble()
        site_model, report = None, {"error": None}
        t0 = time.perf_counter()
        try:
            site_model, report = train_on_site(
                history_data, n_leads, args.seed, None, False, n_estimators=args.trees
            )
        except ValueError as exc:  # shorter than a week and the horizon
            report = {"error": str(exc)}
        row["site_training"] = {**report, "train_s": time.perf_counter() - t0}
        blended = blend.BlendedModel(global_model, site_model, days, half_days)
        row["weight"] = blended.weight  # served: 0 without a site model
        row["weight_nominal"] = blend.blend_weight(days, half_days)
        if site_model is None:
            served = {**row["global"], "served_by": "global (history too short)"}
            row["site"], row["blend"] = dict(served), dict(served)
            bar.update(2)
        else:
            row["site"] = closed_loop(cfg, data, online(site_model), feed)
            bar.update()
            row["blend"] = closed_loop(cfg, data, online(blended), feed)
            bar.update()
        results["by_days"].append(row)
        log(
            f"{days:4d} days (w {blended.weight:.2f}): global {row['global']['score']:.4f}  "
            f"site {row['site']['score']:.4f}  blend {row['blend']['score']:.4f}  "
            f"MAE {row['global']['mae']:.4f} / {row['site']['mae']:.4f} / "
            f"{row['blend']['mae']:.4f}"
        )
        (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    bar.close()
    results["wall_s"] = time.perf_counter() - t_start
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    figure(results, out / "history.png")
    workdir.cleanup()
    print_table(results)


def print_table(results) -> None:
    refs = results["references"]
    print(
        f"\n{'days':>5} {'w':>5}  {'score: global':>13} {'site':>7} {'blend':>7}   "
        f"{'MAE: global':>11} {'site':>7} {'blend':>7}"
    )
    for row in results["by_days"]:
        scores = " ".join(f"{row[k]['score']:7.4f}" for k in ("global", "site", "blend"))
        maes = " ".join(f"{row[k]['mae']:7.4f}" for k in ("global", "site", "blend"))
        print(f"{row['days']:5d} {row.get('weight', 0.0):5.2f}  {'':6}{scores}   {'':4}{maes}")
    for name, r in refs.items():
        print(f"{name}: score {r['score']:.4f}, MAE {_fmt(r['mae'])}")
    print(f"wall {results['wall_s'] / 60:.1f} min")


def figure(results, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["by_days"]
    x = np.arange(len(rows))
    labels = [
        f"{r['days']}"
        + (f"\n(of {r['days_requested']})" if r["days"] != r["days_requested"] else "")
        for r in rows
    ]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {"global": ("tab:gray", "o"), "site": ("tab:blue", "s"), "blend": ("tab:orange", "^")}
    for ax, key, title in (
        (axes[0], "score", "closed-loop score (lower is better)"),
        (axes[1], "mae", "forecast MAE [kWh]"),
    ):
        for name, (color, marker) in styles.items():
            values = [r[name][key] for r in rows]
            ax.plot(x, values, marker=marker, color=color, label=name)
            for i, r in enumerate(rows):
                if "served_by" in r[name] and name != "global":
                    ax.plot(x[i], values[i], marker=marker, color=color, mfc="white")
        for ref, style in (("oracle", "--"), ("same_time_yesterday", ":")):
            value = results["references"][ref][key]
            if value is not None:
                ax.axhline(value, color="k", ls=style, lw=1, label=ref.replace("_", " "))
        if key == "score":
            ax.axhline(1.0, color="tab:red", lw=0.8, alpha=0.6)
            ax.text(x[-1], 0.995, "no battery", color="tab:red", ha="right", va="top", fontsize=8)
        ax.set_xticks(x, labels)
        ax.set_xlabel("days of site history before the test window")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8, loc="upper right")
    cfg = results["config"]
    fig.suptitle(
        f"{cfg['dataset']}, buildings {','.join(cfg['buildings'])}: last {cfg['test_days']} days; "
        f"site model {cfg['site_trees']} trees/lead, blend half-weight at {cfg['half_days']:g} "
        f"days (open marker: too short, global serves)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
