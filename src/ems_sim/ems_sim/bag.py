"""rosbag2 bags with MCAP storage, written with ``rosbags`` (no rosbag2 on PyPI).

Messages arrive already CDR-serialised (a node subscribes with ``raw=True``), so recording costs
one copy. Message definitions come from the installed ``ems_msgs`` package (the same .msg files
rosidl built), so the bag carries the schemas that Foxglove, PlotJuggler and ``ros2 bag`` expect,
and each topic's offered QoS lands in metadata.yaml.
"""
from __future__ import annotations

import pathlib
import threading
from typing import Iterable

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

EMS_MESSAGES = ("CommunityObservation", "ScenarioForecast", "BatteryPlan", "MetricsReport")

# topic -> (message type, transient-local?) — DESIGN.md section 3.
EMS_TOPICS = {
    "/clock": ("rosgraph_msgs/msg/Clock", False),
    "/ems/observation": ("ems_msgs/msg/CommunityObservation", False),
    "/ems/forecast": ("ems_msgs/msg/ScenarioForecast", True),
    "/ems/plan": ("ems_msgs/msg/BatteryPlan", True),
    "/ems/metrics": ("ems_msgs/msg/MetricsReport", False),
}


def ems_msg_folder() -> pathlib.Path:
    from ament_index_python.packages import get_package_share_directory

    return pathlib.Path(get_package_share_directory("ems_msgs")) / "msg"


def ems_typestore(msg_folder: pathlib.Path | None = None):
    """A Jazzy typestore that also knows the ems_msgs types."""
    folder = msg_folder or ems_msg_folder()
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in EMS_MESSAGES:
        types.update(get_types_from_msg((folder / f"{name}.msg").read_text(), f"ems_msgs/msg/{name}"))
    store.register(types)
    return store


def qos_profile(transient_local: bool, depth: int = 100) -> Qos:
    zero = QosTime(0, 0)
    return Qos(
        QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        zero, zero, QosLiveliness.AUTOMATIC, zero, False,
    )


class BagRecorder:
    """Write CDR messages of the EMS topics to ``path`` (a new folder) as a rosbag2 MCAP bag.

    Thread-safe: a node writes its own publications from its main loop and what it hears from
    executor callbacks, and rosbags' writer interleaving two writes corrupts the chunk.
    """

    def __init__(self, path: str | pathlib.Path, topics: Iterable[str] = tuple(EMS_TOPICS)):
        self.path = pathlib.Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag: {self.path} already exists")
        self.typestore = ems_typestore()
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {}
        for topic in topics:
            msgtype, latched = EMS_TOPICS[topic]
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=self.typestore, offered_qos_profiles=[qos_profile(latched)]
            )
        self.counts = dict.fromkeys(self._connections, 0)
        self.closed = False
        self._lock = threading.Lock()

    def write(self, topic: str, timestamp_ns: int, cdr: bytes) -> None:
        with self._lock:
            if self.closed:
                raise ValueError(f"bag: {self.path} is closed")
            self._writer.write(self._connections[topic], int(timestamp_ns), bytes(cdr))
            self.counts[topic] += 1

    def close(self) -> None:
        with self._lock:
            if not self.closed:
                self._writer.close()
                self.closed = True
