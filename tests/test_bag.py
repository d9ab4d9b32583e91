"""Bags round-trip: rclpy CDR in, rosbags and the mcap readers out, QoS and schemas on file."""
import numpy as np
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader

from ems_msgs.msg import BatteryPlan
from rosgraph_msgs.msg import Clock
from ems_sim.bag import BagRecorder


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
