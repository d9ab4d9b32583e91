"""The closed loop in one process: the same cores as the node graph, called in protocol order.

Per hour k: the community observes hour k-1; the forecaster may revise; the optimiser may
re-plan; the community's ``ControlLoop`` (the step the community node drives too) applies the
energy for k. With no network in between, the plans equal those of the lock-step graph run for
the same config.
"""

from __future__ import annotations

import time

import numpy as np
from tqdm import tqdm

from ems_forecaster.factory import make_forecast_service
from ems_metrics.service import MetricsService
from ems_optimizer.factory import make_planner
from ems_optimizer.planner import EffectiveForecast, PlanningState
from ems_sim.community import Community
from ems_sim.loop import ControlLoop
from ems_site.source import of_params

from .report import chart_fan, is_fan_origin


def run_inproc(cfg: dict, progress: bool = True) -> dict:
    """Run ``cfg``'s closed loop in this process: its timeseries, metrics, plans and timings."""
    data = of_params(cfg)
    com = Community(data, cfg["start_step"], cfg["hours"], price_horizon=cfg["horizon"])
    forecasts = make_forecast_service(cfg)
    planner = make_planner(cfg, com.n_buildings)
    metrics = MetricsService.for_data(cfg["horizon"], com.end, data)
    loop = ControlLoop(com, planner.schedule, cfg["plan_timeout_s"])
    plans, solve_times, report = [], [], {}
    fan, points = {}, {}  # the forecasts the report's fan chart and revision plot show

    t0 = time.perf_counter()
    loop.apply(com.start, None)
    for step in tqdm(
        range(com.start + 1, com.end + 1), desc="ems inproc", unit="h", disable=not progress
    ):
        obs = com.observation(step)
        report = metrics.on_observation(
            step,
            obs.net_consumption_kwh,
            obs.non_shiftable_load_kwh,
            obs.solar_generation_kwh,
            obs.previous_price_per_kwh,
            obs.previous_carbon_kg_per_kwh,
        )
        if obs.done:
            break
        new_plans = []
        fc = forecasts.on_observation(
            step, obs.non_shiftable_load_kwh, obs.solar_generation_kwh, obs.exogenous_values
        )
        if fc is not None:
            if is_fan_origin(fc.origin_step, com.start):
                fan[fc.origin_step] = chart_fan(fc.scenarios)
            points[fc.origin_step] = fc.point
            metrics.on_forecast(
                fc.origin_step,
                fc.next_origin_step,
                fc.point,
                fc.scenarios if fc.scenarios.shape[0] > 1 else None,
            )
            new_plans.append(
                planner.on_forecast(
                    EffectiveForecast(
                        fc.origin_step, fc.next_origin_step, fc.scenarios, fc.weights
                    )
                )
            )
        new_plans.append(planner.on_state(PlanningState.from_observation(obs)))
        replied = None
        for plan in filter(None, new_plans):
            plans.append(plan)
            solve_times.append(plan.solve_time_s)
            replied = loop.take_plan(
                plan.origin_step,
                plan.commit_steps,
                plan.energy_kwh.shape[1],
                plan.status,
                com.data.building_ids,
                plan.energy_kwh.ravel(),
            )
        loop.apply(step, replied)
    wall = time.perf_counter() - t0
    ts = com.timeseries()
    ts["plan_status"] = np.repeat(np.array(loop.applied_statuses()), com.n_buildings)
    return {
        "timeseries": ts,
        "metrics": report,
        "plans": plans,
        "forecasts": fan,
        "points": points,
        "timings": {
            "wall_s": wall,
            "solve_s": float(np.sum(solve_times)),
            "n_solves": len(solve_times),
        },
    }
