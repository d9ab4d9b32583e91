"""When the forecaster revises, and what it issues (DESIGN.md section 4). Pure core.

At hours with (k - first_step) % v_f == 0 it issues a forecast with horizon H_F = H + v_f - 1,
so that the optimiser still has H hours ahead until the next revision.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class IssuedForecast:
    origin_step: int
    next_origin_step: int
    point: np.ndarray  # [B, H_F]
    scenarios: np.ndarray  # [N, B, H_F]
    weights: np.ndarray  # [N]
    method: str

    @property
    def horizon(self) -> int:
        return self.point.shape[1]


class ForecastService:
    """Feeds observations to a forecaster and issues forecasts on the revision schedule.

    With a scenario ``generator`` each issue carries its N equiprobable scenarios around the point
    forecast; ``level`` (if given) returns the buildings' load levels the generator scales by.

    Stability-aware revision (``revision_blend`` = w > 0): each fresh point forecast is blended
    with the previous issue on the target hours both cover, with a weight that rises linearly from
    0 at the first lead to w at the last: the near leads, which the plan applies, stay fresh; the far
    ones change less from issue to issue (lower MAC_V). Causal: it reads only the previous issue.
    """

    def __init__(self, forecaster, v_f: int, horizon: int, first_step: int, method: str,
                 generator=None, level=None, revision_blend: float = 0.0):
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

    @property
    def n_leads(self) -> int:
        return self.horizon + self.v_f - 1

    def is_revision_step(self, step: int) -> bool:
        return step >= self.first_step and (step - self.first_step) % self.v_f == 0

    def on_observation(self, step: int, load_kwh, solar_kwh, exogenous_row) -> IssuedForecast | None:
        """Take hour step-1's data (published at the start of hour ``step``); maybe issue a forecast."""
        self.forecaster.observe(step - 1, np.asarray(load_kwh, float), np.asarray(solar_kwh, float),
                                np.asarray(exogenous_row, float))
        if not self.is_revision_step(step):
            return None
        point = np.ascontiguousarray(self.forecaster.forecast(step, self.n_leads), dtype=float)
        if self.revision_blend and self._last is not None:
            shift = step - self._last.origin_step
            overlap = self.n_leads - shift
            if overlap > 0:
                w = self.revision_blend * np.arange(self.n_leads)[:overlap] / max(1, self.n_leads - 1)
                point[:, :overlap] = (1.0 - w) * point[:, :overlap] + w * self._last.point[:, shift:]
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
