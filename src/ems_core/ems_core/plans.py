"""Plans: what makes one usable, and which plan applies to hour k (docs/design.md section 4).

The one owner of both rules, asked by the community node, the in-process runner and the gateway.
The newest plan whose commitment covers k wins; past its commitment a plan still gives an energy
while its horizon covers k (a fallback, reported as such); otherwise there is no energy for k.
Pure core.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .status import REJECTED_PLAN, Applied, is_optimal


@dataclasses.dataclass(frozen=True)
class Plan:
    """Battery energy per building and hour from ``origin_step``; the first ``commit_steps``
    hours are committed.
    """

    origin_step: int
    commit_steps: int
    energy_kwh: np.ndarray  # [B, H], + charge, building side

    @property
    def horizon(self) -> int:
        """Hours the plan gives an energy for."""
        return self.energy_kwh.shape[1]

    def check(self, n_buildings: int) -> None:
        """Raise ValueError naming the field that makes the plan unusable for B buildings."""
        energy = self.energy_kwh
        if energy.ndim != 2 or energy.shape[0] != n_buildings:
            raise ValueError(f"energy_kwh: expected [{n_buildings}, H], got shape {energy.shape}")
        if not np.all(np.isfinite(energy)):
            raise ValueError("energy_kwh: non-finite value")
        if self.commit_steps < 1:
            raise ValueError(f"commit_steps: must be >= 1, got {self.commit_steps}")
        if self.horizon < self.commit_steps:  # the hours it commits to must all have an energy
            raise ValueError(
                f"commit_steps: {self.commit_steps} exceeds the plan's horizon {self.horizon}"
            )


def validate_plan(
    origin_step: int,
    commit_steps: int,
    horizon: int,
    status: str,
    building_ids,
    energy_kwh,
    expected_ids,
) -> Plan:
    """The plan a BatteryPlan message's fields describe, or ValueError naming the bad field."""
    if not is_optimal(status):
        raise ValueError(f"status: optimiser reported {status!r}")
    if list(building_ids) != list(expected_ids):
        raise ValueError(
            f"building_ids: {list(building_ids)} are not the expected {list(expected_ids)}"
        )
    if commit_steps < 1:
        raise ValueError(f"commit_steps: must be >= 1, got {commit_steps}")
    n = len(expected_ids)
    energy = np.asarray(energy_kwh, float)
    if horizon < 1 or energy.size != n * horizon:
        raise ValueError(f"energy_kwh: expected {n}*{horizon} values, got {energy.size}")
    plan = Plan(int(origin_step), int(commit_steps), energy.reshape(n, horizon))
    plan.check(n)
    return plan


@dataclasses.dataclass(frozen=True)
class Lookup:
    """The plan book's answer for one hour."""

    energy_kwh: np.ndarray | None  # [B]; None when no plan covers the hour
    reason: Applied
    origin_step: int | None = None

    @property
    def committed(self) -> bool:
        """Whether a plan's commitment covers the hour (what feeds the gateway's watchdog)."""
        return self.reason is Applied.PLAN

    def text(self) -> str:
        """The reason as recorded."""
        return self.reason.text(self.origin_step)


class PlanBook:
    """The newest valid plan, asked which energy applies to an hour."""

    def __init__(self, n_buildings: int):
        self.n_buildings = n_buildings
        self.latest: Plan | None = None

    def add(self, plan: Plan) -> None:
        """Hold ``plan`` if it is valid and not older than the one held (ValueError otherwise)."""
        plan.check(self.n_buildings)
        if self.latest is None or plan.origin_step >= self.latest.origin_step:
            self.latest = plan

    def lookup(self, step: int) -> Lookup:
        """Which energy applies to hour ``step``, and why."""
        plan = self.latest
        if plan is not None and plan.origin_step <= step:
            lead = step - plan.origin_step
            if lead < plan.horizon:
                reason = Applied.PLAN if lead < plan.commit_steps else Applied.PAST_COMMITMENT
                return Lookup(plan.energy_kwh[:, lead].copy(), reason, plan.origin_step)
        return Lookup(None, Applied.NO_PLAN)

    def energy_for(self, step: int) -> tuple[np.ndarray, str]:
        """The energy [B] for hour ``step`` (0 kWh when no plan covers it) and the reason."""
        found = self.lookup(step)
        energy = found.energy_kwh if found.energy_kwh is not None else np.zeros(self.n_buildings)
        return energy, found.text()

    def energy_with_reason(
        self, step: int, replan: bool, reply: str | None, timeout_s: float
    ) -> tuple[np.ndarray, str]:
        """``energy_for(step)``, saying why a re-plan hour lacks its plan: ``reply`` is the
        optimiser's status for the plan of this hour, None when none came within ``timeout_s``.
        """
        energy, why = self.energy_for(step)
        if replan and reply is None:
            why = f"{why} (no plan within {timeout_s:g} s)"
        elif replan and reply.startswith(REJECTED_PLAN):
            why = f"{why} ({reply})"
        elif replan and not is_optimal(reply):
            why = f"{why} (optimiser: {reply})"
        return energy, why
