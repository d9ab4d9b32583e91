"""The metrics node: MAE, MAC, ES, SDC and the CityLearn KPIs, published every hour."""
from __future__ import annotations

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile

from ems_msgs.msg import CommunityObservation, MetricsReport, ScenarioForecast

from .service import MetricsService

# DESIGN.md section 3: reliable, keep-last; the latest forecast and plan transient-local.
STREAM = QoSProfile(depth=100)
LATCHED = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class MetricsNode(Node):
    def __init__(self):
        super().__init__("metrics")
        p = self.declare_parameters("", [("horizon", 24), ("start_step", 0), ("hours", 8760)])
        params = {x.name: x.value for x in p}
        self.service = MetricsService(params["horizon"], end_step=params["start_step"] + params["hours"])
        self.pub = self.create_publisher(MetricsReport, "/ems/metrics", STREAM)
        self.create_subscription(ScenarioForecast, "/ems/forecast", self.on_forecast, LATCHED)
        # Join the lock-step only once the forecaster is in view: the community starts when it sees
        # all observation subscribers, and then no forecast of the run can pass this node by.
        # (a steady-clock timer: with use_sim_time a ROS-time timer would wait for /clock, i.e. forever)
        self._join_timer = self.create_timer(0.05, self._join_when_forecaster_visible,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _join_when_forecaster_visible(self) -> None:
        if self.count_publishers("/ems/forecast") >= 1:
            self.destroy_timer(self._join_timer)
            self.create_subscription(CommunityObservation, "/ems/observation", self.on_observation, STREAM)

    def on_observation(self, msg: CommunityObservation) -> None:
        try:
            report = self.service.on_observation_msg(msg)
        except ValueError as exc:
            self.get_logger().error(f"observation {msg.step} rejected: {exc}")
            report = self.service.report()
        out = MetricsReport(step=msg.step, names=list(report), values=[float(v) for v in report.values()])
        out.stamp = msg.stamp
        self.pub.publish(out)

    def on_forecast(self, msg: ScenarioForecast) -> None:
        try:
            self.service.on_forecast_msg(msg)
        except ValueError as exc:
            self.get_logger().error(f"forecast {msg.origin_step} rejected: {exc}")


def main(args=None):
    rclpy.init(args=args)
    node = MetricsNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
