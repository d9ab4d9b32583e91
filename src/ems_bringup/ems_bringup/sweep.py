"""``ems sweep``: the cross product of config grids,
each cell one in-process closed loop, as Dask tasks.

A cell is a config (the base config, ``--set`` overrides, then one value of every grid key); cells
with v_o > v_f are skipped. Besides the config keys, the grid key ``v`` sets v_f = v_o = v (the
study's diagonal). The in-process loop gives the plans the node graph gives, so a cell's
numbers are a graph run's. Each finished cell is stored at once as cells/<id>.json (written to a
temporary file, then renamed), so a killed sweep, run again with the same grids, recomputes only
the cells it lacks; results.csv and tables.md are rebuilt from every stored cell at the end.

The forecaster models the cells need (one per horizon + v_f - 1 leads and seed) are trained first,
once each, as their own tasks, so no two workers train the same model at the same time.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import pathlib
import re
import time

import numpy as np
import pandas as pd
from tqdm import tqdm

from .config import KEYS, ConfigError, load_config
from .outputs import (
    FORECAST_METRICS,
    KPI_KEYS,
    fallback_hours,
    forecast_summary,
    kpis_from_timeseries,
)

# Results of a cell beside its grid values (the study's tables are of the score).
ROW_METRICS = KPI_KEYS + FORECAST_METRICS


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    """``KEY=V1,V2,...`` or ``KEY=A..B`` (integers A to B) for each item; keys are config keys.

    Each key once, with at least one value; ``v`` (v_f = v_o = v) not beside v_f or v_o.
    """
    grids = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--grid: expected KEY=V1,V2,... or KEY=A..B, got {item!r}")
        if key not in KEYS and key != "v":
            raise ConfigError(f"{key}: unknown key in --grid (known: v, {', '.join(KEYS)})")
        if key in grids:
            raise ConfigError(f"{key}: given twice in --grid")
        span = re.fullmatch(r"\s*(-?\d+)\s*\.\.\s*(-?\d+)\s*", values)
        if span:
            lo, hi = int(span.group(1)), int(span.group(2))
            if hi < lo:
                raise ConfigError(f"{key}: empty range {values!r}")
            grids[key] = [str(v) for v in range(lo, hi + 1)]
        else:
            grids[key] = [v.strip() for v in values.split(",") if v.strip()]
        if not grids[key]:
            raise ConfigError(f"{key}: no values in --grid {item!r}")
    both = [k for k in ("v_f", "v_o") if k in grids and "v" in grids]
    if both:
        raise ConfigError(f"{both[0]}: cannot be swept beside v (v sets v_f = v_o = v)")
    return grids


def sweep_cells(
    config_path, sets: dict, grids: dict[str, list[str]]
) -> list[tuple[str, dict, dict]]:
    """(cell id, grid values, full config) of every cell, v_o > v_f skipped; configs validated."""
    base = load_config(config_path, {k: v for k, v in sets.items() if k not in ("v_f", "v_o")})
    cells = []
    for values in itertools.product(*grids.values()):
        point = dict(zip(grids, values))
        merged = {**sets, **point}
        if "v" in merged:
            merged["v_f"] = merged["v_o"] = merged.pop("v")
        try:
            v_f, v_o = int(merged.get("v_f", base["v_f"])), int(merged.get("v_o", base["v_o"]))
        except ValueError:
            raise ConfigError(
                f"v_f, v_o: expected integers, got {merged.get('v_f')!r}, {merged.get('v_o')!r}"
            ) from None
        if v_o > v_f:
            continue
        cfg = load_config(config_path, merged)
        cells.append((cell_id(point), point, cfg))
    if not cells:
        raise ConfigError("v_o: every cell of the grid has v_o > v_f (nothing to run)")
    return cells


def cell_id(point: dict) -> str:
    """A stable file name from the grid values, e.g. ``forecast=point,v_f=3,v_o=2``."""
    text = ",".join(f"{k}={point[k]}" for k in sorted(point)) or "base"
    return re.sub(r"[^A-Za-z0-9_.,=+-]", "_", text)


def run_cell(cfg: dict) -> dict:
    """One closed loop in this process; the row of results.csv (KPIs and forecast metrics), and
    under "district" the hourly district net load with and without batteries (net_load.png).
    """
    from .inproc import run_inproc

    res = run_inproc(cfg, progress=False)
    kpis = kpis_from_timeseries(res["timeseries"])
    forecast = forecast_summary(res["metrics"])
    row = {k: kpis[k] for k in KPI_KEYS}
    for group, prefix in (("effective", ""), ("issued", "issued_")):
        row.update({prefix + m: forecast[group].get(m) for m in FORECAST_METRICS})
    row.update(
        fallback_hours=fallback_hours(res["timeseries"]),
        wall_s=res["timings"]["wall_s"],
        solve_s=res["timings"]["solve_s"],
    )
    district = (
        res["timeseries"]
        .groupby("step")[["net_consumption_kwh", "net_consumption_no_battery_kwh"]]
        .sum()
    )
    return {
        **row,
        "district": {
            "step": district.index.to_numpy(),
            "net": district.iloc[:, 0].to_numpy(),
            "no_battery": district.iloc[:, 1].to_numpy(),
        },
    }


def prepare_models(cfgs: list[dict]) -> list[str]:
    """Train the models (and residual libraries) of one recipe, in the order given: the most leads
    first, so the others are cut from it (and from its folds) instead of trained again.
    """
    from ems_forecaster.factory import prepare

    return [prepare(cfg, progress=False) for cfg in cfgs]


def run_sweep(
    config_path,
    sets: dict,
    grids: dict[str, list[str]],
    out,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> pd.DataFrame:
    """Run the grids' cells not stored yet as Dask tasks, then tabulate and plot every cell."""
    out = pathlib.Path(out)
    store = out / "cells"
    cells = sweep_cells(config_path, sets, grids)  # every cell validated before a file is written
    store.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(
        json.dumps({"sets": sets, "grids": grids, "cells": len(cells)}, indent=2)
    )
    pending = [c for c in cells if not (store / f"{c[0]}.json").exists()]
    if progress:
        print(
            f"ems sweep: {len(cells)} cells, {len(cells) - len(pending)} already stored, "
            f"{len(pending)} to run"
        )
    failed = []
    if pending:
        with dask_client(scheduler, workers) as client:
            failed = run_cells(client, pending, store, progress, "ems sweep")
    table = collect(store, [c[0] for c in cells], list(grids))
    write_tables(table, list(grids), out)
    plot_sweep(table, list(grids), out / "scores.png")
    plot_forecast_metrics(table, list(grids), out / "forecast_metrics.png")
    plot_sweep_net_load(store, cells, out / "net_load.png")
    if failed:
        raise RuntimeError(
            f"{len(failed)} cell(s) failed (see {store}/*.error.txt): {', '.join(failed)}"
        )
    return table


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None):
    """A Dask client: of the scheduler at ``scheduler``, else of a local cluster of ``workers``
    single-threaded processes (default one per core), closed on exit.
    """
    from dask.distributed import Client, LocalCluster

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(
            n_workers=workers or max(1, (os.cpu_count() or 1)),
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            env={"OMP_NUM_THREADS": "1"},
        )
        client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_cells(client, pending, store: pathlib.Path, progress: bool = True, desc: str = "cells"):
    """Run the (id, grid values, config) cells ``pending`` on ``client``, storing each finished
    one as ``store/<id>.json`` at once; the ids of the cells that failed (``<id>.error.txt``).

    The models the cells need are prepared first, one task per recipe.
    """
    from dask.distributed import as_completed

    models = {}
    for _, _, cfg in pending:  # one training per distinct model, before any cell needs it
        models.setdefault(_model_key(cfg), cfg)
    recipes = preparation_plan(list(models))
    model_futures = client.map(
        prepare_models, [[models[k] for k in keys] for keys in recipes], pure=False
    )
    for _ in tqdm(
        as_completed(model_futures),
        total=len(model_futures),
        desc=f"{desc}: models",
        unit="recipe",
        disable=not progress,
    ):
        pass
    by_key = {
        key: path
        for keys, paths in zip(recipes, client.gather(model_futures))
        for key, path in zip(keys, paths)
    }
    futures = {}
    for cid, point, cfg in pending:
        cfg = {**cfg, "model_path": by_key[_model_key(cfg)]}
        futures[client.submit(run_cell, cfg, pure=False, key=f"cell-{cid}-{time.time_ns()}")] = (
            cid,
            point,
            cfg,
        )
    failed = []
    bar = tqdm(total=len(futures), desc=desc, unit="cell", disable=not progress)
    for future in as_completed(futures):
        cid, point, cfg = futures[future]
        try:
            row = future.result()
        except Exception as exc:  # a failed cell is reported and left unstored: a rerun retries it
            failed.append(cid)
            (store / f"{cid}.error.txt").write_text(f"{type(exc).__name__}: {exc}\n")
        else:
            np.savez_compressed(store / f"{cid}.district.npz", **row.pop("district"))
            _store(store / f"{cid}.json", {"id": cid, "grid": point, "result": row, "config": cfg})
            (store / f"{cid}.error.txt").unlink(missing_ok=True)
        bar.update()
    bar.close()
    return failed


