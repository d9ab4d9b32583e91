"""The metrics node: MAE, MAC, ES, SDC and the CityLearn KPIs, published every hour."""

from __future__ import annotations

from rclpy.node import Node

from ems_core import settings
from ems_core.contract import FORECAST, METRICS, OBSERVATION, publisher, subscription
from ems_core.node import join_when_matched, spin
from ems_msgs.msg import CommunityObservation, MetricsReport, ScenarioForecast
from ems_site.source import of_params

from .service import MetricsService


class MetricsNode(Node):
    """ROS node around a MetricsService: feeds it observations and forecasts, publishes reports."""

    def __init__(self, **node_options):
        super().__init__("metrics", **node_options)
        params = settings.declare(self, (*settings.DATA_KEYS, "horizon", "start_step", "hours"))
        end = params["start_step"] + params["hours"]
        # the data's step, load-factor windows and export price
        self.service = MetricsService.for_data(params["horizon"], end, of_params(params))
        self.pub = publisher(self, METRICS.name)
        # Join the lock-step only once the forecaster is matched: the community starts when it sees
        # all observation subscribers, and then no forecast of the run can pass this node by.
        join_when_matched(
            self,
            FORECAST.name,
            self.on_forecast,
            lambda: subscription(self, OBSERVATION.name, self.on_observation),
        )

    def on_observation(self, msg: CommunityObservation) -> None:
        """Feed an observation and publish the metrics report it brings."""
        try:
            report = self.service.on_observation_msg(msg)
        except ValueError as exc:
            self.get_logger().error(f"observation {msg.step} rejected: {exc}")
            report = self.service.report()
        out = MetricsReport(
            step=msg.step, names=list(report), values=[float(v) for v in report.values()]
        )
        out.stamp = msg.stamp
        self.pub.publish(out)

    def on_forecast(self, msg: ScenarioForecast) -> None:
        """Feed a forecast; a malformed one is logged and skipped."""
        try:
            self.service.on_forecast_msg(msg)
        except ValueError as exc:
            self.get_logger().error(f"forecast {msg.origin_step} rejected: {exc}")


def main(args=None):
    """Entry point: spin the metrics node."""
    spin(MetricsNode, args)


if __name__ == "__main__":
    main()
