"""rosbag2 bags with MCAP storage: zstd chunks, flushed every second, split into files by size.

Messages arrive already CDR-serialised (a node subscribes with ``raw=True``), so recording costs
one copy. Message definitions come from the installed ``ems_msgs`` package (the same .msg files
rosidl built), so the bag carries the schemas (encoding ros2msg) that Foxglove, PlotJuggler and
``ros2 bag`` expect. As rosbag2 (Jazzy) writes them, each channel's metadata holds the topic's
``offered_qos_profiles`` and ``topic_type_hash`` (the RIHS01 hash of the installed type
description, the one publishers announce), metadata.yaml the same per topic, and every file a
Metadata record "rosbag2" whose ``serialized_metadata`` is the bag's metadata in YAML (written
when the file opens and again when it closes; a reader takes the last).

Offered QoS: a channel opens on the first message of its topic, by when its publisher is known,
and takes the QoS profiles ``offered_qos`` gives for the topic: one per publisher, as
`offered_qos_of` reads them from a node's graph. DDS discovery carries no history and depth, so
other nodes' publishers are recorded as rosbag2 records them (history unknown, depth 0), the
node's own with the history and depth they were created with. Only when the graph knows no
publisher of the topic (or no source is given: offline tools, tests) does the channel take the
node's own QoS (``ems_core.contract``). The channels of topics that got no message open when the
file closes, so every complete file holds every topic.

A bag must survive its writer: the open chunk is flushed to the file at least every ``flush_s``
seconds of wall time and metadata.yaml is rewritten whenever a file or a topic is added, so
after a SIGKILL `read_bag` still reads every flushed chunk, and `repair_bag` rewrites the bag into
one that every rosbag2 reader opens (like ``ros2 bag reindex``), crash-safely: the repaired bag
is written beside the old one and swapped in by renames, and an interrupted repair is finished
or cleaned up by the next. Whether a path is a bag folder at all is decided in one place,
`open_bag_folder`, which every reader goes through and which raises `BagError` naming the path.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import json
import os
import pathlib
import shutil
import struct
import threading
import time
from typing import Callable, Iterable, Iterator, Mapping

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from rosbags.interfaces import Qos
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ems_core.contract import SIM_TOPICS, TOPICS

EMS_MESSAGES = (
    "CommunityObservation",
    "ScenarioForecast",
    "BatteryPlan",
    "MetricsReport",
    "GatewayEvent",
)

BAG_VERSION = 9  # rosbag2's metadata version of Jazzy


def ems_msg_folder() -> pathlib.Path:
    """The installed ems_msgs package's folder of .msg definitions."""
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


QOS_KEYS = (
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
)
MCAP_MAGIC = b"\x89MCAP0\r\n"


class BagError(ValueError):
    """A path that is not a readable bag folder; reads ``<path>: <why>``."""

    def __init__(self, path, why: str):
        super().__init__(f"{path}: {why}")
        self.path, self.why = str(path), why


class NotABagFolder(BagError):
    """A folder with no bag in it at all (no metadata.yaml, no .mcap file): maybe a run folder."""


