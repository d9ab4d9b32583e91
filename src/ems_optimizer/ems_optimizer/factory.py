"""Build the planner from parameters (shared by the node and the in-process runner)."""
from __future__ import annotations

from .fhc import FhcProblem
from .planner import Planner

SWITCHING_WEIGHT = 0.5
# CityLearn's battery charges and discharges at 0.83 round-trip below 30 % of its power rating,
# where ~95 % of the hours of a run fall: plan with that one-way efficiency, sqrt(0.83).
DEFAULT_MODEL_EFFICIENCY = 0.83 ** 0.5


def as_bool(value) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise ValueError(f"switching_costs: expected true or false, got {value!r}")


def make_planner(params: dict, n_buildings: int) -> Planner:
    """The planner for a config; its problem is built for the config's number of scenarios."""
    n_scenarios = int(params.get("n_scenarios", 75)) if params.get("forecast") == "scenarios" else 1
    v_f, v_o = int(params.get("v_f", 1)), int(params.get("v_o", 1))
    if v_o > v_f:
        raise ValueError(f"v_o: {v_o} must be <= v_f ({v_f})")
    problem = FhcProblem(
        n_buildings=n_buildings,
        horizon=int(params.get("horizon", 24)),
        n_scenarios=n_scenarios,
        switching_weight=SWITCHING_WEIGHT if as_bool(params.get("switching_costs", True)) else 0.0,
        solver=str(params.get("solver", "piqp")),
    )
    return Planner(problem, v_o, int(params.get("start_step", 0)) + 1,
                   float(params.get("model_efficiency", DEFAULT_MODEL_EFFICIENCY)),
                   int(params.get("plant_iterations", 0)), float(params.get("adaptive_revision_kwh", 0.0)),
                   int(params.get("adaptive_max_v", 12)))
