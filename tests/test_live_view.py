"""The live view: a Foxglove WebSocket client (protocol foxglove.sdk.v1) connected to a running
graph sees every /ems topic advertised with its ROS 2 schema and receives CDR
messages that decode."""

import json
import os
import socket
import struct
import subprocess
import sys
import time

import pytest
import websocket
from rclpy.serialization import deserialize_message

from ems_msgs.msg import BatteryPlan

pytestmark = pytest.mark.graph


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def connect(port, deadline):
    while True:
        try:
            return websocket.create_connection(
                f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], timeout=2
            )
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_a_foxglove_client_watches_the_run(tmp_path):
    port = free_port()
    run = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ems_bringup.cli",
            "run",
            "--out",
            str(tmp_path / "run"),
            "--quiet",
            "--set",
            "forecast=perfect",
            "--set",
            "start_step=500",
            "--set",
            "hours=300",
            "--live",
            str(port),
            "--rate",
            "10",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
    )
    try:
        ws = connect(port, time.monotonic() + 60)
        channels, plans, stopped = {}, [], None
        # The server is up before the other nodes are: the first plan can take tens of seconds on a
        # loaded machine, so a quiet socket is waited on until the run ends or the deadline passes.
        deadline = time.monotonic() + 180
        while (
            len(plans) < 3 and time.monotonic() < deadline
        ):  # the run itself lasts ~30 s at 10 h/s
            try:
                frame = ws.recv()
            except websocket.WebSocketTimeoutException:
                if run.poll() is not None:
                    stopped = f"ems exited with {run.returncode} after {len(channels)} channels"
                    break
                continue
            except (
                websocket.WebSocketException,
                OSError,
            ) as exc:  # e.g. the run ended: reported below
                stopped = f"{type(exc).__name__}: {exc}"
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    new = {c["topic"]: c for c in msg["channels"]}
                    channels.update(new)
                    if "/ems/plan" in new:
                        ws.send(
                            json.dumps(
                                {
                                    "op": "subscribe",
                                    "subscriptions": [
                                        {"id": 1, "channelId": new["/ems/plan"]["id"]}
                                    ],
                                }
                            )
                        )
            elif (
                frame and frame[0] == 0x01
            ):  # message data: opcode, subscription id, log time, payload
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub_id == 1
                plans.append((log_time, deserialize_message(frame[13:], BatteryPlan)))
        ws.close()
    finally:
        _, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    assert len(plans) >= 3, (
        f"{len(plans)} plans before the socket stopped ({stopped}); ems said:\n{err[-3000:]}"
    )
    assert {"/clock", "/ems/observation", "/ems/forecast", "/ems/plan", "/ems/metrics"} <= set(
        channels
    )
    plan = channels["/ems/plan"]
    assert plan["encoding"] == "cdr" and plan["schemaName"] == "ems_msgs/msg/BatteryPlan"
    assert plan["schemaEncoding"] == "ros2msg" and "float64[] energy_kwh" in plan["schema"]
    assert len(plans) >= 3 and all(
        p.status == "optimal" and len(p.energy_kwh) == 7 * 24 for _, p in plans
    )
    # stamped in sim time: hour k of the run at k * 3600 s
    assert all(500 * 3600 * 10**9 <= t <= 700 * 3600 * 10**9 for t, _ in plans)
