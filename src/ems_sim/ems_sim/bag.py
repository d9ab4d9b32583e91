"""rosbag2 bags with MCAP storage: zstd chunks, flushed every second, split into files by size.

Messages arrive already CDR-serialised (a node subscribes with ``raw=True``), so recording costs
one copy. Message definitions come from the installed ``ems_msgs`` package (the same .msg files
rosidl built), so the bag carries the schemas (encoding ros2msg) that Foxglove, PlotJuggler and
``ros2 bag`` expect, and each topic's offered QoS lands in its MCAP channel metadata and in
metadata.yaml, as rosbag2 writes them.

A bag must survive its writer: the open chunk is flushed to the file at least every ``flush_s``
seconds of wall time and metadata.yaml is rewritten whenever a file is added, so after a SIGKILL
`read_bag` still reads every flushed chunk, and `repair_bag` rewrites the bag into one that every
rosbag2 reader opens (like ``ros2 bag reindex``).
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil
import struct
import threading
import time
from typing import Iterable, Iterator

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

EMS_MESSAGES = ("CommunityObservation", "ScenarioForecast", "BatteryPlan", "MetricsReport", "GatewayEvent")

# topic -> (message type, transient-local?) — DESIGN.md section 3.
EMS_TOPICS = {
    "/clock": ("rosgraph_msgs/msg/Clock", False),
    "/ems/observation": ("ems_msgs/msg/CommunityObservation", False),
    "/ems/forecast": ("ems_msgs/msg/ScenarioForecast", True),
    "/ems/plan": ("ems_msgs/msg/BatteryPlan", True),
    "/ems/metrics": ("ems_msgs/msg/MetricsReport", False),
    "/ems/gateway/event": ("ems_msgs/msg/GatewayEvent", False),
}
SIM_TOPICS = ("/clock", "/ems/observation", "/ems/forecast", "/ems/plan", "/ems/metrics")
BAG_VERSION = 9  # rosbag2's metadata version of Jazzy


def ems_msg_folder() -> pathlib.Path:
    from ament_index_python.packages import get_package_share_directory

    return pathlib.Path(get_package_share_directory("ems_msgs")) / "msg"


def ems_typestore(msg_folder: pathlib.Path | None = None):
    """A Jazzy typestore that also knows the ems_msgs types."""
    folder = msg_folder or ems_msg_folder()
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in EMS_MESSAGES:
        path = folder / f"{name}.msg"
        if path.exists():
            types.update(get_types_from_msg(path.read_text(), f"ems_msgs/msg/{name}"))
    store.register(types)
    return store


def qos_profile(transient_local: bool, depth: int = 100) -> Qos:
    zero = QosTime(0, 0)
    return Qos(
        QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        zero, zero, QosLiveliness.AUTOMATIC, zero, False,
    )


@dataclasses.dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


@dataclasses.dataclass
class _FileStats:
    path: str
    message_count: int = 0
    start_ns: int | None = None
    end_ns: int = 0

    def add(self, timestamp_ns: int) -> None:
        self.message_count += 1
        self.start_ns = timestamp_ns if self.start_ns is None else min(self.start_ns, timestamp_ns)
        self.end_ns = max(self.end_ns, timestamp_ns)


class BagRecorder:
    """Write CDR messages of ``topics`` to ``path`` (a new folder) as a rosbag2 MCAP bag.

    Files are ``<stem>_<i>.mcap``; a new one starts when the current one passes ``split_bytes``
    (0: never). ``custom_data`` (strings) goes to metadata.yaml: the recorder of a run puts the
    run's settings there, so a replay knows what it replays. Thread-safe: a node writes its own
    publications from its main loop and what it hears from executor callbacks.
    """

    def __init__(self, path: str | pathlib.Path, topics: Iterable[str] = SIM_TOPICS, split_bytes: int = 0,
                 flush_s: float = 1.0, chunk_bytes: int = 1 << 20, stem: str | None = None,
                 custom_data: dict[str, str] | None = None):
        self.path = pathlib.Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag: {self.path} already exists")
        unknown = [t for t in topics if t not in EMS_TOPICS]
        if unknown:
            raise ValueError(f"topics: unknown {unknown}; known: {', '.join(EMS_TOPICS)}")
        if split_bytes < 0 or flush_s <= 0:
            raise ValueError(f"split_bytes must be >= 0 and flush_s > 0, got {split_bytes}, {flush_s}")
        self.topics = list(topics)
        self.split_bytes, self.flush_s, self.chunk_bytes = int(split_bytes), float(flush_s), int(chunk_bytes)
        self.stem = stem or self.path.name
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        store = ems_typestore()
        self._types = {}
        for topic in self.topics:
            msgtype = EMS_TOPICS[topic][0]
            if msgtype not in self._types:
                self._types[msgtype] = (store.generate_msgdef(msgtype, ros_version=2)[0], store.hash_rihs01(msgtype))
        self.counts = dict.fromkeys(self.topics, 0)
        self.files: list[_FileStats] = []
        self.closed = False
        self._lock = threading.Lock()
        self.path.mkdir(parents=True)
        self._open_file()

    def _open_file(self) -> None:
        stats = _FileStats(f"{self.stem}_{len(self.files)}.mcap")
        self.files.append(stats)
        self._stream = open(self.path / stats.path, "wb")
        self._writer = Writer(self._stream, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="ems_sim.bag")
        schema_ids = {t: self._writer.register_schema(t, "ros2msg", d.encode()) for t, (d, _) in self._types.items()}
        self._channels = {}
        for topic in self.topics:
            msgtype, latched = EMS_TOPICS[topic]
            qos = yaml.safe_dump(dump_qos_v9([qos_profile(latched)]), sort_keys=False)
            self._channels[topic] = self._writer.register_channel(
                topic, "cdr", schema_ids[msgtype], metadata={"offered_qos_profiles": qos})
        self._writer.flush()
        self._last_flush = time.monotonic()
        self._write_metadata()

    def write(self, topic: str, timestamp_ns: int, cdr: bytes) -> None:
        with self._lock:
            if self.closed:
                raise ValueError(f"bag: {self.path} is closed")
            t = int(timestamp_ns)
            self._writer.add_message(self._channels[topic], log_time=t, data=bytes(cdr), publish_time=t)
            self.counts[topic] += 1
            self.files[-1].add(t)
            if self.split_bytes and self._stream.tell() >= self.split_bytes:
                self._finish_file()
                self._open_file()
            elif time.monotonic() - self._last_flush >= self.flush_s:
                self._writer.flush()
                self._last_flush = time.monotonic()

    def flush(self) -> None:
        with self._lock:
            if not self.closed:
                self._writer.flush()
                self._last_flush = time.monotonic()

    def _finish_file(self) -> None:
        self._writer.finish()
        self._stream.close()

    def close(self) -> None:
        with self._lock:
            if not self.closed:
                self._finish_file()
                self.closed = True
                self._write_metadata()

    def _write_metadata(self) -> None:
        write_metadata(self.path, self.files, [(t, EMS_TOPICS[t], self._types[EMS_TOPICS[t][0]][1], self.counts[t])
                                               for t in self.topics], self.custom_data)


def write_metadata(path: pathlib.Path, files: list[_FileStats], topics, custom_data: dict | None = None) -> None:
    """metadata.yaml as rosbag2 (version 9) writes it; atomically, so a crash leaves the old one."""
    starts = [f.start_ns for f in files if f.start_ns is not None]
    start = min(starts) if starts else 0
    end = max((f.end_ns for f in files), default=0)
    info = {
        "version": BAG_VERSION,
        "storage_identifier": "mcap",
        "relative_file_paths": [f.path for f in files],
        "duration": {"nanoseconds": max(0, end - start)},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(f.message_count for f in files),
        "topics_with_message_count": [
            {"topic_metadata": {"name": topic, "type": msgtype, "serialization_format": "cdr",
                                "offered_qos_profiles": dump_qos_v9([qos_profile(latched)]),
                                "type_description_hash": rihs01},
             "message_count": count}
            for topic, (msgtype, latched), rihs01, count in topics],
        "compression_format": "",
        "compression_mode": "",
        "files": [{"path": f.path, "starting_time": {"nanoseconds_since_epoch": f.start_ns or 0},
                   "duration": {"nanoseconds": max(0, f.end_ns - (f.start_ns or 0))},
                   "message_count": f.message_count} for f in files],
        "custom_data": custom_data or None,
        "ros_distro": "jazzy",
    }
    tmp = path / "metadata.yaml.tmp"
    tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
    os.replace(tmp, path / "metadata.yaml")


def bag_custom_data(path: str | pathlib.Path) -> dict[str, str]:
    """metadata.yaml's custom_data ({} if none)."""
    meta = pathlib.Path(path) / "metadata.yaml"
    if not meta.exists():
        return {}
    return yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"].get("custom_data") or {}


