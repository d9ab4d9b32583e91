"""Bags after the run: offline metrics equal the online ones, figures from a bag alone, replays
into new forecaster and optimiser configurations, and a bag whose community was killed with
SIGKILL."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from rosbags.rosbag2 import Reader

from conftest import ems
from ems_sim.bag import ems_typestore, read_bag

pytestmark = pytest.mark.graph

START, HOURS = 3000, 48
WINDOW = ["--set", f"start_step={START}", "--set", f"hours={HOURS}"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, small_model):
    """One recorded graph run: point forecasts, switching costs on."""
    out = tmp_path_factory.mktemp("recorded") / "run"
    ems("run", "--out", str(out), "--quiet", *WINDOW, "--set", f"model_path={small_model}")
    return out


def test_offline_metrics_equal_the_online_ones(recorded, tmp_path):
    proc = ems("metrics", str(recorded / "bag"), "--out", str(tmp_path))
    summary = json.loads(proc.stdout)
    assert summary["differ_from_online"] == [] and summary["days"] == 2
    res = json.loads((tmp_path / "metrics.json").read_text())
    assert res["online_step"] == START + HOURS
    for key, online in res["online"].items():
        assert res["offline"][key] == pytest.approx(online, rel=1e-12, abs=1e-15), key
    kpis = json.loads((recorded / "kpis.json").read_text())["kpis"]  # and the run's own KPIs
    assert res["offline"]["score"] == pytest.approx(kpis["score"], rel=1e-12)
    daily = pd.read_csv(tmp_path / "daily.csv")
    assert list(daily.hours) == [24, 24] and daily.cumulative_score.iloc[-1] == pytest.approx(
        kpis["score"], rel=1e-12
    )
    assert (tmp_path / "daily.png").stat().st_size > 10_000


def test_figures_from_the_bag_alone(recorded, tmp_path):
    shutil.copytree(recorded / "bag", tmp_path / "bag")
    ems("report", str(tmp_path / "bag"), "--hours", f"{START + 12},{START + 24}")
    for name in ("report.png", "revisions.png"):
        assert (tmp_path / name).stat().st_size > 10_000, name
    proc = ems("report", str(tmp_path / "nothing"), check=False)
    assert proc.returncode == 2 and "neither a run" in proc.stderr


def _plans(bag):
    store = ems_typestore()
    return {
        int(p.origin_step): np.asarray(p.energy_kwh)
        for p in (store.deserialize_cdr(m.data, m.msgtype) for m in read_bag(bag, ["/ems/plan"]))
    }


def test_replan_with_the_same_config_gives_the_recorded_plans(recorded, tmp_path):
    summary = json.loads(
        ems(
            "replay",
            str(recorded / "bag"),
            "--feed",
            "optimizer",
            "--out",
            str(tmp_path),
            "--quiet",
        ).stdout
    )
    assert (
        summary["compared"] == summary["identical"] == HOURS - 1
        and summary["max_abs_diff_kwh"] == 0.0
    )
    old, new = _plans(recorded / "bag"), _plans(tmp_path / "bag")
    assert old.keys() == new.keys() and all(np.array_equal(old[k], new[k]) for k in old)
    assert summary["score_replayed"] == pytest.approx(summary["score_recorded"], rel=1e-12)


def test_replan_with_another_config_gives_new_plans_and_kpis(recorded, tmp_path):
    summary = json.loads(
        ems(
            "replay",
            str(recorded / "bag"),
            "--feed",
            "optimizer",
            "--out",
            str(tmp_path),
            "--quiet",
            "--set",
            "switching_costs=false",
        ).stdout
    )
    assert summary["identical"] < summary["compared"] == HOURS - 1
    kpis = json.loads((tmp_path / "kpis.json").read_text())
    assert kpis["config"]["switching_costs"] is False and kpis["config"]["forecast"] == "replay"
    # without the ramping term the plans chase cost, and ramping gets worse
    rec = json.loads((recorded / "kpis.json").read_text())["kpis"]
    assert kpis["kpis"]["ramping"] > rec["ramping"]
    proc = ems(
        "replay",
        str(recorded / "bag"),
        "--feed",
        "optimizer",
        "--out",
        str(tmp_path / "x"),
        "--set",
        "v_f=3",
        check=False,
    )
    assert proc.returncode == 2 and "v_f: set by the bag" in proc.stderr


def test_open_loop_replay_into_another_forecaster(recorded, tmp_path, small_model):
    summary = json.loads(
        ems(
            "replay",
            str(recorded / "bag"),
            "--feed",
            "forecaster",
            "--out",
            str(tmp_path),
            "--quiet",
            "--set",
            "forecast=scenarios",
            "--set",
            "n_scenarios=8",
            "--set",
            f"model_path={small_model}",
        ).stdout
    )
    # the same point model on the recorded observations:
    # the same point forecasts, now with scenarios
    assert summary["mae_replayed"] == pytest.approx(summary["mae_recorded"], rel=1e-12)
    assert summary["es_recorded"] is None and summary["es_replayed"] > 0
    obs_old = [m.data for m in read_bag(recorded / "bag", ["/ems/observation"])]
    obs_new = [m.data for m in read_bag(tmp_path / "bag", ["/ems/observation"])]
    assert obs_new == obs_old  # republished exactly as recorded
    with Reader(tmp_path / "bag") as reader:  # and the new bag is a complete rosbag2 bag
        topics = [c.topic for c, _, _ in reader.messages()]
    assert topics.count("/ems/forecast") == HOURS - 1 and topics.count("/ems/metrics") == HOURS


def test_community_killed_with_sigkill_keeps_the_bag_up_to_the_kill(tmp_path, small_model):
    """A run's community process (the bag writer) is killed mid-run: its bag still holds every hour
    up to its last flush (at most ~1 s of hours lost), `ems run` resumes from it into bag_1, and
    `ems repair` and `ems metrics` read it."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ems_bringup.cli",
            "run",
            "--out",
            str(out),
            "--quiet",
            "--set",
            "start_step=100",
            "--set",
            "hours=1500",
            "--set",
            f"model_path={small_model}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
    )
    deadline = time.monotonic() + 180
    seen_before_kill = 0
    while time.monotonic() < deadline and proc.poll() is None:  # a few hundred hours in
        time.sleep(0.5)
        seen_before_kill = (
            sum(1 for _ in read_bag(out / "bag", ["/ems/observation"]))
            if (out / "bag").exists()
            else 0
        )
        if seen_before_kill >= 200:
            break
    pids = subprocess.run(
        ["pgrep", "-f", f"community_node.*{out}"], capture_output=True, text=True
    ).stdout.split()
    assert len(pids) == 1, "community_node not found"
    killed_at = time.monotonic()
    os.kill(int(pids[0]), signal.SIGKILL)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0 and "community_node exited with code -9" in err, err
    kpis = json.loads((out / "kpis.json").read_text())
    (restart,) = kpis["timings"]["restarts"]
    store = ems_typestore()
    steps = [
        int(store.deserialize_cdr(m.data, m.msgtype).step)
        for m in read_bag(out / "bag", ["/ems/observation"])
    ]
    assert len(steps) >= 200 and steps == list(range(101, 101 + len(steps)))
    assert len(steps) >= seen_before_kill  # everything flushed before the kill is still there
    # /clock had reached restart["hour"] when the kill was seen (if `ems` had heard /clock
    # by then): the hours after the last flush are lost
    rate = len(steps) / max(
        1e-3, killed_at - (deadline - 180)
    )  # hours per second of this run, at least
    if restart["hour"] is not None:
        lost = restart["hour"] - steps[-1]
        print(
            f"\nkilled at hour {restart['hour']}, bag up to {steps[-1]}: "
            f"{lost} hours lost ({rate:.0f} h/s)"
        )
        assert 0 <= lost <= 3.0 * rate + 10, (lost, rate)  # flush_s = 1
    assert (
        json.loads(ems("repair", str(out / "bag")).stdout)["repaired"] is False
    )  # ems run repaired it already
    with Reader(out / "bag") as reader:
        assert sum(1 for c, _, _ in reader.messages() if c.topic == "/ems/observation") == len(
            steps
        )
    res = json.loads(ems("metrics", str(out / "bag"), "--out", str(tmp_path / "m")).stdout)
    assert res["days"] >= 8 and res["score"] > 0