def preparation_plan(keys: list[tuple]) -> list[list[tuple]]:
    """Model keys (:func:`_model_key`) grouped by recipe (seed, model path), one preparation task
    each, the most leads first and, at equal leads, one with a residual library first: the rest
    of a recipe is then cut from that model and its folds.
    """
    recipes: dict[tuple, list[tuple]] = {}
    for key in sorted(keys, key=lambda k: (k[0], k[4] == "residual_trajectories"), reverse=True):
        recipes.setdefault(key[1:3], []).append(key)
    return list(recipes.values())


def _model_key(cfg: dict) -> tuple:
    """What decides the model (and residual library) a cell's forecaster needs."""
    return (
        cfg["horizon"] + cfg["v_f"] - 1,
        cfg["seed"],
        cfg["model_path"],
        cfg["forecast"],
        cfg["generator"],
    )


def _store(path: pathlib.Path, doc: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=float))
    tmp.replace(path)


def collect(store: pathlib.Path, ids: list[str], grid_keys: list[str]) -> pd.DataFrame:
    """One row per stored cell of ``ids``, with the score as the study reports it."""
    rows = []
    for cid in ids:
        path = store / f"{cid}.json"
        if path.exists():
            doc = json.loads(path.read_text())
            config, result = {**doc["config"], "v": doc["config"]["v_f"]}, doc["result"]
            # the study's score: with switching costs mean(cost, carbon, grid),
            # without mean(cost, carbon)
            study = result["score"] if config["switching_costs"] else result["score_no_switching"]
            rows.append({**{k: config[k] for k in grid_keys}, **result, "study_score": study})
    return pd.DataFrame(rows)


