"""The re-plan schedule: which hours get a new plan (docs/design.md, "the lock-step").

Hour ``start_step`` of a run is the uncontrolled first row; control starts one hour later and the
optimiser re-plans every ``v_o`` hours from there. The schedule is a property of the *run*, not of
a process: a community resumed mid-run keeps the run's first control hour, so its schedule and the
optimiser's stay the same hours.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ReplanSchedule:
    """Re-plan at hours ``first_step + n * v_o`` (n >= 0)."""

    first_step: int
    v_o: int

    def __post_init__(self):
        if self.v_o < 1:
            raise ValueError(f"v_o: must be >= 1, got {self.v_o}")

    @classmethod
    def for_run(cls, start_step: int, v_o: int) -> "ReplanSchedule":
        """The schedule of a run that starts (uncontrolled) at ``start_step``."""
        return cls(int(start_step) + 1, int(v_o))

    def is_replan(self, step: int) -> bool:
        """Whether hour ``step`` starts a new commitment."""
        return step >= self.first_step and (step - self.first_step) % self.v_o == 0
