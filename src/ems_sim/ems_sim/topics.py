"""The rclpy side of the EMS topics (DESIGN.md section 3): message classes and QoS.

Reliable, keep-last 100; the latest forecast and plan transient-local, so a node that (re)joins
gets them at once.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, QoSProfile
from rosgraph_msgs.msg import Clock

from ems_msgs.msg import BatteryPlan, CommunityObservation, MetricsReport, ScenarioForecast

from .bag import EMS_TOPICS

STREAM = QoSProfile(depth=100)
LATCHED = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL)
MSG_TYPES = {"/clock": Clock, "/ems/observation": CommunityObservation, "/ems/forecast": ScenarioForecast,
             "/ems/plan": BatteryPlan, "/ems/metrics": MetricsReport}


def qos_of(topic: str) -> QoSProfile:
    return LATCHED if EMS_TOPICS[topic][1] else STREAM
