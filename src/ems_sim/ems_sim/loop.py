"""The community's side of one closed-loop hour: the step the community node and the in-process
runner both drive (docs/design.md, "the lock-step").

Per hour k > start: the runner publishes (or hands on) the observation of hour k-1, asks
``needs_plan(k)`` whether to wait for the plan of hour k, passes what arrives to ``take_plan``,
then calls ``apply(k, reply)``. The re-plan schedule is the run's (``ReplanSchedule``), so a
resumed community keeps the optimiser's hours.
"""

from __future__ import annotations

import numpy as np

from ems_core.plans import PlanBook, validate_plan
from ems_core.schedule import ReplanSchedule
from ems_core.status import REJECTED_PLAN, Applied, is_optimal

from .community import Community


class ControlLoop:
    """The plan book, the schedule and each hour's reason around a ``Community``."""

    def __init__(
        self,
        community: Community,
        schedule: ReplanSchedule,
        plan_timeout_s: float,
        resumed: bool = False,
    ):
        self.community = community
        self.schedule = schedule
        self.plan_timeout_s = float(plan_timeout_s)
        self.resumed = resumed
        self.caught_up = not resumed  # a resumed community has applied a plan since the restart
        self.book = PlanBook(community.n_buildings)
        self.status = [""] * community.hours

    def needs_plan(self, step: int) -> bool:
        """Whether hour ``step`` is a re-plan hour (its plan's status is the hour's reply)."""
        return self.schedule.is_replan(step)

    def waits_for_plan(self, step: int) -> bool:
        """Whether the runner waits for the plan of hour ``step``: a re-plan hour, unless a plan
        for a later hour is already held (a resumed community simulating again hours the
        optimiser planned before the restart: their plans will not come again).
        """
        held = self.book.latest
        return self.needs_plan(step) and (held is None or held.origin_step <= step)

    def awaits(self, step: int, replied: bool) -> bool:
        """Whether hour ``step`` still waits for the optimiser (``replied``: the reply to its plan
        came): a re-plan hour until its reply, or until a later plan shows it will not come; any
        hour of a resumed community until it holds a plan.
        """
        if self.needs_plan(step):
            return not replied and self.waits_for_plan(step)
        return self.waits_for_held_plan(step)

    def waits_for_held_plan(self, step: int) -> bool:
        """A resumed community, until it first applies a plan, waits at every hour (not only a
        re-plan hour) while it holds no plan or only a stale one, whose commitment ended before
        ``step``: the latched plan is on its way, and older plans of the optimiser's history may
        reach it first. Without the wait it would apply 0 kWh, or a stale plan, inside a
        commitment.
        """
        if self.caught_up:
            return False
        held = self.book.latest
        return held is None or held.origin_step + held.commit_steps <= step

    def take_plan(
        self,
        origin_step: int,
        commit_steps: int,
        horizon: int,
        status: str,
        building_ids,
        energy_kwh,
    ) -> str:
        """Hold a plan the optimiser sent; returns the reply recorded for its hour: its status,
        or ``'rejected plan: <field>: <why>'`` when it cannot be applied.
        """
        if not is_optimal(status):
            return status
        try:
            self.book.add(
                validate_plan(
                    origin_step,
                    commit_steps,
                    horizon,
                    status,
                    building_ids,
                    energy_kwh,
                    self.community.data.building_ids,
                )
            )
        except ValueError as exc:
            return f"{REJECTED_PLAN}: {exc}"
        return status

    def apply(self, step: int, reply: str | None) -> str:
        """Apply hour ``step``'s energy; ``reply`` is the status of the plan for this hour (None:
        none came). Returns and records why that energy.
        """
        com = self.community
        if step == com.start:  # the uncontrolled first row (or the resumed hour)
            energy = np.zeros(com.n_buildings)
            why = (Applied.RESUMED if self.resumed else Applied.FIRST_HOUR).text()
        else:
            energy, why = self.book.energy_with_reason(
                step, self.needs_plan(step), reply, self.plan_timeout_s
            )
        com.apply(step, energy)
        self.caught_up = self.caught_up or why == Applied.PLAN.text()
        self.status[step - com.start] = why
        return why

    def status_of(self, step: int) -> str:
        """The recorded reason of hour ``step`` ('' before it was applied)."""
        return self.status[step - self.community.start]

    def applied_statuses(self) -> list[str]:
        """The reasons of the hours applied so far, in order."""
        return self.status[: self.community.next_step - self.community.start]