def write_tables(table: pd.DataFrame, grid_keys: list[str], out: pathlib.Path) -> None:
    """results.csv, and tables.md of the score: a diagonal sweep (grid key ``v``) as one row per
    setting with v across, like the study's diagonal table; otherwise v_F rows x v_O columns, one
    panel per setting of the other grid keys.
    """
    table.to_csv(out / "results.csv", index=False, float_format="%.10g")
    lines = [
        "# Sweep results",
        "",
        "Score as the study reports it (lower is better, 1 = no battery): "
        "mean(cost, carbon, grid) for runs",
        "with switching costs, mean(cost, carbon) for runs without.",
        "",
    ]
    panel_keys = [k for k in grid_keys if k not in ("v_f", "v_o", "v")]
    if "v" in grid_keys and len(table):
        label = (
            table[panel_keys].apply(lambda r: ", ".join(f"{k}={r[k]}" for k in panel_keys), axis=1)
            if panel_keys
            else pd.Series("score", table.index)
        )
        grid = table.assign(setting=label).pivot_table(
            index="setting", columns="v", values="study_score", aggfunc="first"
        )
        lines += _markdown_grid(grid, "setting \\ v" if panel_keys else "v") + [""]
    elif len(table):
        groups = table.groupby(panel_keys, sort=True) if panel_keys else [((), table)]
        for values, panel in groups:
            values = values if isinstance(values, tuple) else (values,)
            lines += [
                f"## {', '.join(f'{k}={v}' for k, v in zip(panel_keys, values)) or 'all cells'}",
                "",
            ]
            if {"v_f", "v_o"} <= set(grid_keys):
                grid = panel.pivot_table(
                    index="v_f", columns="v_o", values="study_score", aggfunc="first"
                )
                lines += _markdown_grid(grid, "v_F \\ v_O")
            else:
                lines += _markdown_grid(
                    panel.set_index(panel_keys or panel.index)[
                        ["study_score", "score", "score_no_switching", "mae"]
                    ],
                    "",
                )
            lines.append("")
    lines += correlation_lines(table, grid_keys)
    (out / "tables.md").write_text("\n".join(lines))