def qos_dict(profile) -> dict:
    """One offered QoS profile as rosbag2 (metadata version 9) writes it: from an rclpy QoSProfile
    (what a node or its graph gives), a rosbags Qos, or such a dict (a recorded one).
    """
    if isinstance(profile, dict):
        missing = [k for k in QOS_KEYS if k not in profile]
        if missing:
            raise ValueError(f"offered_qos_profiles: a profile lacks {missing}")
        return {k: profile[k] for k in QOS_KEYS}
    if isinstance(profile, Qos):
        return dump_qos_v9([profile])[0]

    def duration(d) -> dict:  # rclpy Duration; Infinite (2**63 - 1 ns) is {9223372036, 854775807}
        sec, nsec = divmod(int(d.nanoseconds), 1_000_000_000)
        return {"sec": sec, "nsec": nsec}

    return {
        "history": profile.history.name.lower(),
        "depth": int(profile.depth),
        "reliability": profile.reliability.name.lower(),
        "durability": profile.durability.name.lower(),
        "deadline": duration(profile.deadline),
        "lifespan": duration(profile.lifespan),
        "liveliness": profile.liveliness.name.lower(),
        "liveliness_lease_duration": duration(profile.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(profile.avoid_ros_namespace_conventions),
    }


def offered_qos_of(node, topic: str) -> list:
    """The offered QoS (rclpy profiles) of each publisher of ``topic`` that ``node``'s graph knows.

    ``topic`` is the bag name ("/ems/plan"); in a namespaced node the graph name is the node's
    resolution of the relative name ("/site_a/ems/plan"), else the bag name itself. The graph has
    no history or depth (DDS discovery does not carry them): the node's own publishers get theirs
    back, the others' stay unknown, as rosbag2 records them.
    """
    from rclpy.qos import HistoryPolicy

    infos, name = [], topic
    for name in dict.fromkeys([node.resolve_topic_name(topic.lstrip("/")), topic]):
        infos = node.get_publishers_info_by_topic(name)
        if infos:
            break
    own = [p.qos_profile for p in node.publishers if p.topic_name == name]
    me = (node.get_name(), node.get_namespace())
    out = []
    for info in infos:
        qos = info.qos_profile
        mine = (info.node_name, info.node_namespace) == me
        if own and mine and qos.history == HistoryPolicy.UNKNOWN:
            same = [
                q
                for q in own
                if (q.reliability, q.durability) == (qos.reliability, qos.durability)
            ]
            local = (same or own)[0]
            own.remove(local)
            qos.history, qos.depth = local.history, local.depth
        out.append(qos)
    return out


def _default_qos(topic: str) -> dict:
    """The contract's QoS for a topic (ems_core.contract): where no publisher is known."""
    return qos_dict(TOPICS[topic].qos())


def type_hash(msgtype: str, store=None) -> str:
    """RIHS01 hash of a type: from its installed type description (share/<pkg>/msg/<Type>.json,
    which publishers announce), else computed by rosbags from the definition.
    """
    pkg, _, name = msgtype.partition("/msg/")
    try:
        from ament_index_python.packages import get_package_share_directory

        share = pathlib.Path(get_package_share_directory(pkg))
        doc = json.loads((share / "msg" / f"{name}.json").read_text())
        for entry in doc["type_hashes"]:
            if entry["type_name"] == msgtype:
                return str(entry["hash_string"])
    except (LookupError, OSError, ValueError, TypeError):  # not installed, no or a bad .json
        pass
    return (store or ems_typestore()).hash_rihs01(msgtype)


@dataclasses.dataclass(frozen=True)
class BagMessage:
    """One message read from a bag: its topic, type, log time and CDR bytes."""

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


QosSource = Mapping[str, list] | Callable[[str], list]


class BagRecorder:
    """Write CDR messages of ``topics`` to ``path`` (a new folder) as a rosbag2 MCAP bag.

    Files are ``<stem>_<i>.mcap``; a new one starts when the current one passes ``split_bytes``
    (0: never). ``custom_data`` (strings) goes to metadata.yaml: the recorder of a run puts the
    run's settings there, so a replay knows what it replays. ``offered_qos``: per topic the
    publishers' offered QoS profiles, a mapping or a function of the topic (asked when the topic's
    channel opens, e.g. ``lambda t: offered_qos_of(node, t)``). Thread-safe: a node writes its own
    publications from its main loop and what it hears from executor callbacks.
    """

    def __init__(
        self,
        path: str | pathlib.Path,
        topics: Iterable[str] = SIM_TOPICS,
        split_bytes: int = 0,
        flush_s: float = 1.0,
        chunk_bytes: int = 1 << 20,
        stem: str | None = None,
        custom_data: dict[str, str] | None = None,
        offered_qos: QosSource | None = None,
    ):
        self.path = pathlib.Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag: {self.path} already exists")
        unknown = [t for t in topics if t not in TOPICS]
        if unknown:
            raise ValueError(f"topics: unknown {unknown}; known: {', '.join(TOPICS)}")
        if split_bytes < 0 or flush_s <= 0:
            raise ValueError(
                f"split_bytes must be >= 0 and flush_s > 0, got {split_bytes}, {flush_s}"
            )
        self.topics = list(topics)
        self.split_bytes, self.flush_s, self.chunk_bytes = (
            int(split_bytes),
            float(flush_s),
            int(chunk_bytes),
        )
        self.stem = stem or self.path.name
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self._qos_source = offered_qos
        self.qos: dict[str, list[dict]] = {}  # topic -> offered profiles, fixed when first known
        store = ems_typestore()
        self._types = {}
        for topic in self.topics:
            msgtype = TOPICS[topic].msg_type
            if msgtype not in self._types:
                self._types[msgtype] = (
                    store.generate_msgdef(msgtype, ros_version=2)[0],
                    type_hash(msgtype, store),
                )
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
        self._writer = Writer(
            self._stream, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD
        )
        self._writer.start(profile="ros2", library="ems_sim.bag")
        self._schema_ids = {
            t: self._writer.register_schema(t, "ros2msg", d.encode())
            for t, (d, _) in self._types.items()
        }
        self._channels: dict[str, int] = {}  # opened on each topic's first message in this file
        self._add_rosbag2_record()
        self._writer.flush()
        self._last_flush = time.monotonic()
        self._write_metadata()

    def _resolve_qos(self, topic: str) -> list[dict]:
        source, profiles = self._qos_source, []
        try:
            if callable(source):
                profiles = list(source(topic) or [])
            elif source is not None:
                profiles = list(source.get(topic) or [])
            profiles = [qos_dict(p) for p in profiles]
        except Exception:  # noqa: BLE001 — a graph gone (shutdown), a bad profile: keep the bag
            profiles = []
        return profiles or [_default_qos(topic)]

    def _channel(self, topic: str) -> int:
        if topic in self._channels:
            return self._channels[topic]
        if topic not in self.counts:
            raise KeyError(f"topic: {topic} is not recorded (recording {', '.join(self.topics)})")
        new = topic not in self.qos
        if new:
            self.qos[topic] = self._resolve_qos(topic)
        msgtype = TOPICS[topic].msg_type
        self._channels[topic] = self._writer.register_channel(
            topic,
            "cdr",
            self._schema_ids[msgtype],
            metadata={
                "offered_qos_profiles": yaml.safe_dump(self.qos[topic], sort_keys=False),
                "topic_type_hash": self._types[msgtype][1],
            },
        )
        if new:
            self._write_metadata()
        return self._channels[topic]

    def write(self, topic: str, timestamp_ns: int, cdr: bytes) -> None:
        """Record one CDR message on ``topic``, starting a new file past ``split_bytes``."""
        with self._lock:
            if self.closed:
                raise ValueError(f"bag: {self.path} is closed")
            t = int(timestamp_ns)
            channel = self._channel(topic)
            self._writer.add_message(channel, log_time=t, data=bytes(cdr), publish_time=t)
            self.counts[topic] += 1
            self.files[-1].add(t)
            if self.split_bytes and self._stream.tell() >= self.split_bytes:
                self._finish_file()
                self._open_file()
            elif time.monotonic() - self._last_flush >= self.flush_s:
                self._writer.flush()
                self._last_flush = time.monotonic()

    def flush(self) -> None:
        """Flush the current file's buffered messages to disk (no-op once closed)."""
        with self._lock:
            if not self.closed:
                self._writer.flush()
                self._last_flush = time.monotonic()

    def _finish_file(self) -> None:
        for topic in self.topics:  # every topic in every complete file, also one without messages
            self._channel(topic)
        self._writer.flush()
        self._add_rosbag2_record()
        self._writer.finish()
        self._stream.close()

    def close(self) -> None:
        """Finish the current file and write the final metadata.yaml; later calls do nothing."""
        with self._lock:
            if not self.closed:
                self._finish_file()
                self.closed = True
                self._write_metadata()

    def _info(self) -> dict:
        topics = [
            (
                t,
                TOPICS[t].msg_type,
                self.qos[t],
                self._types[TOPICS[t].msg_type][1],
                self.counts[t],
            )
            for t in self.topics
            if t in self.qos
        ]
        return bag_info(self.files, topics, self.custom_data)

    def _add_rosbag2_record(self) -> None:
        """The Metadata record rosbag2's MCAP storage writes (update_metadata): the metadata."""
        text = yaml.safe_dump(self._info(), sort_keys=False)
        self._writer.add_metadata("rosbag2", {"serialized_metadata": text})

    def _write_metadata(self) -> None:
        write_metadata(self.path, self._info())


def bag_info(files: list[_FileStats], topics, custom_data: dict | None = None) -> dict:
    """rosbag2_bagfile_information (version 9) of the files and of (topic, type, offered QoS
    profiles, type hash, message count) per topic, in rosbag2's key order.
    """
    starts = [f.start_ns for f in files if f.start_ns is not None]
    start = min(starts) if starts else 0
    end = max((f.end_ns for f in files), default=0)
    return {
        "version": BAG_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": max(0, end - start)},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(f.message_count for f in files),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": topic,
                    "type": msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": qos,
                    "type_description_hash": rihs01,
                },
                "message_count": count,
            }
            for topic, msgtype, qos, rihs01, count in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f.path for f in files],
        "files": [
            {
                "path": f.path,
                "starting_time": {"nanoseconds_since_epoch": f.start_ns or 0},
                "duration": {"nanoseconds": max(0, f.end_ns - (f.start_ns or 0))},
                "message_count": f.message_count,
            }
            for f in files
        ],
        "custom_data": custom_data or None,
        "ros_distro": "jazzy",
    }


