"""Figures: the run comparison and the calibration figure (drawn only for scenario runs)."""

import numpy as np
import pandas as pd

from ems_bringup.cli import main
from ems_bringup.report import plot_calibration, plot_net_load_comparison, plot_revisions


def _timeseries(hours=400, buildings=2, seed=0):
    rng = np.random.default_rng(seed)
    steps = np.repeat(np.arange(hours), buildings)
    base = rng.normal(1.0, 1.0, hours * buildings)
    return pd.DataFrame(
        {
            "step": steps,
            "building_id": np.tile([f"B{i}" for i in range(buildings)], hours),
            "net_consumption_no_battery_kwh": base,
            "net_consumption_kwh": base + rng.normal(0, 0.3, base.size),
        }
    )


def test_net_load_comparison(tmp_path):
    plot_net_load_comparison(
        tmp_path / "c.png", {"EMS": _timeseries(seed=1), "oracle": _timeseries(seed=2)}
    )
    assert (tmp_path / "c.png").stat().st_size > 10_000


def test_compare_command_names_a_missing_run(tmp_path, capsys):
    _timeseries().to_csv(tmp_path / "timeseries.csv", index=False)
    assert main(["compare", f"a={tmp_path}", "--out", str(tmp_path / "x.png")]) == 0
    assert (tmp_path / "x.png").exists()
    assert main(["compare", f"b={tmp_path / 'nope'}", "--out", str(tmp_path / "y.png")]) == 2
    assert "nope/timeseries.csv does not exist" in capsys.readouterr().err


def test_calibration_figure_only_for_scenarios(tmp_path):
    point = {"forecast": {"effective": {"mae": 0.5, "pit": []}, "issued": {"mae": 0.5, "pit": []}}}
    assert (
        plot_calibration(tmp_path / "p.png", point) is False and not (tmp_path / "p.png").exists()
    )
    pit = [0.1] * 10
    scen = {
        "forecast": {
            g: {"pit": pit, "coverage_80": 0.8, "coverage_90": 0.9, "es": 1.0}
            for g in ("effective", "issued")
        }
    }
    assert plot_calibration(tmp_path / "s.png", scen) is True
    assert (tmp_path / "s.png").stat().st_size > 10_000


def test_a_run_shorter_than_the_horizon_gets_a_revision_figure_without_a_warning(tmp_path):
    import warnings

    steps = np.arange(100, 104)
    ts = pd.DataFrame(
        {"step": np.repeat(steps, 2), "net_consumption_no_battery_kwh": np.ones(2 * len(steps))}
    )
    points = {int(k): np.ones((2, 24)) for k in steps[1:]}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_revisions(tmp_path / "revisions.png", ts, points)
    assert (tmp_path / "revisions.png").stat().st_size > 5_000


def test_a_large_district_gets_a_readable_report_without_a_warning(tmp_path):
    """Hundreds of buildings: the SOC panel shows their median and spread, not a line and a
    legend entry each (which collapsed the figure's layout)."""
    import warnings

    import matplotlib.pyplot as plt

    from ems_bringup import report

    ts = _timeseries(hours=200, buildings=300)
    ts["soc_kwh"] = np.random.default_rng(3).uniform(0, 6.4, len(ts))
    result = {"kpis": {"cost": 0.9, "score": 0.9}, "forecast": {"effective": {"mae": 0.5}}}
    figures = []
    original = plt.close
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            plt.close = lambda fig=None: figures.append(fig)  # keep the figure to look at it
            report.plot_report(tmp_path / "report.png", ts, result)
        finally:
            plt.close = original
    soc_axis = figures[0].axes[1]
    assert "300 buildings" in soc_axis.get_title()
    assert len(soc_axis.get_legend().get_texts()) == 2
    assert (tmp_path / "report.png").stat().st_size > 10_000
