"""benchmarks/bench_graph_data.py: its timing rule on hand-made arrivals, and end to end on a short
graph run (real nodes, a probe node beside them)."""

import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_graph_data import timing  # noqa: E402

OBS, FC, PLAN = "/ems/observation", "/ems/forecast", "/ems/plan"
S = 1_000_000_000  # ns


def test_a_message_later_than_the_step_after_its_observation_is_counted_late():
    arrivals = {
        OBS: [(10, 0 * S, 100), (11, 5 * S, 100), (12, 10 * S, 100)],
        FC: [(10, 1 * S, 2_000_000), (11, 6 * S, 2_000_000), (12, 11 * S, 2_000_000)],
        PLAN: [(10, 2 * S, 500), (11, 11 * S, 500), (12, 14 * S, 500), (99, 15 * S, 500)],
    }
    t = timing(arrivals, step_s=3.0)
    assert t[FC]["within_step"] == t[FC]["matched"] == 3
    assert t[PLAN]["within_step"] == 1  # 11 took 6 s, 12 took 4 s
    assert t[PLAN]["matched"] == 3 and t[PLAN]["count"] == 4  # 99 has no observation
    assert t[PLAN]["delay_max_s"] == 6.0 and t[FC]["delay_median_s"] == 1.0
    assert t[FC]["mb_per_msg"] == 2.0 and t["wall_s_per_step"] == 5.0


@pytest.mark.slow
def test_bench_graph_data_measures_a_short_graph_run(tmp_path, small_model):
    out_json = tmp_path / "data.json"
    run = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "bench_graph_data.py"),
            "--out", str(tmp_path / "run"),
            "--set", "start_step=4000",
            "--set", "hours=4",
            "--set", "forecast=scenarios",
            "--set", "n_scenarios=5",
            "--set", f"model_path={small_model}",
            "--json", str(out_json),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    assert "GB per 8,760 steps (extrapolated)" in run.stdout
    summary = json.loads(out_json.read_text())
    timing_ = summary["timing"]
    # 4 hours: the first uncontrolled, then 3 observations, forecasts and plans. The probe is one
    # of the readers the first hour waits for (--extra-readers), but the writer can see it matched
    # before it sees the writer, so the very first message may pass it by: the community's record
    # is the count that must be whole.
    assert 2 <= timing_[OBS]["count"] <= 3
    for name in (FC, PLAN):
        row = timing_[name]
        assert 2 <= row["matched"] <= row["count"] <= 3
        assert row["within_step"] == row["matched"]
    assert summary["community"] == dict(step_minutes=60, steps=4, on_plan=3, fallback=0)
    assert summary["steps"] == 3  # the bag is per controlled hour, whatever the probe heard
    # 5 scenarios x 7 buildings x 24 leads of float64, and the point: at least 6,720 bytes
    assert timing_[FC]["mb_per_msg"] > 6720e-6
    assert summary["bag_mb"] > 0 and summary["step_s"] == 3600
    assert summary["peak_tree_rss_mb"] >= summary["peak_process_rss_mb"] > 50