def write_metadata(path: pathlib.Path, info: dict) -> None:
    """metadata.yaml as rosbag2 writes it; atomically, so a crash leaves the old one."""
    tmp = path / "metadata.yaml.tmp"
    tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
    os.replace(tmp, path / "metadata.yaml")


def read_info(path):
    """A bag folder's metadata.yaml as a dict (None when it has none)."""
    return _read_info(path)


def _read_info(path: pathlib.Path) -> dict | None:
    """metadata.yaml's rosbag2_bagfile_information (None without one); BagError if unreadable."""
    meta = path / "metadata.yaml"
    try:
        text = meta.read_text()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise BagError(meta, f"cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        doc = yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError) as exc:
        raise BagError(meta, f"not valid YAML ({' '.join(str(exc).split())})") from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    listed = info.get("relative_file_paths", []) if isinstance(info, dict) else None
    if not isinstance(listed, list) or not all(isinstance(f, str) for f in listed):
        raise BagError(
            meta,
            "not rosbag2 metadata (needs rosbag2_bagfile_information with relative_file_paths)",
        )
    if not isinstance(info.get("custom_data") or {}, dict):
        raise BagError(meta, "custom_data: not a mapping")
    return info


def _listing(path) -> tuple[pathlib.Path, dict | None, list[pathlib.Path]]:
    """(folder, metadata info, MCAP files in order) of a bag folder, every check made; BagError."""
    path = pathlib.Path(path)
    if not path.exists():
        raise BagError(path, "does not exist")
    if not path.is_dir():
        raise BagError(path, "is not a folder")
    info = _read_info(path)
    listed = info.get("relative_file_paths", []) if info else []
    extra = sorted((p.name for p in path.glob("*.mcap") if p.name not in listed), key=_file_index)
    if info is None and not extra:
        raise NotABagFolder(path, "not a bag folder (no metadata.yaml, no .mcap file)")
    files = [path / name for name in [*listed, *extra] if (path / name).exists()]
    for file in files:
        try:
            with open(file, "rb") as f:
                head = f.read(len(MCAP_MAGIC))
        except OSError as exc:
            raise BagError(file, f"cannot read ({exc.strerror or exc})") from None
        if not MCAP_MAGIC.startswith(head):  # a prefix (even empty): its writer barely began
            raise BagError(file, "not an MCAP file")
    return path, info, files


def open_bag_folder(path: str | pathlib.Path) -> pathlib.Path:
    """``path`` if it is a bag folder every reader here can read: it exists, is a folder, holds a
    readable rosbag2 metadata.yaml or .mcap files, and each of those starts as an MCAP file (a
    file cut short by a crash still reads). Raises BagError naming the path and what is wrong.
    """
    return _listing(path)[0]


def bag_custom_data(path: str | pathlib.Path) -> dict[str, str]:
    """metadata.yaml's custom_data ({} if none)."""
    info = _listing(path)[1]
    return dict((info or {}).get("custom_data") or {})


def bag_files(path: str | pathlib.Path) -> list[pathlib.Path]:
    """The bag's MCAP files in order: metadata.yaml's list, then any file it does not list yet."""
    return _listing(path)[2]


def _file_index(name: str) -> tuple:
    stem = name.rsplit(".", 1)[0]
    tail = stem.rsplit("_", 1)[-1]
    return (int(tail), name) if tail.isdigit() else (-1, name)


def read_bag(
    path: str | pathlib.Path, topics: Iterable[str] | None = None
) -> Iterator[BagMessage]:
    """Every message of a bag in file order, also from files whose writer died (up to the last
    complete record: a truncated chunk is dropped).
    """
    wanted = set(topics) if topics is not None else None
    for file in bag_files(path):
        for msg in _read_file(file):
            if wanted is None or msg.topic in wanted:
                yield msg


def _read_file(file: pathlib.Path, channel_metadata: dict | None = None) -> Iterator[BagMessage]:
    """The file's messages; ``channel_metadata`` (if given) gets each topic's channel metadata."""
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
                if channel_metadata is not None:
                    channel_metadata.setdefault(record.topic, dict(record.metadata))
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


def _complete_info(path: pathlib.Path) -> dict | None:
    """metadata.yaml's info if the bag is complete (every file closed and listed), else None."""
    try:
        _, info, files = _listing(path)
    except BagError:
        return None
    listed = len(info["relative_file_paths"]) if info else 0
    if files and listed == len(files) and all(is_complete(f) for f in files):
        return info
    return None


def _exchange(a: pathlib.Path, b: pathlib.Path) -> bool:
    """Swap two paths in one atomic step (Linux renameat2 RENAME_EXCHANGE); False where the
    kernel or file system cannot.
    """
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError, TypeError):
        return False
    renameat2.argtypes = [
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    ]
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


