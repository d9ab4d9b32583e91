"""benchmarks/bench_fhc_ab.py end to end at a toy size, against the checked-out revision."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def bench(*args):
    return subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_fhc_ab.py"), *args],
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_ab_prints_both_times_and_an_exact_optimum():
    run = bench("--against", "HEAD", "--sizes", "2,3", "--instances", "2",
                "--scenarios", "3", "--horizon", "6", "--rounds", "1")  # fmt: skip
    assert run.returncode == 0, run.stderr
    rows = [line.split() for line in run.stdout.splitlines()[2:]]
    assert [r[0] for r in rows] == ["2", "3"]
    for _, ours, ref, ratio, gap, plan in rows:
        assert float(ours) > 0 and float(ref) > 0
        assert abs(float(ratio) - float(ours) / float(ref)) <= 0.05 * float(ratio)
        assert float(gap) <= 1e-6  # any formulation must keep the optimum


def test_an_unknown_revision_is_named_not_a_traceback():
    run = bench("--against", "no-such-revision", "--sizes", "2")
    assert run.returncode != 0
    assert "--against" in run.stderr and "Traceback" not in run.stderr
