"""The plans the gateway holds, and which one applies now (DESIGN.md section 4, on wall-clock time).

A plan is *valid for hour k* while k is inside its commitment (origin <= k < origin + commit_steps):
that is what feeds the watchdog. Past its commitment a plan still gives an energy while its
horizon covers k (the fallback of section 4), but the watchdog keeps counting. Pure core.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class GatewayPlan:
    origin_step: int
    commit_steps: int
    energy_kwh: np.ndarray  # [B, H], +charge, building side


def validate_plan(origin_step: int, commit_steps: int, horizon: int, status: str, building_ids, energy_kwh,
                  expected_ids) -> GatewayPlan:
    """The plan, or ValueError naming the field that makes it unusable."""
    if status != "optimal":
        raise ValueError(f"status: optimiser reported {status!r}")
    if list(building_ids) != list(expected_ids):
        raise ValueError(f"building_ids: {list(building_ids)} differ from the gateway's {list(expected_ids)}")
    if commit_steps < 1:
        raise ValueError(f"commit_steps: must be >= 1, got {commit_steps}")
    n = len(expected_ids)
    energy = np.asarray(energy_kwh, float)
    if horizon < 1 or energy.size != n * horizon:
        raise ValueError(f"energy_kwh: expected {n}*{horizon} values, got {energy.size}")
    if not np.all(np.isfinite(energy)):
        raise ValueError("energy_kwh: non-finite value")
    if commit_steps > horizon:  # the hours it commits to must all have an energy
        raise ValueError(f"commit_steps: {commit_steps} exceeds the plan's horizon {horizon}")
    return GatewayPlan(int(origin_step), int(commit_steps), energy.reshape(n, horizon))


class PlanStore:
    def __init__(self):
        self.latest: GatewayPlan | None = None

    def add(self, plan: GatewayPlan) -> None:
        if self.latest is None or plan.origin_step >= self.latest.origin_step:
            self.latest = plan

    def energy_for(self, step: int) -> tuple[np.ndarray | None, bool]:
        """(energy [B] for hour ``step`` or None, whether a plan's commitment covers it)."""
        plan = self.latest
        if plan is None or step < plan.origin_step:
            return None, False
        lead = step - plan.origin_step
        if lead >= plan.energy_kwh.shape[1]:
            return None, False
        return plan.energy_kwh[:, lead].copy(), lead < plan.commit_steps
