"""When to re-plan and with which forecast (docs/design.md section 4), around an ``FhcProblem``.

The planner re-plans on the run's ``ReplanSchedule``, using the *effective forecast* of
hour k: the latest forecast issued at origin o <= k whose revision period still covers k
(k < next_origin), leads (k - o) .. (k - o + H - 1). Observations and forecasts may arrive in
either order; a plan is produced as soon as both are there. A solve slower than
``solve_budget_s`` is not trusted to arrive in time: its plan is refused here (status "over time
budget"), so every runner applies the same fallback. Pure core: plain arrays in and out.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ems_core.schedule import ReplanSchedule
from ems_core.status import SolveStatus, is_optimal

from .fhc import FhcProblem, FhcSolution
from .peak import RunningPeaks
from .plant import one_way_efficiency
from .reduction import forward_selection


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
        """From a CommunityObservation message or the simulator's Observation (same field
        names).
        """
        arrays = {
            f: np.asarray(getattr(obs, f), float)
            for f in (
                "soc_kwh",
                "capacity_kwh",
                "nominal_power_kw",
                "efficiency",
                "price_per_kwh",
                "carbon_kg_per_kwh",
            )
        }
        net = np.asarray(obs.net_consumption_kwh, float)
        n = net.shape[0]
        for name, value in arrays.items():
            if name in ("price_per_kwh", "carbon_kg_per_kwh"):
                continue
            if value.shape != (n,):
                raise ValueError(f"{name}: expected {n} values, got {value.size}")
        if n < 1:
            raise ValueError("net_consumption_kwh: no buildings (empty)")
        for name, value in {**arrays, "net_consumption_kwh": net}.items():
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name}: non-finite value")
        # What the FHC model needs of them, named by the message's fields (fhc.py checks them too,
        # but by its own argument names and only once a forecast is there as well).
        for name in ("capacity_kwh", "nominal_power_kw"):
            if np.any(arrays[name] <= 0):
                raise ValueError(f"{name}: expected values > 0, got {arrays[name].tolist()}")
        if np.any(arrays["efficiency"] <= 0) or np.any(arrays["efficiency"] > 1):
            raise ValueError(
                "efficiency: expected round-trip efficiencies in (0, 1], "
                f"got {arrays['efficiency'].tolist()}"
            )
        for name in ("price_per_kwh", "carbon_kg_per_kwh"):
            if arrays[name].ndim != 1 or np.any(arrays[name] < 0):
                raise ValueError(f"{name}: expected a list of values >= 0")
        return cls(step=int(obs.step), previous_district_net_kwh=float(net.sum()), **arrays)


@dataclasses.dataclass(frozen=True)
class EffectiveForecast:
    """A forecast issued at ``origin_step`` and in force until ``next_origin_step``."""

    origin_step: int
    next_origin_step: int
    scenarios: np.ndarray  # [N, B, H_F]
    weights: np.ndarray  # [N]


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """The planner's answer for hour ``origin_step``: a battery plan, or a failure status."""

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
        """Whether the solve was optimal, so the plan can be used."""
        return is_optimal(self.status)


