"""The optimiser node: re-plans on the commitment schedule and publishes battery plans."""
from __future__ import annotations

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile

from ems_msgs.msg import BatteryPlan, CommunityObservation, ScenarioForecast

from .factory import DEFAULT_MODEL_EFFICIENCY, make_planner
from .planner import EffectiveForecast, PlanningState

# DESIGN.md section 3: reliable, keep-last; the latest forecast and plan transient-local.
STREAM = QoSProfile(depth=100)
LATCHED = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def effective_forecast(msg: ScenarioForecast) -> EffectiveForecast:
    n, b, h = msg.n_scenarios, len(msg.building_ids), msg.horizon
    if min(n, b, h) < 1:
        raise ValueError(f"n_scenarios, building_ids, horizon: expected >= 1 each, got {n}, {b}, {h}")
    if msg.next_origin_step <= msg.origin_step:
        raise ValueError(f"next_origin_step: {msg.next_origin_step} must follow origin_step {msg.origin_step}")
    scenarios = np.asarray(msg.scenarios, float)
    if scenarios.size != n * b * h:
        raise ValueError(f"scenarios: expected {n}*{b}*{h} values, got {scenarios.size}")
    if not np.all(np.isfinite(scenarios)):
        raise ValueError("scenarios: non-finite value")
    weights = np.asarray(msg.weights, float)
    if weights.shape != (n,) or not np.all(np.isfinite(weights)) or np.any(weights <= 0):
        raise ValueError(f"weights: expected {n} finite values > 0, got {weights.tolist()[:5]}")
    if abs(weights.sum() - 1.0) > 1e-6:  # the objective is their weighted mean: not renormalised here
        raise ValueError(f"weights: expected to sum to 1, got {weights.sum():.9g}")
    return EffectiveForecast(msg.origin_step, msg.next_origin_step, scenarios.reshape(n, b, h), weights)


class OptimizerNode(Node):
    def __init__(self):
        super().__init__("optimizer")
        p = self.declare_parameters("", [
            ("start_step", 0), ("v_f", 1), ("v_o", 1), ("horizon", 24), ("switching_costs", True),
            ("solver", "piqp"), ("n_scenarios", 1), ("forecast", "point"),
            ("model_efficiency", DEFAULT_MODEL_EFFICIENCY), ("plant_iterations", 0), ("solve_budget_s", 0.0),
            ("adaptive_revision_kwh", 0.0), ("adaptive_max_v", 12),
        ])
        self.params = {x.name: x.value for x in p}
        self.planner = None  # built at the first observation, when the community's size is known
        self.building_ids: list[str] = []
        self.pub = self.create_publisher(BatteryPlan, "/ems/plan", LATCHED)
        self.create_subscription(ScenarioForecast, "/ems/forecast", self.on_forecast, LATCHED)
        # Join the lock-step only once the forecaster is in view: the community starts when it sees
        # all observation subscribers, and then no forecast of the run can pass this node by.
        # (a steady-clock timer: with use_sim_time a ROS-time timer would wait for /clock, i.e. forever)
        self._join_timer = self.create_timer(0.05, self._join_when_forecaster_visible,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.early_forecasts: list[ScenarioForecast] = []

    def _join_when_forecaster_visible(self) -> None:
        if self.count_publishers("/ems/forecast") >= 1:
            self.destroy_timer(self._join_timer)
            self.create_subscription(CommunityObservation, "/ems/observation", self.on_observation, STREAM)

    def on_observation(self, msg: CommunityObservation) -> None:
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
            self.publish_failure(msg.step, f"rejected observation: {exc}")

    def on_forecast(self, msg: ScenarioForecast) -> None:
        if self.planner is None:
            self.early_forecasts.append(msg)
            return
        try:
            if list(msg.building_ids) != self.building_ids:
                raise ValueError(f"building_ids: {list(msg.building_ids)} differ from the community's")
            self.publish(self.planner.on_forecast(effective_forecast(msg)))
        except ValueError as exc:
            self.get_logger().error(f"forecast {msg.origin_step} rejected: {exc}")

    def publish_failure(self, step: int, status: str) -> None:
        m = BatteryPlan(origin_step=step, commit_steps=self.planner.v_o if self.planner else 1,
                        status=status, solver=str(self.params["solver"]))
        self.pub.publish(m)

    def publish(self, plan) -> None:
        if plan is None:
            return
        m = BatteryPlan()
        m.stamp = self.get_clock().now().to_msg()
        m.origin_step = plan.origin_step
        m.horizon = plan.energy_kwh.shape[1] if plan.ok else 0
        m.commit_steps = plan.commit_steps
        m.forecast_origin_step = plan.forecast_origin_step
        m.building_ids = self.building_ids
        m.energy_kwh = plan.energy_kwh.ravel().tolist()
        m.soc_kwh = plan.soc_kwh.ravel().tolist()
        m.objective = plan.objective
        m.solve_time_s = plan.solve_time_s
        m.solver = plan.solver
        m.status = plan.status
        budget = float(self.params["solve_budget_s"])
        if plan.ok and budget > 0 and plan.solve_time_s > budget:  # too slow to trust in time: the community falls back
            m.status = f"over time budget: {plan.solve_time_s:.3g} s > {budget:g} s"
            m.energy_kwh, m.soc_kwh, m.horizon = [], [], 0
        if m.status != "optimal":
            self.get_logger().warning(f"plan {plan.origin_step}: {m.status}")
        self.pub.publish(m)


def main(args=None):
    rclpy.init(args=args)
    node = OptimizerNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
