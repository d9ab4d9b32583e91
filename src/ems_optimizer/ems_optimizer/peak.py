"""The running peak of each load-factor window: the reference M_t of the FHC's peak term.

The load-factor KPI scores each window by its mean over its maximum (ems_metrics.kpis): blocks of
``window`` steps counted from the run's first hour, or a site's calendar months (a label per
step of the data, ``CommunityData.window_labels``). Inside a window only a new maximum costs, so
the planner prices hour t's district net consumption against the highest value measured so far
in t's window. Hours of a window nothing has been measured in yet (the first hour of a window, the
hours of the next one, hours past the data's labels) stay out of the term. Pure core.
"""

from __future__ import annotations

import numpy as np


class RunningPeaks:
    """The highest measured district net consumption per load-factor window: blocks of
    ``window`` steps from ``first_step`` (the run's uncontrolled first hour, as the metrics count
    it), or consecutive equal ``labels`` (one per step of the data).
    """

    def __init__(self, first_step: int, window: int | None = None, labels=None):
        if (window is None) == (labels is None):
            raise ValueError("window or labels: give one, not both")
        if window is not None and window < 1:
            raise ValueError(f"window: expected a whole number of steps >= 1, got {window}")
        self.first_step = int(first_step)
        self.window = None if window is None else int(window)
        self.labels = None if labels is None else np.asarray(labels)
        self._peak: dict = {}
        self._last = None  # the newest window observed

    def window_of(self, hour: int):
        """Hour ``hour``'s window (a block index or a label); None where it has none."""
        if self.labels is None:
            return (int(hour) - self.first_step) // self.window
        return self.labels[hour].item() if 0 <= hour < len(self.labels) else None

    def observe(self, hour: int, district_net_kwh: float) -> None:
        """Take the measured district net consumption of hour ``hour`` (ignored before the run)."""
        w = self.window_of(hour)
        if hour < self.first_step or w is None or not np.isfinite(district_net_kwh):
            return
        if w not in self._peak:
            self._peak = {k: v for k, v in self._peak.items() if k == self._last}  # two kept
            self._last = w
        self._peak[w] = max(self._peak.get(w, -np.inf), float(district_net_kwh))

    def reference(self, step: int, horizon: int) -> np.ndarray:
        """M_t for hours ``step`` .. ``step + horizon - 1``: the peak so far of the window the
        plan starts in, for its hours in that window; inf (out of the term) elsewhere.
        """
        now = self.window_of(step)
        peak = self._peak.get(now, np.inf) if now is not None else np.inf
        same = [self.window_of(h) == now for h in range(step, step + horizon)]
        return np.where(same, peak, np.inf)
