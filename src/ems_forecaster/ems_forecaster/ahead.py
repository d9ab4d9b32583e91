"""Which copy of a step's measured inputs the forecaster takes (docs/design.md section 4). Pure.

A step's load, solar and weather reach the forecaster twice in a simulation with lookahead: first
in the community's announcement, one step before the observation, then in the observation itself.
The forecaster takes each step once, in order, from whichever copy comes first. An announcement
is taken only right after its predecessor step: one that overtakes the observation before it
(two topics keep no order between them) waits for it. An observation is always taken when it is
new, gap or not (a node that restarted, a gateway without announcements).
"""

from __future__ import annotations


class StepGate:
    """Each step's inputs once, in step order, from the observation or its announcement."""

    def __init__(self):
        self.last: int | None = None  # the newest step taken
        self._held: tuple[int, object] | None = None  # an announcement ahead of its predecessor

    def behind(self, step: int) -> bool:
        """Whether an observation of ``step`` lags the steps taken by more than the copy still in
        flight (the observation before an announcement taken): it goes backwards.
        """
        return self.last is not None and int(step) < self.last - 1

    def offer(self, step: int, item, announced: bool) -> list:
        """The items to process now, in order (none for a repeat or an early announcement)."""
        step = int(step)
        if self.last is not None and step <= self.last:
            return []  # the second copy of a step already taken, or a stale one
        if announced and (self.last is None or step > self.last + 1):
            self._held = (step, item)
            return []
        taken = [item]
        self.last = step
        if self._held is not None:
            held_step, held = self._held
            if held_step == step + 1:
                taken.append(held)
                self.last = held_step
            if held_step <= self.last:
                self._held = None
        return taken
