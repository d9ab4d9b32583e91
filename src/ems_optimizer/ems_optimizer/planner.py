"""When to re-plan and with which forecast (DESIGN.md section 4), around an ``FhcProblem``.

The planner re-plans at hours with (k - first_step) % v_o == 0, using the *effective forecast* of
hour k: the latest forecast issued at origin o <= k whose revision period still covers k
(k < next_origin), leads (k - o) .. (k - o + H - 1). Observations and forecasts may arrive in
either order; a plan is produced as soon as both are there. Pure core: plain arrays in and out.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .fhc import FhcProblem, FhcSolution
from .plant import one_way_efficiency


@dataclasses.dataclass(frozen=True)
class PlanningState:
    """What the optimiser needs of the community at the start of hour ``step``."""

    step: int
    soc_kwh: np.ndarray
    capacity_kwh: np.ndarray
    nominal_power_kw: np.ndarray
    efficiency: np.ndarray  # the schema's round-trip efficiency
    price_per_kwh: np.ndarray  # hours step .. step+H-1 at least
    carbon_kg_per_kwh: np.ndarray
    previous_district_net_kwh: float

    @classmethod
    def from_observation(cls, obs) -> "PlanningState":
        """From a CommunityObservation message or the simulator's Observation (same field names)."""
        arrays = {f: np.asarray(getattr(obs, f), float) for f in (
            "soc_kwh", "capacity_kwh", "nominal_power_kw", "efficiency", "price_per_kwh", "carbon_kg_per_kwh")}
        net = np.asarray(obs.net_consumption_kwh, float)
        n = net.shape[0]
        for name, value in arrays.items():
            if name in ("price_per_kwh", "carbon_kg_per_kwh"):
                continue
            if value.shape != (n,):
                raise ValueError(f"{name}: expected {n} values, got {value.size}")
        for name, value in {**arrays, "net_consumption_kwh": net}.items():
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name}: non-finite value")
        return cls(step=int(obs.step), previous_district_net_kwh=float(net.sum()), **arrays)


@dataclasses.dataclass(frozen=True)
class EffectiveForecast:
    origin_step: int
    next_origin_step: int
    scenarios: np.ndarray  # [N, B, H_F]
    weights: np.ndarray  # [N]


@dataclasses.dataclass(frozen=True)
class PlanResult:
    origin_step: int
    commit_steps: int
    forecast_origin_step: int
    energy_kwh: np.ndarray  # [B, H]; empty when the solve failed
    soc_kwh: np.ndarray
    objective: float
    solve_time_s: float
    solver: str
    status: str

    @property
    def ok(self) -> bool:
        return self.status == "optimal"


class Planner:
    """``model_efficiency``: the one-way efficiency the FHC model plans with; 0 means the square
    root of the round-trip efficiency the community reports. ``plant_iterations`` > 0 makes it
    plant-aware: up to that many re-solves, each with the power-dependent efficiency of the plan
    before (plant.py). A forecast with another number of scenarios than ``problem`` has is
    planned with a sibling problem, built once on first use."""

    def __init__(self, problem: FhcProblem, v_o: int, first_step: int, model_efficiency: float = 0.0,
                 plant_iterations: int = 0):
        if v_o < 1:
            raise ValueError(f"v_o: must be >= 1, got {v_o}")
        if not 0.0 <= model_efficiency <= 1.0:
            raise ValueError(f"model_efficiency: expected 0 (from the community) or a value in (0, 1], got {model_efficiency}")
        if plant_iterations < 0:
            raise ValueError(f"plant_iterations: expected a value >= 0, got {plant_iterations}")
        self.model_efficiency = float(model_efficiency)
        self.plant_iterations = int(plant_iterations)
        self.problem = problem
        self._problems = {problem.n_scenarios: problem}
        self.v_o = int(v_o)
        self.first_step = int(first_step)
        self.forecasts: list[EffectiveForecast] = []
        self.pending: PlanningState | None = None

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    def is_replan_step(self, step: int) -> bool:
        return step >= self.first_step and (step - self.first_step) % self.v_o == 0

    def on_forecast(self, forecast: EffectiveForecast) -> PlanResult | None:
        if forecast.scenarios.ndim != 3 or forecast.scenarios.shape[2] < forecast.next_origin_step - forecast.origin_step + self.horizon - 1:
            raise ValueError(
                f"scenarios: shape {forecast.scenarios.shape} does not cover horizon {self.horizon} "
                f"for revision period {forecast.next_origin_step - forecast.origin_step}"
            )
        self.forecasts = [f for f in self.forecasts if f.next_origin_step > forecast.origin_step] + [forecast]
        return self._try_plan()

    def on_state(self, state: PlanningState) -> PlanResult | None:
        if not self.is_replan_step(state.step):
            return None
        self._check_horizon(state)
        self.pending = state
        return self._try_plan()

    def effective_forecast(self, step: int) -> EffectiveForecast | None:
        for f in reversed(self.forecasts):
            if f.origin_step <= step < f.next_origin_step:
                return f
        return None

    def _check_horizon(self, state: PlanningState) -> None:
        for name in ("price_per_kwh", "carbon_kg_per_kwh"):
            if getattr(state, name).shape[0] < self.horizon:
                raise ValueError(f"{name}: {getattr(state, name).shape[0]} hours, need {self.horizon}")

    def _try_plan(self) -> PlanResult | None:
        state = self.pending
        if state is None:
            return None
        forecast = self.effective_forecast(state.step)
        if forecast is None:
            return None
        self.pending = None
        lead = state.step - forecast.origin_step
        h = self.horizon
        n = forecast.scenarios.shape[0]
        if n not in self._problems:
            self._problems[n] = self.problem.with_scenarios(n)
        solution = self._solve(self._problems[n], state, forecast.scenarios[:, :, lead:lead + h],
                               forecast.weights)
        ok = solution.status == "optimal"
        return PlanResult(
            origin_step=state.step,
            commit_steps=self.v_o,
            forecast_origin_step=forecast.origin_step,
            energy_kwh=solution.energy_kwh if ok else np.zeros((0, 0)),
            soc_kwh=solution.soc_kwh if ok else np.zeros((0, 0)),
            objective=float(solution.objective) if ok else float("nan"),
            solve_time_s=solution.solve_time_s,
            solver=solution.solver,
            status=solution.status,
        )

    def _solve(self, problem: FhcProblem, state: PlanningState, scenarios: np.ndarray,
               weights: np.ndarray) -> FhcSolution:
        h = self.horizon
        eta = (np.full_like(state.efficiency, self.model_efficiency) if self.model_efficiency
               else np.sqrt(state.efficiency))
        eta = np.repeat(eta[:, None], h, axis=1)
        spent, best = 0.0, None
        for _ in range(1 + self.plant_iterations):
            solution = problem.solve(
                soc0=state.soc_kwh, capacity=state.capacity_kwh, nominal_power=state.nominal_power_kw,
                efficiency=eta, forecast=scenarios, weights=weights, price=state.price_per_kwh[:h],
                carbon=state.carbon_kg_per_kwh[:h], prev_district_net=state.previous_district_net_kwh)
            spent += solution.solve_time_s
            if solution.status != "optimal":
                solution = best or solution  # a failed re-solve keeps the last good plan
                break
            best = solution
            if not self.plant_iterations:
                break
            plant_eta = one_way_efficiency(solution.energy_kwh, state.nominal_power_kw)
            if np.max(np.abs(plant_eta - eta)) < 1e-9:
                break
            eta = plant_eta
        return dataclasses.replace(solution, solve_time_s=spent)
