"""The forecaster node: turns observations into forecasts on the revision schedule."""

from __future__ import annotations

import numpy as np
from rclpy.node import Node

from ems_core import settings
from ems_core.contract import (
    FORECAST,
    MEASUREMENT,
    OBSERVATION,
    float64_field,
    publisher,
    subscription,
)
from ems_core.node import spin
from ems_msgs.msg import CommunityObservation, ScenarioForecast

from .ahead import StepGate
from .factory import make_forecast_service


def forecast_msg(fc, building_ids, stamp) -> ScenarioForecast:
    """The ScenarioForecast message of an issued forecast, for these buildings and stamp."""
    m = ScenarioForecast()
    m.stamp = stamp
    m.origin_step = fc.origin_step
    m.horizon = fc.horizon
    m.next_origin_step = fc.next_origin_step
    m.n_scenarios = fc.scenarios.shape[0]
    m.building_ids = list(building_ids)
    m.point = float64_field(fc.point.ravel())
    m.scenarios = float64_field(fc.scenarios.ravel())
    m.weights = float64_field(fc.weights)
    m.method = fc.method
    return m


class ForecasterNode(Node):
    """The forecast service as a ROS node: observations in, forecasts out when it revises.

    It also reads the community's announcements of the next observation's measured inputs, and
    takes each step from whichever copy comes first (``StepGate``): with them, forecast k + 1 is
    made while the optimiser still solves hour k.
    """

    def __init__(self, **node_options):
        super().__init__("forecaster", **node_options)
        self.service = make_forecast_service(
            settings.declare(
                self,
                (
                    *settings.DATA_KEYS,
                    "start_step",
                    "v_f",
                    "horizon",
                    "forecast",
                    "generator",
                    "n_scenarios",
                    "scenario_spread",
                    "model_path",
                    "revision_blend",
                    "replay_bag",
                    *settings.CORRECTION_KEYS,
                ),
            ),
            on_reload=self.on_reload,
        )
        self.building_ids = None
        self.gate = StepGate()
        self.pub = publisher(self, FORECAST.name)
        subscription(self, OBSERVATION.name, lambda m: self.on_inputs(m, announced=False))
        subscription(self, MEASUREMENT.name, lambda m: self.on_inputs(m, announced=True))

    def on_reload(self, ok: bool, message: str) -> None:
        """The model file changed: reloaded (info), or refused and the old model kept (error)."""
        (self.get_logger().info if ok else self.get_logger().error)(f"model: {message}")

    def on_inputs(self, msg: CommunityObservation, announced: bool) -> None:
        """An observation or an announcement: forecast from each step the gate lets through."""
        if msg.done:
            return
        if not announced and self.gate.behind(msg.step):
            self.get_logger().error(
                f"observation {msg.step} rejected: step is before the last one taken "
                f"({self.gate.last})"
            )
        for taken in self.gate.offer(msg.step, msg, announced):
            self.on_observation(taken)

    def on_observation(self, msg: CommunityObservation) -> None:
        """Feed a step's inputs to the service, publish what it issues; log a rejected one."""
        try:
            fc = self.service.on_observation(
                msg.step,
                np.asarray(msg.non_shiftable_load_kwh),
                np.asarray(msg.solar_generation_kwh),
                np.asarray(msg.exogenous_values),
            )
        except ValueError as exc:
            self.get_logger().error(f"observation {msg.step} rejected: {exc}")
            return
        if fc is not None:
            self.pub.publish(forecast_msg(fc, msg.building_ids, msg.stamp))


def main(args=None):
    """Run the forecaster node until shutdown."""
    spin(ForecasterNode, args)


if __name__ == "__main__":
    main()
