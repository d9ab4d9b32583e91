"""ems sweep: grids, skipped cells, Dask execution, stored cells and resuming,
the study-shaped tables."""

import json
import os

import numpy as np
import pandas as pd
import pytest

from ems_bringup.config import ConfigError, load_config
from ems_bringup.inproc import run_inproc
from ems_bringup.outputs import kpis_from_timeseries
from ems_bringup.sweep import cell_id, parse_grid, run_sweep, sweep_cells

SHORT = {"forecast": "perfect", "hours": "48", "start_step": "3000"}


def test_parse_grid_lists_and_ranges():
    assert parse_grid(["v_f=1..3", "switching_costs=true, false"]) == {
        "v_f": ["1", "2", "3"],
        "switching_costs": ["true", "false"],
    }
    for bad, needle in [
        ("colour=red", "colour: unknown key"),
        ("v_f", "--grid: expected"),
        ("v_f=3..1", "v_f: empty range"),
    ]:
        with pytest.raises(ConfigError, match=needle):
            parse_grid([bad])


def test_cells_skip_v_o_above_v_f_and_are_validated():
    cells = sweep_cells(None, SHORT, parse_grid(["v_f=1..3", "v_o=1..3"]))
    assert [c[1] for c in cells] == [
        {"v_f": "1", "v_o": "1"},
        {"v_f": "2", "v_o": "1"},
        {"v_f": "2", "v_o": "2"},
        {"v_f": "3", "v_o": "1"},
        {"v_f": "3", "v_o": "2"},
        {"v_f": "3", "v_o": "3"},
    ]
    assert cells[4][0] == "v_f=3,v_o=2" and cells[4][2]["v_o"] == 2 and cells[4][2]["hours"] == 48
    assert cell_id({"v_o": 1, "generator": "a/b"}) == "generator=a_b,v_o=1"
    diagonal = sweep_cells(None, SHORT, parse_grid(["v=1..3"]))
    assert [(c[0], c[2]["v_f"], c[2]["v_o"]) for c in diagonal] == [
        ("v=1", 1, 1),
        ("v=2", 2, 2),
        ("v=3", 3, 3),
    ]
    with pytest.raises(ConfigError, match="buildings|Building_99"):
        sweep_cells(None, SHORT, parse_grid(["buildings=11,99"]))
    with pytest.raises(ConfigError, match="v_f"):
        sweep_cells(None, SHORT, parse_grid(["v_f=a"]))