def _swap_in(path: pathlib.Path, new: pathlib.Path, old: pathlib.Path) -> None:
    """Put the bag at ``new`` at ``path``, the bag that was there at ``old`` (then removable)."""
    if _exchange(new, path):  # at every instant one complete bag or the other is at the path
        os.replace(new, old)
        return
    os.replace(path, old)  # no exchange: two renames, and a moment without a bag at the path
    try:
        os.replace(new, path)
    except BaseException:
        if not path.exists():
            os.replace(old, path)  # back: the next repair finishes the swap
        raise


def _finish_interrupted_repair(path: pathlib.Path, new: pathlib.Path, old: pathlib.Path) -> bool:
    """Finish or clean up what an interrupted repair left beside ``path``; True if it put a
    repaired bag in place.
    """
    done = False
    if not path.exists() and new.exists():  # killed between the two renames
        os.replace(new, path)
        done = True
    if not path.exists() and old.exists():
        os.replace(old, path)
    if new.exists():
        if _complete_info(path) is not None:  # swapped already: the name holds the old bag
            shutil.rmtree(new)
        else:  # the repaired bag was complete but not yet in place
            _swap_in(path, new, old)
            done = True
    if old.exists():
        shutil.rmtree(old)
    return done


def _recorded_qos(metadata: dict) -> list:
    """A channel's recorded offered_qos_profiles ([] if absent or unreadable)."""
    try:
        profiles = yaml.safe_load(metadata.get("offered_qos_profiles") or "[]")
        return [qos_dict(p) for p in profiles] if isinstance(profiles, list) else []
    except (yaml.YAMLError, ValueError, TypeError):
        return []


