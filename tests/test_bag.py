"""Bags round-trip: rclpy CDR in, rosbags and the mcap readers out, QoS and schemas on file."""

import numpy as np
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock

from ems_msgs.msg import BatteryPlan
from ems_sim.bag import BagRecorder, read_bag, repair_bag


def test_round_trip(tmp_path):
    bag = tmp_path / "bag"
    rec = BagRecorder(bag)
    plans = []
    for k in range(3):
        m = BatteryPlan(
            origin_step=k,
            horizon=2,
            commit_steps=1,
            building_ids=["Building_11"],
            energy_kwh=[0.1 * k, -1.0],
            soc_kwh=[1.0, 0.5],
            objective=1.5,
            solver="ipopt",
            status="optimal",
        )
        plans.append(m)
        rec.write("/ems/plan", k * 3_600_000_000_000, serialize_message(m))
        c = Clock()
        c.clock.sec = 3600 * k
        rec.write("/clock", k * 3_600_000_000_000, serialize_message(c))
    rec.close()

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["message_count"] == 6
    topics = {
        t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]
    }
    assert topics["/ems/plan"]["type"] == "ems_msgs/msg/BatteryPlan"
    assert topics["/ems/plan"]["offered_qos_profiles"][0]["durability"] == "transient_local"

    with Reader(bag) as reader:
        got = [
            deserialize_message(raw, BatteryPlan)
            for conn, _, raw in reader.messages()
            if conn.topic == "/ems/plan"
        ]
    assert [list(g.energy_kwh) for g in got] == [list(p.energy_kwh) for p in plans]

    mcap_file = next(bag.glob("*.mcap"))
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        schemas = {s.name: s.data.decode() for s in reader.get_summary().schemas.values()}
        assert "float64[] energy_kwh" in schemas["ems_msgs/msg/BatteryPlan"]
        decoded = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/ems/plan"])]
    np.testing.assert_allclose(decoded[2].energy_kwh, [0.2, -1.0])


