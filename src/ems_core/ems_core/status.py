"""Outcomes named once: a plan's solve status and why an hour applied the energy it did.

The values are the strings that travel in messages (``BatteryPlan.status``,
``CommunityObservation.plan_status``) and land in bags and ``kpis.json``; code compares the enum
members, never the literal text.
"""

from __future__ import annotations

import enum


class SolveStatus(str, enum.Enum):
    """The optimiser's verdict on a plan; any other text is a solver's own failure reason."""

    OPTIMAL = "optimal"
    OVER_BUDGET = "over time budget"
    REJECTED_OBSERVATION = "rejected observation"

    def with_detail(self, detail: str) -> str:
        """The status text with its detail, as it travels: ``'over time budget: 3.1 s > 2 s'``."""
        return f"{self.value}: {detail}"


REJECTED_PLAN = (
    "rejected plan"  # the community's reply to a plan it cannot apply: "rejected plan: <why>"
)


def is_optimal(status: str) -> bool:
    """Whether a plan with this status may be applied."""
    return status == SolveStatus.OPTIMAL


class Applied(enum.Enum):
    """Why hour k applied the energy it did (DESIGN section 4 of docs/design.md)."""

    PLAN = "plan"
    PAST_COMMITMENT = "fallback: plan {origin} past its commitment"
    NO_PLAN = "fallback: no plan covers this hour, 0 kWh"
    FIRST_HOUR = "first hour: no battery energy"
    RESUMED = "fallback: resumed after a restart, no battery energy"

    def text(self, origin: int | None = None) -> str:
        """The reason as recorded in the observation's ``plan_status``."""
        return self.value.format(origin=origin)


def is_fallback_text(plan_status: str) -> bool:
    """Whether a recorded ``plan_status`` is a fallback hour (the KPIs' fallback count)."""
    return plan_status.startswith("fallback")