def repair_bag(path: str | pathlib.Path) -> dict:
    """Rewrite a bag whose writer died into a complete one, keeping every readable message and
    each topic's recorded QoS.

    Crash-safe: the new bag is written to ``<bag>.repairing``, renamed ``<bag>.repaired`` once
    complete, then swapped in (``<bag>.repair-old`` holds the old bag until the new one is in
    place); a repair killed at any step leaves a bag that reads in full at the path, and the next
    call finishes or cleans up. Returns {"repaired": bool, "messages": n, "files": [...]}; a
    complete bag is left alone. BagError if the path is no bag folder.
    """
    path = pathlib.Path(path)
    tmp, new, old = (
        path.with_name(path.name + suffix) for suffix in (".repairing", ".repaired", ".repair-old")
    )
    if tmp.exists():  # an interrupted write: never complete
        shutil.rmtree(tmp)
    finished = _finish_interrupted_repair(path, new, old)
    files = bag_files(path)
    info = _complete_info(path)
    if info is not None:
        return {
            "repaired": finished,
            "messages": info["message_count"],
            "files": [f.name for f in files],
        }
    recorded: dict[str, dict] = {}
    for file in files:
        for _ in _read_file(file, recorded):
            pass
    topics = [t for t in TOPICS if t in recorded] or list(SIM_TOPICS)
    split = max((f.stat().st_size for f in files), default=0)
    stem = files[0].name.rsplit("_", 1)[0] if files else path.name
    recorder = BagRecorder(
        tmp,
        topics,
        split_bytes=split if len(files) > 1 else 0,
        stem=stem,
        custom_data=bag_custom_data(path),
        offered_qos={t: _recorded_qos(m) for t, m in recorded.items()},
    )
    n = 0
    for msg in read_bag(path):
        recorder.write(msg.topic, msg.log_time_ns, msg.data)
        n += 1
    recorder.close()
    os.replace(tmp, new)  # complete: its name says so
    _swap_in(path, new, old)
    shutil.rmtree(old)
    return {"repaired": True, "messages": n, "files": [f.path for f in recorder.files]}