class Planner:
    """``model_efficiency``: the one-way efficiency the FHC model plans with; 0 means the square
    root of the round-trip efficiency the community reports. ``plant_iterations`` > 0 makes it
    plant-aware: up to that many re-solves, each with the power-dependent efficiency of the plan
    before (plant.py). A forecast with another number of scenarios than ``problem`` has is
    planned with a sibling problem, built once on first use.

    Adaptive commitment (``adaptive_revision_kwh`` = theta > 0, with v_o = 1): at each hour the
    planner re-solves only if the forecast of the hours the current plan still covers has been
    revised by more than theta (the largest change of the district's expected net load), or the
    plan is ``adaptive_max_v`` hours old; otherwise it re-issues the current plan from this hour
    (solver "committed"), i.e. the commitment grows while the forecasts hold still.

    With a peak term in ``problem`` (peak_weight > 0), ``peaks`` keeps the measured window peaks
    it is priced against; every state is taken into it, re-plan hour or not.

    ``plan_scenarios`` = K > 0 plans a forecast of more scenarios with K of them (reduction.py:
    fast forward selection over the planning window, weights moved to the nearest kept one).
    """

    def __init__(
        self,
        problem: FhcProblem,
        schedule: ReplanSchedule,
        model_efficiency: float = 0.0,
        plant_iterations: int = 0,
        adaptive_revision_kwh: float = 0.0,
        adaptive_max_v: int = 12,
        solve_budget_s: float = 0.0,
        step_hours: float = 1.0,
        peaks: RunningPeaks | None = None,
        plan_scenarios: int = 0,
    ):
        v_o = schedule.v_o
        if problem.peak_weight and peaks is None:
            raise ValueError("peaks: a problem with a peak term needs the running window peaks")
        self.peaks = peaks
        if plan_scenarios < 0:
            raise ValueError(
                f"plan_scenarios: expected 0 (all) or a count >= 1, got {plan_scenarios}"
            )
        self.plan_scenarios = int(plan_scenarios)
        if not step_hours > 0:
            raise ValueError(f"step_hours: must be > 0, got {step_hours}")
        self.step_hours = float(step_hours)
        if solve_budget_s < 0:
            raise ValueError(f"solve_budget_s: must be >= 0 (0 = no budget), got {solve_budget_s}")
        if not 0.0 <= model_efficiency <= 1.0:
            raise ValueError(
                "model_efficiency: expected 0 (from the community) or a value in (0, 1], "
                f"got {model_efficiency}"
            )
        if plant_iterations < 0:
            raise ValueError(f"plant_iterations: expected a value >= 0, got {plant_iterations}")
        if adaptive_revision_kwh < 0 or (adaptive_revision_kwh > 0 and v_o != 1):
            raise ValueError(
                "adaptive_revision_kwh: expected 0 (off) or > 0 with v_o = 1, "
                f"got {adaptive_revision_kwh} "
                f"with v_o = {v_o}"
            )
        if adaptive_revision_kwh and not 1 <= adaptive_max_v <= problem.horizon:
            raise ValueError(
                f"adaptive_max_v: expected 1 .. horizon ({problem.horizon}), got {adaptive_max_v}"
            )
        self.model_efficiency = float(model_efficiency)
        self.plant_iterations = int(plant_iterations)
        self.adaptive_revision_kwh, self.adaptive_max_v = (
            float(adaptive_revision_kwh),
            int(adaptive_max_v),
        )
        self._committed = None  # (the plan re-solved last, the district forecast [H] it used)
        self.problem = problem
        self._problems = {problem.n_scenarios: problem}
        self.schedule = schedule
        self.solve_budget_s = float(solve_budget_s)
        self.forecasts: list[EffectiveForecast] = []
        self.pending: PlanningState | None = None
        self.last_planned_step: int | None = None

    @property
    def horizon(self) -> int:
        """The planning horizon in hours."""
        return self.problem.horizon

    @property
    def v_o(self) -> int:
        """The commitment period: hours each plan commits to."""
        return self.schedule.v_o

    def is_replan_step(self, step: int) -> bool:
        """Whether hour ``step`` gets a new plan (the schedule's rule)."""
        return self.schedule.is_replan(step)

    def on_forecast(self, forecast: EffectiveForecast) -> PlanResult | None:
        """Take a forecast; one whose origin is not after the newest one's (a repeat, or out of
        order) or whose origin hour was already planned without it (late) is refused, and the
        forecasts already held stay in use.
        """
        if self.forecasts and forecast.origin_step <= self.forecasts[-1].origin_step:
            raise ValueError(
                f"origin_step: {forecast.origin_step} is not after the newest forecast's "
                f"{self.forecasts[-1].origin_step} (a repeat or out of order): ignored"
            )
        if self.last_planned_step is not None and forecast.origin_step <= self.last_planned_step:
            raise ValueError(
                f"origin_step: {forecast.origin_step} came after hour {self.last_planned_step} "
                f"was planned without it (late): ignored"
            )
        if (
            forecast.scenarios.ndim == 3
            and forecast.scenarios.shape[1] != self.problem.n_buildings
        ):
            raise ValueError(
                f"building_ids: the forecast has {forecast.scenarios.shape[1]} buildings, "
                f"the planner {self.problem.n_buildings}"
            )
        n = forecast.scenarios.shape[0] if forecast.scenarios.ndim == 3 else -1
        if (
            forecast.weights.shape != (n,)
            or not np.all(np.isfinite(forecast.weights))
            or np.any(forecast.weights <= 0)
        ):
            raise ValueError(
                f"weights: expected {n} finite values > 0, got shape {forecast.weights.shape}"
            )
        if (
            forecast.scenarios.ndim != 3
            or forecast.scenarios.shape[2]
            < forecast.next_origin_step - forecast.origin_step + self.horizon - 1
        ):
            raise ValueError(
                f"scenarios: shape {forecast.scenarios.shape} does not cover "
                f"horizon {self.horizon} "
                f"for revision period {forecast.next_origin_step - forecast.origin_step}"
            )
        # Keep what an hour not yet planned may still need: a forecast can come a step early
        # (the community's lookahead), before the hour its predecessor covers is planned. Never
        # more than that: forecast o is made only once the community has passed hour o - 2, so
        # nothing before o - 1 can still be planned (and unplanned hours cannot pile them up).
        last = self.last_planned_step
        unplanned = self.schedule.first_step if last is None else last + 1
        cut = min(forecast.origin_step, max(unplanned, forecast.origin_step - 1))
        self.forecasts = [f for f in self.forecasts if f.next_origin_step > cut] + [forecast]
        return self._try_plan()

    def on_state(self, state: PlanningState) -> PlanResult | None:
        """Take the community's state at a replan hour; a plan once its forecast is there too."""
        if self.peaks is not None:
            self.peaks.observe(state.step - 1, state.previous_district_net_kwh)
        if not self.is_replan_step(state.step):
            return None
        self._check_horizon(state)
        self.pending = state
        return self._try_plan()

    def effective_forecast(self, step: int) -> EffectiveForecast | None:
        """The forecast in force at hour ``step``, or None if none covers it."""
        for f in reversed(self.forecasts):
            if f.origin_step <= step < f.next_origin_step:
                return f
        return None

    def _check_horizon(self, state: PlanningState) -> None:
        b = self.problem.n_buildings
        if state.soc_kwh.shape != (b,):
            raise ValueError(f"soc_kwh: {state.soc_kwh.size} buildings, the planner has {b}")
        for name in ("price_per_kwh", "carbon_kg_per_kwh"):
            if getattr(state, name).shape[0] < self.horizon:
                raise ValueError(
                    f"{name}: {getattr(state, name).shape[0]} hours, need {self.horizon}"
                )

    def _try_plan(self) -> PlanResult | None:
        state = self.pending
        if state is None:
            return None
        forecast = self.effective_forecast(state.step)
        if forecast is None:
            return None
        self.pending = None
        self.last_planned_step = state.step
        lead = state.step - forecast.origin_step
        h = self.horizon
        scenarios = forecast.scenarios[:, :, lead : lead + h]
        weights = forecast.weights
        district = None
        if self.adaptive_revision_kwh:  # only adaptive commitment compares forecasts
            district = forecast.weights @ scenarios.sum(
                axis=1
            )  # [H] the expected district net load
        if district is not None and self._committed is not None:
            kept = self._keep_committed(state.step, district)
            if kept is not None:
                return kept
        if self.plan_scenarios:
            chosen, weights = forward_selection(scenarios, weights, self.plan_scenarios)
            scenarios = scenarios[chosen]
        n = scenarios.shape[0]
        if n not in self._problems:
            self._problems[n] = self.problem.with_scenarios(n)
        solution = self._solve(self._problems[n], state, scenarios, weights)
        status = solution.status
        if is_optimal(status) and 0 < self.solve_budget_s < solution.solve_time_s:
            status = SolveStatus.OVER_BUDGET.with_detail(
                f"{solution.solve_time_s:.3g} s > {self.solve_budget_s:g} s"
            )
        ok = is_optimal(status)
        result = PlanResult(
            origin_step=state.step,
            commit_steps=self.v_o,
            forecast_origin_step=forecast.origin_step,
            energy_kwh=solution.energy_kwh if ok else np.zeros((0, 0)),
            soc_kwh=solution.soc_kwh if ok else np.zeros((0, 0)),
            objective=float(solution.objective) if ok else float("nan"),
            solve_time_s=solution.solve_time_s,
            solver=solution.solver,
            status=str(status),
        )
        self._committed = (result, district) if ok and district is not None else None
        return result

    def _keep_committed(self, step: int, district: np.ndarray) -> PlanResult | None:
        """The committed plan re-issued from ``step``, or None when it is time to re-solve."""
        plan, used = self._committed
        age = step - plan.origin_step
        if age >= self.adaptive_max_v:
            return None
        revision = np.max(np.abs(district[: self.horizon - age] - used[age:]))
        if revision > self.adaptive_revision_kwh:
            return None
        pad = np.zeros((plan.energy_kwh.shape[0], age))
        return dataclasses.replace(
            plan,
            origin_step=step,
            energy_kwh=np.hstack([plan.energy_kwh[:, age:], pad]),
            soc_kwh=np.hstack(
                [plan.soc_kwh[:, age:], np.repeat(plan.soc_kwh[:, -1:], age, axis=1)]
            ),
            solve_time_s=0.0,
            solver="committed",
        )

    def _solve(
        self, problem: FhcProblem, state: PlanningState, scenarios: np.ndarray, weights: np.ndarray
    ) -> FhcSolution:
        h = self.horizon
        eta = (
            np.full_like(state.efficiency, self.model_efficiency)
            if self.model_efficiency
            else np.sqrt(state.efficiency)
        )
        eta = np.repeat(eta[:, None], h, axis=1)
        spent, best = 0.0, None
        # the LP is in kWh per step: a battery moves at most its rating x the step per step
        rating = state.nominal_power_kw * self.step_hours
        peak_ref = self.peaks.reference(state.step, h) if problem.peak_weight else None
        for _ in range(1 + self.plant_iterations):
            solution = problem.solve(
                soc0=state.soc_kwh,
                capacity=state.capacity_kwh,
                nominal_power=rating,
                efficiency=eta,
                forecast=scenarios,
                weights=weights,
                price=state.price_per_kwh[:h],
                carbon=state.carbon_kg_per_kwh[:h],
                prev_district_net=state.previous_district_net_kwh,
                peak_ref=peak_ref,
            )
            spent += solution.solve_time_s
            if not is_optimal(solution.status):
                solution = best or solution  # a failed re-solve keeps the last good plan
                break
            best = solution
            if not self.plant_iterations:
                break
            plant_eta = one_way_efficiency(solution.energy_kwh, rating)
            if np.max(np.abs(plant_eta - eta)) < 1e-9:
                break
            eta = plant_eta
        return dataclasses.replace(solution, solve_time_s=spent)
