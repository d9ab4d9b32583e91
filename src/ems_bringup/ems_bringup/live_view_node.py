"""The live view node: every /ems topic and /clock, as they happen, on a Foxglove WebSocket server.

Open Foxglove (app or browser), "Open connection" → ws://HOST:PORT, and the run's observations,
forecasts, plans and metrics appear with their ROS 2 schemas (ros2msg, CDR), stamped in sim time.
The node forwards the CDR bytes it receives (raw subscriptions): no decoding, no copies beyond one.
"""

from __future__ import annotations

import struct

import foxglove
from rclpy.node import Node

from ems_core.contract import SIM_TOPICS, TOPICS, subscription
from ems_core.node import spin
from ems_sim.bag import ems_typestore


class LiveViewNode(Node):
    """Forwards every /ems topic and /clock to a Foxglove WebSocket server as they arrive."""

    def __init__(self):
        super().__init__("live_view")
        p = self.declare_parameters("", [("live_host", "127.0.0.1"), ("live_port", 8765)])
        params = {x.name: x.value for x in p}
        store = ems_typestore()
        self.server = foxglove.start_server(
            name="ems", host=str(params["live_host"]), port=int(params["live_port"])
        )
        self.channels = {}
        self.sim_ns = 0
        for topic in SIM_TOPICS:
            msgtype = TOPICS[topic].msg_type
            schema = foxglove.Schema(
                name=msgtype,
                encoding="ros2msg",
                data=store.generate_msgdef(msgtype, ros_version=2)[0].encode(),
            )
            self.channels[topic] = foxglove.Channel(topic, message_encoding="cdr", schema=schema)
            subscription(self, topic, lambda raw, t=topic: self.forward(t, raw), raw=True)
        self.get_logger().info(
            f"Foxglove live view on ws://{params['live_host']}:{self.server.port}"
        )

    def forward(self, topic: str, raw: bytes) -> None:
        """Log at sim time: the message's own stamp (every EMS message and /clock starts with a
        builtin_interfaces/Time), or the newest /clock if that is later (a stamp not yet set).
        """
        sec, nanosec = struct.unpack_from(
            "<iI" if raw[1] == 1 else ">iI", raw, 4
        )  # after the CDR header
        stamp = sec * 1_000_000_000 + nanosec
        if topic == "/clock":
            self.sim_ns = max(self.sim_ns, stamp)
        self.channels[topic].log(bytes(raw), log_time=max(stamp, self.sim_ns))

    def destroy_node(self):
        """Stop the WebSocket server along with the node."""
        self.server.stop()
        super().destroy_node()


def main(args=None):
    """Run the live view node until shutdown."""
    spin(LiveViewNode, args)


if __name__ == "__main__":
    main()