def bag_files(path: str | pathlib.Path) -> list[pathlib.Path]:
    """The bag's MCAP files in order: metadata.yaml's list, then any file it does not list yet."""
    path = pathlib.Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"bag: {path} is not a bag folder")
    listed = []
    meta = path / "metadata.yaml"
    if meta.exists():
        listed = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]["relative_file_paths"]
    extra = sorted((p.name for p in path.glob("*.mcap") if p.name not in listed), key=_file_index)
    return [path / name for name in [*listed, *extra] if (path / name).exists()]


def _file_index(name: str) -> tuple:
    stem = name.rsplit(".", 1)[0]
    tail = stem.rsplit("_", 1)[-1]
    return (int(tail), name) if tail.isdigit() else (-1, name)


def read_bag(path: str | pathlib.Path, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Every message of a bag in file order, also from files whose writer died (up to the last
    complete record: a truncated chunk is dropped)."""
    wanted = set(topics) if topics is not None else None
    for file in bag_files(path):
        for msg in _read_file(file):
            if wanted is None or msg.topic in wanted:
                yield msg


def _read_file(file: pathlib.Path) -> Iterator[BagMessage]:
    schemas, channels = {}, {}
    with open(file, "rb") as stream:
        records = StreamReader(stream).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, struct.error, ValueError):  # truncated by a crash
                return
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
            elif isinstance(record, Message) and record.channel_id in channels:
                topic, msgtype = channels[record.channel_id]
                yield BagMessage(topic, msgtype, record.log_time, bytes(record.data))


def is_complete(file: pathlib.Path) -> bool:
    """True when the file ends with its summary and footer (its writer closed it)."""
    try:
        with open(file, "rb") as f:
            return make_reader(f).get_summary() is not None
    except (McapError, EOFError, struct.error, ValueError):
        return False


def repair_bag(path: str | pathlib.Path) -> dict:
    """Rewrite a bag whose writer died into a complete one, keeping every readable message.

    Returns {"repaired": bool, "messages": n, "files": [...]}. A complete bag is left alone.
    """
    path = pathlib.Path(path)
    files = bag_files(path)
    if (path / "metadata.yaml").exists() and files and all(is_complete(f) for f in files):
        listed = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        if len(listed["relative_file_paths"]) == len(files):
            return {"repaired": False, "messages": listed["message_count"], "files": [f.name for f in files]}
    seen = {msg.topic for msg in read_bag(path)}
    topics = [t for t in EMS_TOPICS if t in seen] or list(SIM_TOPICS)
    split = max((f.stat().st_size for f in files), default=0)
    tmp = path.with_name(path.name + ".repairing")
    if tmp.exists():
        shutil.rmtree(tmp)
    stem = files[0].name.rsplit("_", 1)[0] if files else path.name
    recorder = BagRecorder(tmp, topics, split_bytes=split if len(files) > 1 else 0, stem=stem,
                           custom_data=bag_custom_data(path))
    n = 0
    for msg in read_bag(path):
        recorder.write(msg.topic, msg.log_time_ns, msg.data)
        n += 1
    recorder.close()
    shutil.rmtree(path)
    os.replace(tmp, path)
    return {"repaired": True, "messages": n, "files": [f.path for f in recorder.files]}
