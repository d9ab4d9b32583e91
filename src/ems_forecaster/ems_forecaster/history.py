"""A bounded rolling buffer of the observations the forecaster has received, one row per step."""

from __future__ import annotations

import dataclasses

import numpy as np

from .features import check_steps_per_hour


@dataclasses.dataclass(frozen=True)
class HistoryArrays:
    """Rows oldest first: load, solar [rows, B], exogenous [rows, F]."""

    load: np.ndarray
    solar: np.ndarray
    exogenous: np.ndarray


class History:
    """The newest ``window`` steps (rows) of per-building load and solar and the exogenous row.

    ``append`` takes step ``step``'s observation (published at the start of step ``step + 1``);
    steps must be consecutive. ``steps_per_hour``: rows per hour (1 = 60-min steps), for the days
    of :meth:`padded`. Invalid input raises ValueError naming the offending field.
    """

    def __init__(self, n_buildings: int, exogenous_names, window: int, *, steps_per_hour: int = 1):
        if n_buildings < 1:
            raise ValueError("n_buildings: must be >= 1")
        if window < 1:
            raise ValueError("window: must be >= 1")
        self.steps_per_day = 24 * check_steps_per_hour(steps_per_hour)
        self.n_buildings = int(n_buildings)
        self.exogenous_names = tuple(exogenous_names)
        self.window = int(window)
        self._load = np.empty((self.window, self.n_buildings))
        self._solar = np.empty((self.window, self.n_buildings))
        self._exogenous = np.empty((self.window, len(self.exogenous_names)))
        self.n_rows = 0
        self.last_step: int | None = None

    def append(self, step: int, load_b, solar_b, exogenous_row) -> None:
        """Store step ``step``'s observation, dropping the oldest row when full."""
        step = int(step)
        if self.last_step is not None and step != self.last_step + 1:
            raise ValueError(
                f"step: got {step}, expected {self.last_step + 1} (steps must be consecutive)"
            )
        values = {
            "load_b": _checked("load_b", load_b, self.n_buildings),
            "solar_b": _checked("solar_b", solar_b, self.n_buildings),
            "exogenous_row": _checked("exogenous_row", exogenous_row, len(self.exogenous_names)),
        }
        if self.n_rows == self.window:  # full: drop the oldest row
            for buffer in (self._load, self._solar, self._exogenous):
                buffer[:-1] = buffer[1:]
            self.n_rows -= 1
        self._load[self.n_rows] = values["load_b"]
        self._solar[self.n_rows] = values["solar_b"]
        self._exogenous[self.n_rows] = values["exogenous_row"]
        self.n_rows += 1
        self.last_step = step

    def arrays(self) -> HistoryArrays:
        """The stored rows (copies), oldest first."""
        n = self.n_rows
        return HistoryArrays(
            self._load[:n].copy(), self._solar[:n].copy(), self._exogenous[:n].copy()
        )

    def padded(self, rows: int) -> HistoryArrays:
        """At least ``rows`` rows: when fewer are stored, the stored block is repeated backwards.

        The repeat period is the largest whole number of days stored (or everything stored, under a
        day), so padded rows keep their time of day: a seasonal-naive cold start. Padding only ever
        copies observed rows, so it cannot leak the future.
        """
        if self.n_rows == 0:
            raise ValueError("history: no observation yet")
        stored = self.arrays()
        missing = rows - self.n_rows
        if missing <= 0:
            return stored
        per_day = self.steps_per_day
        period = per_day * (self.n_rows // per_day) or self.n_rows
        source = np.concatenate([np.mod(np.arange(-missing, 0), period), np.arange(self.n_rows)])
        return HistoryArrays(stored.load[source], stored.solar[source], stored.exogenous[source])


def _checked(field: str, values, length: int) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.shape != (length,):
        raise ValueError(f"{field}: expected shape ({length},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(
            f"{field}: non-finite value at index {int(np.flatnonzero(~np.isfinite(array))[0])}"
        )
    return array