def test_concurrent_writers_keep_the_file_readable(tmp_path):
    """Two threads write at once (a node's loop and its executor): every message reads back."""
    import threading

    bag = tmp_path / "bag"
    rec = BagRecorder(bag)
    plan = serialize_message(
        BatteryPlan(energy_kwh=[0.5] * 168, soc_kwh=[1.0] * 168, status="optimal")
    )

    def writer(topic, payload, n):
        for k in range(n):
            rec.write(topic, k, payload)

    threads = [
        threading.Thread(target=writer, args=("/ems/plan", plan, 3000)),
        threading.Thread(target=writer, args=("/clock", serialize_message(Clock()), 3000)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    with open(next(bag.glob("*.mcap")), "rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    assert topics.count("/ems/plan") == 3000 and topics.count("/clock") == 3000


def plan_messages(n, size=168):
    rng = np.random.default_rng(0)  # random energies: zstd must not squeeze the files to nothing
    return [
        serialize_message(
            BatteryPlan(
                origin_step=k,
                energy_kwh=rng.normal(size=size).tolist(),
                soc_kwh=[1.0] * size,
                status="optimal",
            )
        )
        for k in range(n)
    ]


def test_chunks_are_zstd_and_channels_carry_their_qos(tmp_path):
    rec = BagRecorder(tmp_path / "bag")
    for k, raw in enumerate(plan_messages(50)):
        rec.write("/ems/plan", k, raw)
    rec.close()
    with open(next((tmp_path / "bag").glob("*.mcap")), "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {
        "/clock",
        "/ems/observation",
        "/ems/forecast",
        "/ems/plan",
        "/ems/metrics",
    }
    qos = yaml.safe_load(channels["/ems/plan"].metadata["offered_qos_profiles"])
    assert qos[0]["durability"] == "transient_local" and qos[0]["reliability"] == "reliable"
    assert (
        yaml.safe_load(channels["/clock"].metadata["offered_qos_profiles"])[0]["durability"]
        == "volatile"
    )
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}


def test_a_bag_splits_into_files_that_read_as_one(tmp_path):
    bag = tmp_path / "bag"
    rec = BagRecorder(bag, split_bytes=20_000, chunk_bytes=4_000)
    raws = plan_messages(300)
    for k, raw in enumerate(raws):
        rec.write("/ems/plan", k, raw)
    rec.close()
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert len(meta["relative_file_paths"]) >= 3
    assert sum(f["message_count"] for f in meta["files"]) == meta["message_count"] == 300
    with Reader(bag) as reader:
        got = [raw for _, _, raw in reader.messages()]
    assert got == raws
    assert [m.data for m in read_bag(bag)] == raws
    for file in bag.glob("*.mcap"):  # each file stands alone, with its schemas and channels
        with open(file, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            assert all(m.status == "optimal" for _, _, _, m in reader.iter_decoded_messages())


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 1.0))
def test_a_truncated_file_reads_a_prefix(tmp_path_factory, fraction):
    bag = tmp_path_factory.mktemp("t") / "bag"
    rec = BagRecorder(bag, chunk_bytes=3_000)
    raws = plan_messages(60)
    for k, raw in enumerate(raws):
        rec.write("/ems/plan", k, raw)
    rec.close()
    file = next(bag.glob("*.mcap"))
    data = file.read_bytes()
    file.write_bytes(data[: int(len(data) * fraction)])
    got = [m.data for m in read_bag(bag)]
    assert got == raws[: len(got)]
    if fraction > 0.9:
        assert len(got) >= 40


WRITER = """
import sys, time
from rclpy.serialization import serialize_message
from ems_msgs.msg import BatteryPlan
from ems_sim.bag import BagRecorder, read_bag, repair_bag
rec = BagRecorder(sys.argv[1], flush_s=0.2)
k = 0
while True:
    rec.write("/ems/plan", k, serialize_message(BatteryPlan(origin_step=k, \
energy_kwh=[0.5] * 168, status="optimal")))
    print(k, time.monotonic(), flush=True)
    k += 1
    time.sleep(0.005)
"""


def test_a_writer_killed_with_sigkill_loses_at_most_the_last_second(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    bag = tmp_path / "bag"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(bag)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    time.sleep(3.0)
    proc.send_signal(signal.SIGKILL)
    lines = proc.communicate()[0].split()
    proc.wait()
    written = int(lines[-2]) + 1 if len(lines) >= 2 else 0
    assert written > 100
    got = [deserialize_message(m.data, BatteryPlan).origin_step for m in read_bag(bag)]
    assert got == list(range(len(got)))
    # flush_s = 0.2: at most ~0.2 s (+ a write interval) of messages are lost
    per_second = written / 3.0
    assert written - len(got) <= 0.5 * per_second, (written, len(got))

    report = repair_bag(bag)
    assert report["repaired"] and report["messages"] == len(got)
    with Reader(bag) as reader:
        assert sum(1 for _ in reader.messages()) == len(got)
    assert repair_bag(bag)["repaired"] is False  # idempotent


# -- crash-safe repair, offered QoS from the graph, type hashes, the rosbag2 metadata record -----
import errno  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import pathlib  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

from ems_core.contract import TOPICS  # noqa: E402
from ems_sim import bag as bagmod  # noqa: E402

INFINITE = {"sec": 9223372036, "nsec": 854775807}  # rmw's infinite duration, as rosbag2 writes it


def crashed_bag(path, n=60):
    """A bag whose writer died: its file lacks the summary and footer (cut before them)."""
    rec = BagRecorder(path, chunk_bytes=3_000)
    for k, raw in enumerate(plan_messages(n)):
        rec.write("/ems/plan", k, raw)
    rec.close()
    file = next(path.glob("*.mcap"))
    data = file.read_bytes()
    file.write_bytes(data[: int(len(data) * 0.8)])
    got = [m.data for m in read_bag(path)]
    assert 0 < len(got) < n
    return got


def _failing_replace(match):
    real = os.replace

    def replace(src, dst, *args, **kwargs):
        if match(pathlib.Path(src), pathlib.Path(dst)):
            raise OSError(errno.EIO, "injected failure", str(dst))
        return real(src, dst, *args, **kwargs)

    return replace


def _failing_rmtree(suffix):
    real = shutil.rmtree

    def rmtree(path, *args, **kwargs):
        if str(path).endswith(suffix):
            raise OSError(errno.EIO, "injected failure", str(path))
        return real(path, *args, **kwargs)

    return rmtree


def _raise(*_args, **_kwargs):
    raise OSError(errno.EIO, "injected failure")


def _inject(monkeypatch, step, bag):
    """Make repair_bag fail at ``step``; returns whether the old bag is then still at the path."""
    if step == "writing the new bag":
        calls = iter(range(1000))
        real = BagRecorder.write
        monkeypatch.setattr(
            BagRecorder,
            "write",
            lambda self, *a: _raise() if next(calls) == 10 else real(self, *a),
        )
    elif step == "marking it complete":
        marking = _failing_replace(lambda s, d: d.name.endswith(".repaired"))
        monkeypatch.setattr(os, "replace", marking)
    elif step == "swapping":  # whether by an atomic exchange or by a rename onto the path
        monkeypatch.setattr(bagmod, "_exchange", _raise, raising=False)
        monkeypatch.setattr(os, "replace", _failing_replace(lambda s, d: d == bag))
    elif step == "removing the backup":
        monkeypatch.setattr(shutil, "rmtree", _failing_rmtree(".repair-old"))
    else:  # no atomic exchange on this file system: two renames
        monkeypatch.setattr(bagmod, "_exchange", lambda a, b: False, raising=False)
        if step == "moving the old bag aside":
            match = lambda s, d: d.name.endswith(".repair-old")  # noqa: E731
        elif step == "moving the new bag in":
            match = lambda s, d: d == bag and s.name.endswith(".repaired")  # noqa: E731
        else:  # killed between the renames: neither the move nor the rollback happens
            match = lambda s, d: d == bag  # noqa: E731
        monkeypatch.setattr(os, "replace", _failing_replace(match))


@pytest.mark.parametrize(
    "step",
    [
        "writing the new bag",
        "marking it complete",
        "swapping",
        "removing the backup",
        "moving the old bag aside",
        "moving the new bag in",
        "killed between the renames",
    ],
)
def test_repair_survives_a_failure_at_every_step(tmp_path, monkeypatch, step):
    """At every step of a repair the bag at the path reads in full (the old bag or the new one);
    the next repair finishes or cleans up what the interrupted one left."""
    bag = tmp_path / "bag"
    want = crashed_bag(bag)
    with monkeypatch.context() as patch:
        _inject(patch, step, bag)
        with pytest.raises(OSError, match="injected"):
            repair_bag(bag)
    if step == "killed between the renames":  # (no atomic exchange): the backup holds the bag
        assert not bag.exists() and [m.data for m in read_bag(tmp_path / "bag.repair-old")] == want
    else:
        assert [m.data for m in read_bag(bag)] == want
    report = repair_bag(bag)
    assert report["messages"] == len(want)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]  # no leftovers
    with Reader(bag) as reader:
        assert [raw for _, _, raw in reader.messages()] == want
    assert repair_bag(bag)["repaired"] is False


def test_repair_keeps_the_recorded_qos_and_refuses_what_is_no_bag(tmp_path):
    bag = tmp_path / "bag"
    crashed_bag(bag)
    before = _channels(next(bag.glob("*.mcap")), complete=False)
    repair_bag(bag)
    after = _channels(next(bag.glob("*.mcap")))
    assert after["/ems/plan"] == before["/ems/plan"]
    for bad in (tmp_path / "missing", tmp_path / "empty", tmp_path / "file"):
        if bad.name == "empty":
            bad.mkdir()
        elif bad.name == "file":
            bad.write_text("x")
        with pytest.raises(bagmod.BagError, match=str(bad)):
            repair_bag(bad)
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "garbage_0.mcap").write_bytes(os.urandom(300))
    with pytest.raises(bagmod.BagError, match="not an MCAP file"):
        repair_bag(garbage)
    assert (garbage / "garbage_0.mcap").stat().st_size == 300  # left as it was