@pytest.mark.slow
def test_sweep_runs_on_dask_stores_cells_and_resumes(tmp_path, capsys):
    grids = parse_grid(["v_f=1..2", "v_o=1..2", "switching_costs=true,false"])
    table = run_sweep(None, SHORT, grids, tmp_path, workers=2, progress=False)
    assert len(table) == 6  # (1,1), (2,1), (2,2) x 2 switching settings
    cells = sorted(p.name for p in (tmp_path / "cells").glob("*.json"))
    assert len(cells) == 6 and not list((tmp_path / "cells").glob("*.tmp"))

    # a cell is the in-process closed loop of its config, number for number
    doc = json.loads((tmp_path / "cells" / "switching_costs=true,v_f=2,v_o=2.json").read_text())
    cfg = load_config(None, {**SHORT, "v_f": 2, "v_o": 2, "switching_costs": True})
    assert (
        doc["result"]["score"]
        == kpis_from_timeseries(run_inproc(cfg, progress=False)["timeseries"])["score"]
    )

    # killed mid-way: one cell lost; the rerun, on an existing scheduler, computes only that one
    lost = tmp_path / "cells" / "switching_costs=false,v_f=2,v_o=1.json"
    lost.unlink()
    kept = {p: p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json")}
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster:
        again = run_sweep(
            None, SHORT, grids, tmp_path, scheduler=cluster.scheduler_address, progress=True
        )
    assert "6 cells, 5 already stored, 1 to run" in capsys.readouterr().out
    assert lost.exists() and all(p.stat().st_mtime_ns == t for p, t in kept.items())
    for col in ("score", "cost", "mae"):
        a = again.set_index(["switching_costs", "v_f", "v_o"])[col].sort_index()
        b = table.set_index(["switching_costs", "v_f", "v_o"])[col].sort_index()
        pd.testing.assert_series_equal(a, b)

    csv = pd.read_csv(tmp_path / "results.csv")
    assert len(csv) == 6 and {"score", "score_no_switching", "mae", "mac_v", "issued_mae"} <= set(
        csv.columns
    )
    study = csv.study_score == csv.score.where(csv.switching_costs, csv.score_no_switching)
    assert study.all()  # without switching costs the study reports mean(cost, carbon)
    md = (tmp_path / "tables.md").read_text()
    assert "## switching_costs=False" in md and "## switching_costs=True" in md
    assert "| v_F \\ v_O | 1 | 2 |" in md
    row = next(line for line in md.splitlines() if line.startswith("| 1 |"))
    assert row.rstrip().endswith("|  |")  # v_o = 2 > v_f = 1: no cell
    assert os.path.exists(tmp_path / "sweep.json")
    assert (tmp_path / "scores.png").stat().st_size > 10_000  # the v_F x v_O heatmaps
    assert not (tmp_path / "forecast_metrics.png").exists()  # drawn for diagonal sweeps only
    assert len(list((tmp_path / "cells").glob("*.district.npz"))) == 6
    assert (
        tmp_path / "net_load.png"
    ).stat().st_size > 10_000  # v_f = v_o = 1, with and without switching costs
    assert "## Correlation of forecast metrics with the score" in md
    corr = next(line for line in md.splitlines() if line.startswith("| with switching costs |"))
    assert (
        corr.count("|") == 8
    )  # one column per metric (perfect forecasts: MAE constant, left blank)


def test_models_are_prepared_per_recipe_the_most_leads_first():
    from ems_bringup.sweep import preparation_plan

    keys = [
        (24, 0, "", "point", "gaussian_proportional"),
        (35, 0, "", "scenarios", "gaussian_proportional"),
        (30, 0, "", "scenarios", "residual_trajectories"),
        (35, 0, "", "scenarios", "residual_trajectories"),
        (25, 1, "", "point", "gaussian_proportional"),
        (24, 0, "m.pkl", "point", "gaussian_proportional"),
    ]
    assert preparation_plan(keys) == [
        [keys[3], keys[1], keys[2], keys[0]],  # seed 0: 35 with its library, 35, 30, 24
        [keys[4]],
        [keys[5]],
    ]


def test_correlation_table_hand_case():
    from ems_bringup.sweep import correlation_lines

    table = pd.DataFrame(
        {
            "study_score": [1.0, 2.0, 3.0, 4.0],
            "mae": [2.0, 4.0, 6.0, 8.0],
            "mac_v": [4.0, 3.0, 2.0, 1.0],
            "mac_h": [1.0, 0.0, 0.0, 1.0],
            "es": [5.0] * 4,
            "sdc_v": [None] * 4,
            "sdc_h": [1.0, 2.0, 3.0, 5.0],
        }
    )
    row = correlation_lines(table, ["v"])[-2]
    cells = [c.strip() for c in row.strip("|").split("|")]
    expected_h = float(np.corrcoef([1, 2, 3, 5], [1, 2, 3, 4])[0, 1])
    assert cells == ["all cells", "1.00", "-1.00", "0.00", "", "", f"{expected_h:.2f}"]


def test_forecast_metrics_figure_of_a_diagonal(tmp_path):
    from ems_bringup.sweep import plot_forecast_metrics

    table = pd.DataFrame(
        {
            "v": [1, 2, 3] * 2,
            "switching_costs": [True] * 3 + [False] * 3,
            "mae": [0.5, 0.52, 0.53] * 2,
            "issued_mae": [0.5, 0.51, 0.52] * 2,
            "mac_v": [0.08, 0.05, 0.03] * 2,
            "issued_mac_v": [0.08, 0.09, 0.1] * 2,
            "mac_h": [0.3] * 6,
            "es": [float("nan")] * 6,
        }
    )
    assert plot_forecast_metrics(table, ["v", "switching_costs"], tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert not plot_forecast_metrics(table, ["v_f", "v_o"], tmp_path / "g.png")


def test_scores_figure_of_a_row_and_none_without_a_commitment_axis(tmp_path):
    from ems_bringup.sweep import plot_sweep

    table = pd.DataFrame(
        {
            "v_o": [1, 2, 3] * 2,
            "forecast": ["point"] * 3 + ["scenarios"] * 3,
            "study_score": [0.89, 0.885, 0.88, 0.88, 0.87, 0.865],
            "mae": [0.54] * 6,
            "mac_v": [0.015] * 6,
        }
    )
    plot_sweep(table, ["v_o", "forecast"], tmp_path / "row.png")  # e.g. the row v_F = 12
    assert (tmp_path / "row.png").stat().st_size > 10_000
    plot_sweep(table.drop(columns="v_o"), ["forecast"], tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()
