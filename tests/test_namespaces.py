"""Two sites in one DDS domain: each `ems run` in its own ROS namespace (/site_a, /site_b), at the
same time, with different buildings. Relative topic names and the remapped clock keep them apart:
each run equals the same run alone in a domain of its own, hour for hour."""

import json
import os
import subprocess
import sys

import pandas as pd
import pytest

pytestmark = pytest.mark.graph

SITES = {"/site_a": "11,12", "/site_b": "13,14,15"}
COMMON = ["--quiet", "--set", "forecast=perfect", "--set", "start_step=2000", "--set", "hours=36"]


def start(out, namespace, buildings, domain):
    args = [
        sys.executable,
        "-m",
        "ems_bringup.cli",
        "run",
        "--out",
        str(out),
        *COMMON,
        "--set",
        f"buildings={buildings}",
    ]
    if namespace:
        args += ["--namespace", namespace]
    env = {
        **os.environ,
        "ROS_DOMAIN_ID": str(domain),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    }
    return subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )


def test_two_sites_share_a_domain_without_crosstalk(tmp_path):
    shared = 60 + os.getpid() % 40
    together = {ns: start(tmp_path / ns.strip("/"), ns, b, shared) for ns, b in SITES.items()}
    for ns, proc in together.items():
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, f"{ns}: {err}"
    for i, (ns, buildings) in enumerate(SITES.items()):
        alone = tmp_path / f"alone_{i}"
        proc = start(alone, "", buildings, 110 + i + os.getpid() % 20)
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        site = tmp_path / ns.strip("/")
        kpis = json.loads((site / "kpis.json").read_text())
        assert kpis["fallback_hours"] == 0, kpis["fallback_reasons"]
        for log in (site / "logs").glob("*.log"):
            text = log.read_text()
            assert "rejected" not in text and "differ" not in text, (log, text[-2000:])
        pd.testing.assert_frame_equal(
            pd.read_csv(site / "timeseries.csv"), pd.read_csv(alone / "timeseries.csv")
        )


def test_a_bad_namespace_is_refused_before_anything_runs(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ems_bringup.cli",
            "run",
            "--out",
            str(tmp_path / "run"),
            "--namespace",
            "/site a",
            *COMMON,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "namespace" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists()
