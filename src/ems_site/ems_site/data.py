"""The arrays the cores run on: one site's data on its regular grid of control steps.

Every reader (the site loader, the CityLearn importer, the bag reader) produces a
:class:`CommunityData`; the simulator, forecaster, optimiser and gateway read nothing else.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import pandas as pd

WEATHER_VARIABLES = (
    "outdoor_dry_bulb_temperature",
    "outdoor_relative_humidity",
    "diffuse_solar_irradiance",
    "direct_solar_irradiance",
)
PREDICTION_HOURS = (6, 12, 24)
"""The weather forecast leads (hours) the exogenous columns carry, as CityLearn's files do."""
CALENDAR_COLUMNS = ("month", "hour", "day_type", "daylight_savings_status")
WEATHER_COLUMNS = WEATHER_VARIABLES + tuple(
    f"{v}_predicted_{h}h" for v in WEATHER_VARIABLES for h in PREDICTION_HOURS
)
EXOGENOUS_COLUMNS = WEATHER_COLUMNS + CALENDAR_COLUMNS
KPI_WINDOWS = ("months", "blocks")
"""Load-factor windows: calendar months in the site's zone, or CityLearn's 730-hour blocks."""


class SiteError(ValueError):
    """A site, file, row or value that cannot be used; the message names it."""


@dataclasses.dataclass(frozen=True)
class BatterySpec:
    """One building's battery attributes."""

    capacity_kwh: float
    nominal_power_kw: float
    efficiency: float
    capacity_loss_coefficient: float
    loss_coefficient: float


@dataclasses.dataclass(frozen=True)
class CommunityData:
    """A site's data on its grid of steps. Arrays are [step] or [step, building]; energies are
    kWh per step, prices per kWh.
    """

    phase: str  # the site's name (a CityLearn 2022 phase: "1", "2", "3", "all")
    building_ids: tuple[str, ...]
    non_shiftable_load_kwh: np.ndarray  # [T, B]
    solar_generation_kwh: np.ndarray  # [T, B], >= 0
    price_per_kwh: np.ndarray  # [T], the import price
    carbon_kg_per_kwh: np.ndarray  # [T]
    exogenous: np.ndarray  # [T, len(EXOGENOUS_COLUMNS)]
    batteries: tuple[BatterySpec, ...]
    step_minutes: int = 60
    time_zone: str = "UTC"
    timestamps: pd.DatetimeIndex | None = None  # interval starts, tz-aware; None: unknown
    export_price_per_kwh: np.ndarray | None = None  # [T]; None: an export earns nothing
    filled: np.ndarray | None = None  # [T, B] True where a short gap was filled
    kpi_windows: str = "blocks"  # load-factor windows: KPI_WINDOWS

    def window_labels(self) -> np.ndarray | None:
        """Each step's load-factor window label for ``kpi_windows = "months"`` (the local
        calendar month), else None (CityLearn's 730-hour blocks from the run's first step).
        """
        if self.kpi_windows != "months" or self.timestamps is None:
            return None
        local = self.local_times()
        return (local.year * 12 + local.month - 1).to_numpy(np.int64)

    @property
    def n_steps(self) -> int:
        """The number of steps of data."""
        return self.price_per_kwh.shape[0]

    @property
    def step_hours(self) -> float:
        """The control step in hours."""
        return self.step_minutes / 60.0

    @property
    def steps_per_hour(self) -> int:
        """Steps per hour (the step divides an hour)."""
        return 60 // self.step_minutes

    @property
    def uncontrollable_net_load_kwh(self) -> np.ndarray:
        """What the forecaster predicts: non-shiftable load minus solar, [T, B]."""
        return self.non_shiftable_load_kwh - self.solar_generation_kwh

    def local_times(self) -> pd.DatetimeIndex:
        """Each step's start in the site's local time (a plain step count if unknown)."""
        if self.timestamps is None:
            return pd.RangeIndex(self.n_steps)
        return self.timestamps.tz_convert(self.time_zone)

    def select(self, building_ids: Sequence[str]) -> "CommunityData":
        """The same data for only ``building_ids``, in that order."""
        idx = [self.building_ids.index(b) for b in building_ids]
        return dataclasses.replace(
            self,
            building_ids=tuple(building_ids),
            non_shiftable_load_kwh=self.non_shiftable_load_kwh[:, idx],
            solar_generation_kwh=self.solar_generation_kwh[:, idx],
            batteries=tuple(self.batteries[i] for i in idx),
            filled=None if self.filled is None else self.filled[:, idx],
        )


def calendar(timestamps: pd.DatetimeIndex, time_zone: str, holidays=()) -> np.ndarray:
    """The calendar columns of each step [T, 4], from its local start time.

    CityLearn's convention, which the 2022 files follow: ``hour`` is 1..24 for the hour that
    starts at 0..23 o'clock (fractional within it at sub-hourly steps: 1.25 starts at 00:15),
    ``day_type`` is 1 (Monday) .. 7 (Sunday) and 8 on a holiday, ``month`` is the start's month,
    ``daylight_savings_status`` is 1 while summer time is in force.
    """
    local = timestamps.tz_convert(time_zone)
    hour = local.hour + 1 + local.minute / 60.0
    day_type = (local.day_of_week + 1).to_numpy(float)
    if len(holidays):
        dates = pd.Index(local.date)
        day_type[dates.isin(pd.Index(pd.to_datetime(list(holidays)).date))] = 8.0
    # one dst() call per distinct UTC offset: the steps sharing an offset share summer time
    offset = (local.tz_localize(None) - timestamps.tz_convert("UTC").tz_localize(None)).to_numpy()
    _, first, which = np.unique(offset, return_index=True, return_inverse=True)
    dst = np.array([bool(local[i].dst()) for i in first], float)[which.ravel()]
    return np.column_stack([local.month.to_numpy(float), np.asarray(hour, float), day_type, dst])
