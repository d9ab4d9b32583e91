"""Which energy the community applies in hour k, given the plans received (DESIGN.md section 4).

The newest plan whose commitment covers k wins; otherwise (a late or missing plan) the previous
plan past its commitment if its horizon still covers k; otherwise 0 kWh. The reason is reported.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Plan:
    origin_step: int
    commit_steps: int
    energy_kwh: np.ndarray  # [B, H]

    @property
    def horizon(self) -> int:
        return self.energy_kwh.shape[1]


class PlanBook:
    def __init__(self, n_buildings: int):
        self.n_buildings = n_buildings
        self.latest: Plan | None = None

    def add(self, plan: Plan) -> None:
        if plan.energy_kwh.ndim != 2 or plan.energy_kwh.shape[0] != self.n_buildings:
            raise ValueError(
                f"energy_kwh: expected [{self.n_buildings}, H], got shape {plan.energy_kwh.shape}"
            )
        if not np.all(np.isfinite(plan.energy_kwh)):
            raise ValueError("energy_kwh: non-finite value")
        if plan.commit_steps < 1:
            raise ValueError("commit_steps: must be >= 1")
        if plan.horizon < plan.commit_steps:  # the hours it commits to must all have an energy
            raise ValueError(f"commit_steps: {plan.commit_steps} exceeds the plan's horizon {plan.horizon}")
        if self.latest is None or plan.origin_step >= self.latest.origin_step:
            self.latest = plan

    def energy_for(self, step: int) -> tuple[np.ndarray, str]:
        plan = self.latest
        if plan is not None and plan.origin_step <= step:
            lead = step - plan.origin_step
            if lead < plan.commit_steps:
                return plan.energy_kwh[:, lead].copy(), "plan"
            if lead < plan.horizon:
                return plan.energy_kwh[:, lead].copy(), f"fallback: plan {plan.origin_step} past its commitment"
        return np.zeros(self.n_buildings), "fallback: no plan covers this hour, 0 kWh"

    def energy_with_reason(self, step: int, replan: bool, reply: str | None,
                           timeout_s: float) -> tuple[np.ndarray, str]:
        """``energy_for(step)``, saying why a re-plan hour lacks its plan: ``reply`` is the
        optimiser's status for the plan of this hour, None when none came within ``timeout_s``."""
        energy, why = self.energy_for(step)
        if replan and reply is None:
            why = f"{why} (no plan within {timeout_s:g} s)"
        elif replan and reply != "optimal":
            why = f"{why} (optimiser: {reply})"
        return energy, why
