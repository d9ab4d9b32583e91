"""When the forecaster revises, and what it issues (docs/design.md section 4). Pure core.

At hours with (k - first_step) % v_f == 0 it issues a forecast with horizon H_F = H + v_f - 1,
so that the optimiser still has H hours ahead until the next revision.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class IssuedForecast:
    """One issued forecast: point, scenarios and weights, and the origin of the next one."""

    origin_step: int
    next_origin_step: int
    point: np.ndarray  # [B, H_F]
    scenarios: np.ndarray  # [N, B, H_F]
    weights: np.ndarray  # [N]
    method: str

    @property
    def horizon(self) -> int:
        """Hours the forecast covers (H_F)."""
        return self.point.shape[1]


class ForecastService:
    """Feeds observations to a forecaster and issues forecasts on the revision schedule.

    With a scenario ``generator`` each issue carries its N equiprobable scenarios around the point
    forecast; ``level`` (if given) returns the buildings' load levels the generator scales by.

    Stability-aware revision (``revision_blend`` = w > 0): each fresh point forecast is blended
    with the previous issue on the target hours both cover, with a weight that rises linearly from
    0 at the first lead to w at the last: the near leads, which the plan applies, stay fresh; the
    far ones change less from issue to issue (lower MAC_V). Causal: it reads only the previous
    issue.
    """

    def __init__(
        self,
        forecaster,
        v_f: int,
        horizon: int,
        first_step: int,
        method: str,
        generator=None,
        level=None,
        revision_blend: float = 0.0,
    ):
        if v_f < 1 or horizon < 1:
            raise ValueError(f"v_f, horizon: must be >= 1, got {v_f}, {horizon}")
        if not 0.0 <= revision_blend < 1.0:
            raise ValueError(f"revision_blend: expected a weight in [0, 1), got {revision_blend}")
        self.revision_blend = float(revision_blend)
        self._last: IssuedForecast | None = None
        self.forecaster = forecaster
        self.v_f = int(v_f)
        self.horizon = int(horizon)
        self.first_step = int(first_step)
        self.method = method
        self.generator = generator
        self.level = level
        # buildings, exogenous values: a model's columns, else fixed by the first observation taken
        names = getattr(getattr(forecaster, "model", None), "exogenous_names", None)
        self._sizes: tuple[int | None, int | None] = (
            None,
            len(names) if names is not None else None,
        )

    @property
    def n_leads(self) -> int:
        """Leads of each forecast: H + v_f - 1, so the optimiser keeps H hours until the next."""
        return self.horizon + self.v_f - 1

    def is_revision_step(self, step: int) -> bool:
        """Whether a forecast is issued at hour ``step``."""
        return step >= self.first_step and (step - self.first_step) % self.v_f == 0

    def on_observation(
        self, step: int, load_kwh, solar_kwh, exogenous_row
    ) -> IssuedForecast | None:
        """Take hour step-1's data (published at the start of hour ``step``); maybe issue a
        forecast.

        Input that cannot be used raises ValueError naming the field before anything is stored (a
        step past a gap would otherwise reset the forecaster's history first), so the next valid
        observation gives what it would have given without the rejected one.
        """
        load = _checked("non_shiftable_load_kwh", load_kwh, self._sizes[0])
        solar = _checked("solar_generation_kwh", solar_kwh, load.shape[0])
        exogenous = _checked("exogenous_values", exogenous_row, self._sizes[1])
        self.forecaster.observe(step - 1, load, solar, exogenous)
        self._sizes = (load.shape[0], exogenous.shape[0])
        if not self.is_revision_step(step):
            return None
        point = np.ascontiguousarray(self.forecaster.forecast(step, self.n_leads), dtype=float)
        if not np.all(
            np.isfinite(point)
        ):  # a backstop: bounded, finite input should never get here
            raise ValueError(f"point: the forecast of origin {step} has non-finite values")
        if self.revision_blend and self._last is not None:
            shift = step - self._last.origin_step
            overlap = self.n_leads - shift
            if overlap > 0:
                w = (
                    self.revision_blend
                    * np.arange(self.n_leads)[:overlap]
                    / max(1, self.n_leads - 1)
                )
                point[:, :overlap] = (1.0 - w) * point[:, :overlap] + w * self._last.point[
                    :, shift:
                ]
        if self.generator is None:
            scenarios = point[np.newaxis]
        else:
            level = None if self.level is None else self.level()
            scenarios = np.ascontiguousarray(self.generator.draw(step, point, level))
        n = scenarios.shape[0]
        self._last = IssuedForecast(
            origin_step=step,
            next_origin_step=step + self.v_f,
            point=point,
            scenarios=scenarios,
            weights=np.full(n, 1.0 / n),
            method=self.method,
        )
        return self._last


# Beyond this magnitude (kWh per building and hour, or an exogenous value) an input is a unit or
# encoding error, not data; the model's features square it, so it would overflow into inf.
MAX_ABS = 1e6


def _checked(field: str, values, length: int | None) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 1 or array.size < 1 or (length is not None and array.shape != (length,)):
        raise ValueError(
            f"{field}: expected shape ({length if length is not None else 'n >= 1'},), "
            f"got {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(
            f"{field}: non-finite value at index {int(np.flatnonzero(~np.isfinite(array))[0])}"
        )
    if np.max(np.abs(array)) > MAX_ABS:
        raise ValueError(
            f"{field}: |value| {np.max(np.abs(array)):.3g} > {MAX_ABS:g} (wrong units?)"
        )
    return array
