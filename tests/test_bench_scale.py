"""benchmarks/bench_scale.py end to end at a toy size: the table, the JSON and the figure."""

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_bench_scale_writes_table_json_and_figure(tmp_path):
    out_json, out_png = tmp_path / "scale.json", tmp_path / "scale.png"
    run = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "bench_scale.py"),
            "--sizes", "2,3,4",
            "--solver", "ipm",
            "--also", "piqp",
            "--instances", "1",
            "--scenarios", "3",
            "--horizon", "6",
            "--json", str(out_json),
            "--figure", str(out_png),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "growth exponent of ours, 2 to 4 buildings" in run.stdout
    assert "growth exponent of ours, 3 to 4 buildings" in run.stdout
    assert "growth exponent of piqp, 2 to 4 buildings" in run.stdout
    summary = json.loads(out_json.read_text())
    assert summary["args"]["scenarios"] == 3
    assert [r["buildings"] for r in summary["sizes"]] == [2, 3, 4]
    for row in summary["sizes"]:
        assert row["ours"]["statuses"] == row["also"]["statuses"] == ["optimal"]
        assert row["also_max_rel_gap"] <= 1e-6  # ipm and piqp: the same optimum
        assert row["max_rel_gap"] <= 1e-6  # the same optimum as HiGHS on the plain LP
        assert row["ours"]["peak_mb"] > 0 and row["reference"]["peak_mb"] > 0
        # The fan at contract precision is stored smaller than at full precision.
        assert row["ours"]["message_mb"] > 0
        assert 0 < row["ours"]["stored_mb_fan"] < row["ours"]["stored_mb_full"]
    assert out_png.stat().st_size > 10_000
