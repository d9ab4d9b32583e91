"""Bags round-trip: rclpy CDR in, rosbags and the mcap readers out, QoS and schemas on file."""
import numpy as np
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader

from ems_msgs.msg import BatteryPlan
from rosgraph_msgs.msg import Clock
from ems_sim.bag import BagRecorder, read_bag, repair_bag


def test_round_trip(tmp_path):
    bag = tmp_path / "bag"
    rec = BagRecorder(bag)
    plans = []
    for k in range(3):
        m = BatteryPlan(origin_step=k, horizon=2, commit_steps=1, building_ids=["Building_11"],
                        energy_kwh=[0.1 * k, -1.0], soc_kwh=[1.0, 0.5], objective=1.5, solver="ipopt",
                        status="optimal")
        plans.append(m)
        rec.write("/ems/plan", k * 3_600_000_000_000, serialize_message(m))
        c = Clock(); c.clock.sec = 3600 * k
        rec.write("/clock", k * 3_600_000_000_000, serialize_message(c))
    rec.close()

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["message_count"] == 6
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}
    assert topics["/ems/plan"]["type"] == "ems_msgs/msg/BatteryPlan"
    assert topics["/ems/plan"]["offered_qos_profiles"][0]["durability"] == "transient_local"

    with Reader(bag) as reader:
        got = [deserialize_message(raw, BatteryPlan) for conn, _, raw in reader.messages()
               if conn.topic == "/ems/plan"]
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
    plan = serialize_message(BatteryPlan(energy_kwh=[0.5] * 168, soc_kwh=[1.0] * 168, status="optimal"))

    def writer(topic, payload, n):
        for k in range(n):
            rec.write(topic, k, payload)

    threads = [threading.Thread(target=writer, args=("/ems/plan", plan, 3000)),
               threading.Thread(target=writer, args=("/clock", serialize_message(Clock()), 3000))]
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
    return [serialize_message(BatteryPlan(origin_step=k, energy_kwh=rng.normal(size=size).tolist(),
                                          soc_kwh=[1.0] * size, status="optimal")) for k in range(n)]


def test_chunks_are_zstd_and_channels_carry_their_qos(tmp_path):
    rec = BagRecorder(tmp_path / "bag")
    for k, raw in enumerate(plan_messages(50)):
        rec.write("/ems/plan", k, raw)
    rec.close()
    with open(next((tmp_path / "bag").glob("*.mcap")), "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {"/clock", "/ems/observation", "/ems/forecast", "/ems/plan", "/ems/metrics"}
    qos = yaml.safe_load(channels["/ems/plan"].metadata["offered_qos_profiles"])
    assert qos[0]["durability"] == "transient_local" and qos[0]["reliability"] == "reliable"
    assert yaml.safe_load(channels["/clock"].metadata["offered_qos_profiles"])[0]["durability"] == "volatile"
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
    rec.write("/ems/plan", k, serialize_message(BatteryPlan(origin_step=k, energy_kwh=[0.5] * 168, status="optimal")))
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
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(bag)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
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