CORRELATED = ("mae", "mac_v", "mac_h", "es", "sdc_v", "sdc_h")


def correlation_lines(table: pd.DataFrame, grid_keys: list[str]) -> list[str]:
    """The study's table: Pearson correlation of each forecast metric with the score across cells,
    per switching-cost setting (metrics a sweep did not vary, or did not compute, are left blank).
    """
    if len(table) < 3:
        return []
    lines = [
        "## Correlation of forecast metrics with the score",
        "",
        "| | " + " | ".join(m.upper() for m in CORRELATED) + " |",
        "|---" * (len(CORRELATED) + 1) + "|",
    ]
    groups = (
        table.groupby("switching_costs") if "switching_costs" in grid_keys else [(None, table)]
    )
    for setting, group in groups:
        name = {None: "all cells", True: "with switching costs", False: "without switching costs"}[
            setting
        ]
        cells = []
        for m in CORRELATED:
            x = pd.to_numeric(group.get(m), errors="coerce") if m in group else None
            ok = (
                x is not None
                and x.notna().sum() >= 3
                and x.std() > 0
                and group["study_score"].std() > 0
            )
            cells.append(f"{x.corr(group['study_score']):.2f}" if ok else "")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines + [""]


def _markdown_grid(grid: pd.DataFrame, corner: str) -> list[str]:
    lines = [
        f"| {corner} | " + " | ".join(str(c) for c in grid.columns) + " |",
        "|---" * (len(grid.columns) + 1) + "|",
    ]
    for index, row in grid.iterrows():
        name = ", ".join(map(str, index)) if isinstance(index, tuple) else str(index)
        lines.append(
            f"| {name} | " + " | ".join("" if pd.isna(x) else f"{x:.4f}" for x in row) + " |"
        )
    return lines


COMMITMENT_AXES = {
    "v": "commitment v = v_F = v_O (h)",
    "v_o": "re-optimisation period v_O (h)",
    "v_f": "forecast revision period v_F (h)",
}


