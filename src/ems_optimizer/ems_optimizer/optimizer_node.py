"""The optimiser node: re-plans on the commitment schedule and publishes battery plans."""

from __future__ import annotations

import numpy as np
from rclpy.node import Node

from ems_core import settings
from ems_core.contract import (
    FORECAST,
    OBSERVATION,
    PLAN,
    float64_field,
    publisher,
    subscription,
)
from ems_core.node import join_when_matched, spin
from ems_core.status import SolveStatus
from ems_msgs.msg import BatteryPlan, CommunityObservation, ScenarioForecast

from .factory import make_planner
from .planner import EffectiveForecast, PlanningState


def effective_forecast(msg: ScenarioForecast) -> EffectiveForecast:
    """The forecast the message describes, or ValueError naming the field."""
    n, b, h = msg.n_scenarios, len(msg.building_ids), msg.horizon
    if min(n, b, h) < 1:
        raise ValueError(
            f"n_scenarios, building_ids, horizon: expected >= 1 each, got {n}, {b}, {h}"
        )
    if msg.next_origin_step <= msg.origin_step:
        raise ValueError(
            f"next_origin_step: {msg.next_origin_step} must follow origin_step {msg.origin_step}"
        )
    scenarios = np.asarray(msg.scenarios, float)
    if scenarios.size != n * b * h:
        raise ValueError(f"scenarios: expected {n}*{b}*{h} values, got {scenarios.size}")
    if not np.all(np.isfinite(scenarios)):
        raise ValueError("scenarios: non-finite value")
    weights = np.asarray(msg.weights, float)
    if weights.shape != (n,) or not np.all(np.isfinite(weights)) or np.any(weights <= 0):
        raise ValueError(f"weights: expected {n} finite values > 0, got {weights.tolist()[:5]}")
    if (
        abs(weights.sum() - 1.0) > 1e-6
    ):  # the objective is their weighted mean: not renormalised here
        raise ValueError(f"weights: expected to sum to 1, got {weights.sum():.9g}")
    return EffectiveForecast(
        msg.origin_step, msg.next_origin_step, scenarios.reshape(n, b, h), weights
    )


class OptimizerNode(Node):
    """ROS node around a Planner: turns observations and forecasts into published battery plans."""

    def __init__(self, **node_options):
        super().__init__("optimizer", **node_options)
        self.params = settings.declare(
            self,
            (
                "site",
                "start_step",
                "v_f",
                "v_o",
                "horizon",
                "switching_costs",
                "solver",
                "n_scenarios",
                "forecast",
                "model_efficiency",
                "peak_weight",
                "terminal_value",
                "plan_scenarios",
                "plant_iterations",
                "solve_budget_s",
                "adaptive_revision_kwh",
                "adaptive_max_v",
            ),
        )
        self.planner = None  # built at the first observation, when the community's size is known
        self.building_ids: list[str] = []
        self.pub = publisher(self, PLAN.name)
        self.early_forecasts: list[ScenarioForecast] = []
        # Join the lock-step only once the forecaster is matched: the community starts when it sees
        # all observation subscribers, and then no forecast of the run can pass this node by.
        join_when_matched(
            self,
            FORECAST.name,
            self.on_forecast,
            lambda: subscription(self, OBSERVATION.name, self.on_observation),
            latest=True,
        )

    def on_observation(self, msg: CommunityObservation) -> None:
        """Build the planner on the first observation, then plan the hour if it is due."""
        if msg.done:
            return
        if self.planner is None:
            self.building_ids = list(msg.building_ids)
            self.planner = make_planner(self.params, len(self.building_ids))
            for fc in self.early_forecasts:
                self.on_forecast(fc)
            self.early_forecasts.clear()
        try:
            self.publish(self.planner.on_state(PlanningState.from_observation(msg)))
        except ValueError as exc:
            self.get_logger().error(f"observation {msg.step} rejected: {exc}")
            self.publish_failure(msg.step, SolveStatus.REJECTED_OBSERVATION.with_detail(str(exc)))

    def on_forecast(self, msg: ScenarioForecast) -> None:
        """Hand a forecast to the planner, or hold it until the planner exists."""
        if self.planner is None:
            self.early_forecasts.append(msg)
            return
        try:
            if list(msg.building_ids) != self.building_ids:
                raise ValueError(
                    f"building_ids: {list(msg.building_ids)} differ from the community's"
                )
            self.publish(self.planner.on_forecast(effective_forecast(msg)))
        except ValueError as exc:
            self.get_logger().error(f"forecast {msg.origin_step} rejected: {exc}")

    def publish_failure(self, step: int, status: str) -> None:
        """Publish an empty plan for hour ``step`` carrying the failure ``status``."""
        m = BatteryPlan(
            origin_step=step,
            commit_steps=self.planner.v_o if self.planner else 1,
            status=status,
            solver=str(self.params["solver"]),
        )
        self.pub.publish(m)

    def publish(self, plan) -> None:
        """Publish a planner result as a BatteryPlan message; None publishes nothing."""
        if plan is None:
            return
        m = BatteryPlan()
        m.stamp = self.get_clock().now().to_msg()
        m.origin_step = plan.origin_step
        m.horizon = plan.energy_kwh.shape[1] if plan.ok else 0
        m.commit_steps = plan.commit_steps
        m.forecast_origin_step = plan.forecast_origin_step
        m.building_ids = self.building_ids
        m.energy_kwh = float64_field(plan.energy_kwh.ravel())
        m.soc_kwh = float64_field(plan.soc_kwh.ravel())
        m.objective = plan.objective
        m.solve_time_s = plan.solve_time_s
        m.solver = plan.solver
        m.status = plan.status
        if not plan.ok:
            self.get_logger().warning(f"plan {plan.origin_step}: {m.status}")
        self.pub.publish(m)


def main(args=None):
    """Entry point: spin the optimiser node."""
    spin(OptimizerNode, args)


if __name__ == "__main__":
    main()