def test_both_readers_decode_every_message_as_published(recorded):
    """rosbags (raw CDR -> rclpy) and mcap + mcap-ros2-support (from the schemas in the file) agree
    on every message, and the observations are what the community simulated (timeseries.csv)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader

    from ems_core.contract import TOPICS

    with Reader(recorded / "bag") as reader:
        via_rosbags = [
            (c.topic, deserialize_message(raw, TOPICS[c.topic].msg_class()))
            for c, _, raw in reader.messages()
        ]
    via_mcap = []
    for file in sorted((recorded / "bag").glob("*.mcap")):
        with open(file, "rb") as f:
            via_mcap += [
                (ch.topic, m)
                for _, ch, _, m in make_reader(
                    f, decoder_factories=[DecoderFactory()]
                ).iter_decoded_messages(log_time_order=False)
            ]
    assert (
        len(via_rosbags) == len(via_mcap) == 5 * HOURS - 2
    )  # no plan or forecast at the last hour
    fields = {
        "/ems/observation": ("step", "soc_kwh", "net_consumption_kwh", "exogenous_values"),
        "/ems/plan": ("origin_step", "energy_kwh", "objective", "status"),
        "/ems/forecast": ("origin_step", "point", "weights"),
        "/ems/metrics": ("step", "names", "values"),
        "/clock": (),
    }
    for (t1, a), (t2, b) in zip(via_rosbags, via_mcap):
        assert t1 == t2
        for field in fields[t1]:
            assert list(np.atleast_1d(getattr(a, field))) == list(
                np.atleast_1d(getattr(b, field))
            ), (t1, field)
    ts = pd.read_csv(recorded / "timeseries.csv")
    soc = {int(m.step): list(m.soc_kwh) for t, m in via_rosbags if t == "/ems/observation"}
    for step, group in ts.groupby("step"):
        if step + 1 in soc:
            np.testing.assert_array_equal(group.soc_kwh.to_numpy(), soc[step + 1])