def _channels(file, complete=True):
    """topic -> channel metadata of an MCAP file (from its records: also a file cut short)."""
    from mcap.records import Channel
    from mcap.stream_reader import StreamReader

    out = {}
    with open(file, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    out[record.topic] = dict(record.metadata)
        except Exception:
            assert not complete
    return out


def _fresh_domain(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", str(151 + os.getpid() % 70))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def _wait_for(condition, timeout_s=15.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_the_recorder_records_the_publishers_offered_qos(tmp_path, monkeypatch):
    """Own publishers with their history and depth; other nodes' as the graph offers them (history
    unknown, depth 0: DDS does not tell, as in rosbag2's bags), one profile per publisher, also
    for a publisher that appears after the recorder started; none at all: the node's QoS module."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from conftest import spinning_node
    from ems_core.contract import FORECAST, METRICS, PLAN
    from ems_sim.bag import offered_qos_of

    _fresh_domain(monkeypatch)
    bag = tmp_path / "bag"
    with spinning_node("community") as node:
        node.create_publisher(Clock, "/clock", QoSProfile(depth=10))
        rec = BagRecorder(bag, offered_qos=lambda topic: offered_qos_of(node, topic))
        with spinning_node("planner") as other:  # discovered only after the recorder opened
            other.create_publisher(BatteryPlan, "/ems/plan", PLAN.qos())
            other.create_publisher(
                BatteryPlan,
                "/ems/plan",
                QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT),
            )
            _wait_for(lambda: len(node.get_publishers_info_by_topic("/ems/plan")) == 2)
            rec.write("/clock", 1, serialize_message(Clock()))
            rec.write("/ems/plan", 2, serialize_message(BatteryPlan(status="optimal")))
            rec.close()
    channels = {
        t: yaml.safe_load(m["offered_qos_profiles"])
        for t, m in _channels(next(bag.glob("*.mcap"))).items()
    }
    assert channels["/clock"] == [
        {
            "history": "keep_last",
            "depth": 10,
            "reliability": "reliable",
            "durability": "volatile",
            "deadline": INFINITE,
            "lifespan": INFINITE,
            "liveliness": "automatic",
            "liveliness_lease_duration": INFINITE,
            "avoid_ros_namespace_conventions": False,
        }
    ]
    plan = sorted(channels["/ems/plan"], key=lambda q: q["reliability"])
    assert [(q["history"], q["depth"], q["reliability"], q["durability"]) for q in plan] == [
        ("unknown", 0, "best_effort", "volatile"),
        ("unknown", 0, "reliable", "transient_local"),
    ]
    for topic, fallback in (
        ("/ems/forecast", FORECAST.qos()),
        ("/ems/metrics", METRICS.qos()),
    ):  # no publisher
        (q,) = channels[topic]
        assert (q["depth"], q["durability"]) == (fallback.depth, fallback.durability.name.lower())
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    recorded = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
        for t in meta["topics_with_message_count"]
    }
    assert recorded == channels
    with Reader(bag) as reader:  # rosbags reads the profiles back
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert qos["/clock"][0].depth == 10 and len(qos["/ems/plan"]) == 2


def _installed_type_hash(msgtype):
    from ament_index_python.packages import get_package_share_directory

    pkg, _, name = msgtype.split("/")
    share = pathlib.Path(get_package_share_directory(pkg))
    doc = json.loads((share / "msg" / f"{name}.json").read_text())
    return next(h["hash_string"] for h in doc["type_hashes"] if h["type_name"] == msgtype)


def test_channels_and_metadata_carry_the_type_hash(tmp_path, monkeypatch):
    """topic_type_hash in every channel and type_description_hash in metadata.yaml: the installed
    type description's RIHS01 hash, the one a live publisher of the type announces."""
    from conftest import spinning_node
    from ems_msgs.msg import CommunityObservation, GatewayEvent, MetricsReport, ScenarioForecast

    _fresh_domain(monkeypatch)
    classes = {
        "/clock": Clock,
        "/ems/observation": CommunityObservation,
        "/ems/measurement": CommunityObservation,
        "/ems/forecast": ScenarioForecast,
        "/ems/plan": BatteryPlan,
        "/ems/metrics": MetricsReport,
        "/ems/gateway/event": GatewayEvent,
    }
    bag = tmp_path / "bag"
    rec = BagRecorder(bag, topics=list(TOPICS))
    for k, (topic, cls) in enumerate(classes.items()):
        rec.write(topic, k, serialize_message(cls()))
    rec.close()
    channels = _channels(next(bag.glob("*.mcap")))
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    in_yaml = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["type_description_hash"]
        for t in meta["topics_with_message_count"]
    }
    with spinning_node("announcer") as node:
        for topic, cls in classes.items():
            node.create_publisher(cls, topic, 10)
        live = {t: str(node.get_publishers_info_by_topic(t)[0].topic_type_hash) for t in classes}
    for topic, msgtype in ((n, t.msg_type) for n, t in TOPICS.items()):
        want = _installed_type_hash(msgtype)
        assert want.startswith("RIHS01_") and len(want) == 7 + 64
        assert channels[topic]["topic_type_hash"] == in_yaml[topic] == live[topic] == want, topic


def test_each_file_ends_with_the_rosbag2_metadata_record(tmp_path):
    """As rosbag2's MCAP storage: a Metadata record "rosbag2" whose serialized_metadata is the
    bag's metadata (as of that file) in YAML, written when the file opens and when it closes."""
    bag = tmp_path / "bag"
    rec = BagRecorder(bag, split_bytes=20_000, chunk_bytes=4_000, custom_data={"ems.phase": "3"})
    for k, raw in enumerate(plan_messages(300)):
        rec.write("/ems/plan", k, raw)
    rec.close()
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    files = meta["relative_file_paths"]
    assert len(files) >= 3
    for i, name in enumerate(files):
        with open(bag / name, "rb") as f:
            records = [m for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]
        assert len(records) == 2
        assert all(set(r.metadata) == {"serialized_metadata"} for r in records)
        opened, closed = (yaml.safe_load(r.metadata["serialized_metadata"]) for r in records)
        assert opened["relative_file_paths"] == files[: i + 1] and opened["ros_distro"] == "jazzy"
        assert closed["relative_file_paths"] == files[: i + 1]
        assert closed["files"][-1]["message_count"] == meta["files"][i]["message_count"]
        assert closed["version"] == 9 and closed["custom_data"] == {"ems.phase": "3"}
    assert closed == meta  # the last file's record is metadata.yaml


def test_a_graph_runs_bag_holds_the_publishers_qos(tmp_path, monkeypatch):
    """The community records its own publishers with their depth (/clock 10, not the table's 100)
    and the other nodes' as the graph offers them."""
    from conftest import ems

    _fresh_domain(monkeypatch)
    out = tmp_path / "run"
    ems(
        "run",
        "--out",
        str(out),
        "--quiet",
        "--set",
        "forecast=perfect",
        "--set",
        "hours=3",
        "--set",
        "start_step=100",
    )
    channels = {
        t: yaml.safe_load(m["offered_qos_profiles"])
        for t, m in _channels(next((out / "bag").glob("*.mcap"))).items()
    }
    assert [(q["history"], q["depth"]) for q in channels["/clock"]] == [("keep_last", 10)]
    observation = channels["/ems/observation"]
    assert [(q["history"], q["depth"]) for q in observation] == [("keep_last", 100)]
    (plan,) = channels["/ems/plan"]  # the optimiser's, as discovered
    assert (plan["history"], plan["durability"]) == ("unknown", "transient_local")
    assert plan["deadline"] == INFINITE
