"""Build the planner from a run's settings (shared by the node and the in-process runner)."""

from __future__ import annotations

from ems_core import settings
from ems_core.schedule import ReplanSchedule
from ems_metrics.kpis import load_factor_window
from ems_site.source import of_params, step_minutes

from .fhc import FhcProblem
from .peak import RunningPeaks
from .planner import Planner

SWITCHING_WEIGHT = 0.5  # the study's lambda


def make_planner(params: dict, n_buildings: int) -> Planner:
    """The planner for a config (any subset of the standard keys; the rest at their defaults); its
    problem is built for the config's number of scenarios.
    """
    cfg = settings.checked(
        {**settings.defaults(), **{k: v for k, v in params.items() if k in settings.SPECS}}
    )
    if cfg["v_o"] > cfg["v_f"]:
        raise ValueError(f"v_o: {cfg['v_o']} must be <= v_f ({cfg['v_f']})")
    problem = FhcProblem(
        n_buildings=n_buildings,
        horizon=cfg["horizon"],
        n_scenarios=planned_scenarios(cfg),
        switching_weight=SWITCHING_WEIGHT if cfg["switching_costs"] else 0.0,
        solver=cfg["solver"],
        peak_weight=cfg["peak_weight"],
        terminal_value=cfg["terminal_value"],
    )
    step_hours = step_minutes(params) / 60.0
    peaks = None
    if cfg["peak_weight"]:  # the windows the metrics score the load factor over
        labels = of_params(params).window_labels() if cfg["site"] else None
        window = load_factor_window(step_hours) if labels is None else None
        peaks = RunningPeaks(cfg["start_step"], window, labels)
    return Planner(
        problem,
        ReplanSchedule.for_run(cfg["start_step"], cfg["v_o"]),
        cfg["model_efficiency"],
        cfg["plant_iterations"],
        cfg["adaptive_revision_kwh"],
        cfg["adaptive_max_v"],
        cfg["solve_budget_s"],
        step_hours,
        peaks,
        cfg["plan_scenarios"],
    )


def planned_scenarios(cfg: dict) -> int:
    """How many scenarios each solve of a (checked) config has."""
    n = cfg["n_scenarios"] if cfg["forecast"] == "scenarios" else 1
    return min(n, cfg["plan_scenarios"]) if cfg["plan_scenarios"] else n
