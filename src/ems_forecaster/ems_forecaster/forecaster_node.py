"""The forecaster node: turns observations into forecasts on the revision schedule."""
from __future__ import annotations

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile

from ems_msgs.msg import CommunityObservation, ScenarioForecast

from .factory import make_forecast_service

# DESIGN.md section 3: reliable, keep-last; the latest forecast and plan transient-local.
STREAM = QoSProfile(depth=100)
LATCHED = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def forecast_msg(fc, building_ids, stamp) -> ScenarioForecast:
    m = ScenarioForecast()
    m.stamp = stamp
    m.origin_step = fc.origin_step
    m.horizon = fc.horizon
    m.next_origin_step = fc.next_origin_step
    m.n_scenarios = fc.scenarios.shape[0]
    m.building_ids = list(building_ids)
    m.point = fc.point.ravel().tolist()
    m.scenarios = fc.scenarios.ravel().tolist()
    m.weights = fc.weights.tolist()
    m.method = fc.method
    return m


class ForecasterNode(Node):
    def __init__(self):
        super().__init__("forecaster")
        p = self.declare_parameters("", [
            ("phase", "3"), ("buildings", ""), ("start_step", 0), ("v_f", 1), ("horizon", 24),
            ("forecast", "point"), ("generator", "gaussian_proportional"), ("n_scenarios", 75),
            ("seed", 0), ("model_path", ""), ("revision_blend", 0.0), ("replay_bag", ""),
        ])
        self.service = make_forecast_service({x.name: x.value for x in p})
        self.building_ids = None
        self.pub = self.create_publisher(ScenarioForecast, "/ems/forecast", LATCHED)
        self.create_subscription(CommunityObservation, "/ems/observation", self.on_observation, STREAM)

    def on_observation(self, msg: CommunityObservation) -> None:
        if msg.done:
            return
        try:
            fc = self.service.on_observation(msg.step, np.asarray(msg.non_shiftable_load_kwh),
                                             np.asarray(msg.solar_generation_kwh), np.asarray(msg.exogenous_values))
        except ValueError as exc:
            self.get_logger().error(f"observation {msg.step} rejected: {exc}")
            return
        if fc is not None:
            self.pub.publish(forecast_msg(fc, msg.building_ids, msg.stamp))


def main(args=None):
    rclpy.init(args=args)
    node = ForecasterNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