def plot_sweep(table: pd.DataFrame, grid_keys: list[str], path: pathlib.Path) -> None:
    """scores.png: the score against the one commitment axis swept (v on a diagonal, or v_O or v_F
    alone, e.g. a row v_F = 12: one line per setting, with MAE and MAC_V beside it) or a
    v_F x v_O heatmap per panel.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not len(table):
        return
    panel_keys = [k for k in grid_keys if k not in ("v_f", "v_o", "v")]
    groups = list(table.groupby(panel_keys, sort=True)) if panel_keys else [((), table)]

    def name(values):
        values = values if isinstance(values, tuple) else (values,)
        return ", ".join(f"{k}={v}" for k, v in zip(panel_keys, values)) or "score"

    axes_swept = [k for k in COMMITMENT_AXES if k in grid_keys]
    if len(axes_swept) == 1:
        axis = axes_swept[0]
        fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
        for values, panel in groups:
            panel = panel.sort_values(axis)
            for ax, metric in zip(axes, ("study_score", "mae", "mac_v")):
                ax.plot(panel[axis], panel[metric], marker="o", label=name(values))
        for ax, title in zip(
            axes,
            (
                "score (lower is better)",
                "MAE of the effective forecast (kWh)",
                "MAC_V: vertical change (kWh)",
            ),
        ):
            ax.set(title=title, xlabel=COMMITMENT_AXES[axis], xticks=sorted(table[axis].unique()))
        axes[0].legend(fontsize=8)
    elif {"v_f", "v_o"} <= set(grid_keys):
        fig, axes = plt.subplots(
            1,
            len(groups),
            figsize=(5.5 * len(groups), 4.5),
            constrained_layout=True,
            squeeze=False,
        )
        for ax, (values, panel) in zip(axes[0], groups):
            grid = panel.pivot_table(
                index="v_f", columns="v_o", values="study_score", aggfunc="first"
            )
            image = ax.imshow(grid.to_numpy(), origin="lower", cmap="viridis_r")
            ax.set(
                title=name(values),
                xlabel="v_O (h)",
                ylabel="v_F (h)",
                xticks=np.arange(grid.shape[1]),
                xticklabels=grid.columns,
                yticks=np.arange(grid.shape[0]),
                yticklabels=grid.index,
            )
            fig.colorbar(image, ax=ax, label="score")
    else:
        return
    fig.savefig(path, dpi=110)
    plt.close(fig)


FORECAST_PANELS = (
    ("mae", "accuracy: MAE (kWh)"),
    ("mac_v", "vertical stability: MAC_V (kWh)"),
    ("mac_h", "horizontal stability: MAC_H (kWh)"),
    ("es", "Energy Score"),
    ("sdc_v", "vertical stability: SDC_V"),
    ("sdc_h", "horizontal stability: SDC_H"),
)


def plot_forecast_metrics(table: pd.DataFrame, grid_keys: list[str], path: pathlib.Path) -> bool:
    """forecast_metrics.png of a diagonal sweep: accuracy and vertical / horizontal stability of
    the effective (solid) and issued (dashed) forecasts against the commitment period, one line per
    forecast setting (the switching-cost setting does not change the forecasts). False when the
    sweep has no v axis.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if "v" not in grid_keys or not len(table):
        return False
    panels = [(m, t) for m, t in FORECAST_PANELS if m in table and table[m].notna().any()]
    keys = [k for k in grid_keys if k not in ("v", "switching_costs")]
    groups = list(table.groupby(keys, sort=True)) if keys else [((), table)]
    fig, axes = plt.subplots(
        -(-len(panels) // 3),
        3,
        figsize=(15, 4.2 * -(-len(panels) // 3)),
        constrained_layout=True,
        squeeze=False,
    )
    for ax, (metric, title) in zip(axes.flat, panels):
        for i, (values, group) in enumerate(groups):
            group = group.sort_values("v").drop_duplicates("v")
            values = values if isinstance(values, tuple) else (values,)
            label = ", ".join(f"{k}={v}" for k, v in zip(keys, values)) or "forecast"
            ax.plot(
                group["v"], group[metric], marker="o", color=f"C{i}", label=f"{label} (effective)"
            )
            if f"issued_{metric}" in group:
                ax.plot(
                    group["v"],
                    group[f"issued_{metric}"],
                    ls="--",
                    color=f"C{i}",
                    label=f"{label} (issued)",
                )
        ax.set(
            title=title, xlabel="commitment v = v_F = v_O (h)", xticks=sorted(table["v"].unique())
        )
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_sweep_net_load(store: pathlib.Path, cells, path: pathlib.Path) -> bool:
    """net_load.png: the district net load of the cells at the sweep's shortest commitment (e.g.
    the oracle against the EMS, with and without switching costs), one week and the ramps of the
    year. False when fewer than two such cells have their series stored.
    """
    from .report import plot_net_load_comparison

    shortest = min(cfg["v_o"] for _, _, cfg in cells) if cells else None
    runs = {}
    for cid, point, cfg in cells:
        series = store / f"{cid}.district.npz"
        if cfg["v_o"] != shortest or cfg["v_f"] != cfg["v_o"] or not series.exists():
            continue
        d = np.load(series)
        label = (
            ", ".join(f"{k}={v}" for k, v in point.items() if k not in ("v", "v_f", "v_o")) or cid
        )
        runs[label] = pd.DataFrame(
            {
                "step": d["step"],
                "net_consumption_kwh": d["net"],
                "net_consumption_no_battery_kwh": d["no_battery"],
            }
        )
    if len(runs) < 2:
        return False
    plot_net_load_comparison(path, runs)
    return True
