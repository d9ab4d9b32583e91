"""Causal features for the per-lead net-load models.

One function, :meth:`FeatureBuilder.build`, serves both the vectorised training/evaluation path
(all origins of a year, one lead) and the online path (one origin, all leads), so the two agree by
construction.

Causality by construction: a forecast at origin ``k`` may use rows ``0 .. k-1`` only. Every value a
feature reads is indexed through :func:`_rows`, which takes a *negative* offset relative to the
origin (``row = k + offset``, ``offset <= -1``) and refuses anything else. Weather at a future
target hour comes from the 6/12/24 h prediction columns of rows already published (the shortest
prediction that reaches the target, as a real forecaster would prefer the freshest forecast).

The target of lead ``h`` (1-based) at origin ``k`` is step ``t = k + h - 1``.

Control steps: one row is one step of ``60 / steps_per_hour`` minutes (``steps_per_hour`` = 1, 2,
4, ...; 1 = hourly, the CityLearn data). Every feature keeps its meaning in *hours*, so the feature
columns (names and count) are the same at every step: the lags ``net_lag_j`` are the mean net load
of the j-th hour back (its ``steps_per_hour`` steps), the 24 h / 168 h statistics read a day / a
week of steps, "same hour" is the same time of day (the same step) 1, 2 or 7 days back, the
weather of a target ``h`` steps ahead is ``h / steps_per_hour`` hours ahead, the irradiance
before / after the target an hour before / after it, and the calendar ``hour`` column holds the
fractional local hour + 1 (``1 .. 24 + (steps_per_hour - 1) / steps_per_hour``). kWh features are
per step. At ``steps_per_hour = 1`` every value is computed exactly as before the parameter
existed (the same operations in the same order).
"""

from __future__ import annotations

import math

import numpy as np

WINDOW = 168
"""Hours of history one forecast reads (the same hour a week before the target, 7-day profiles);
:func:`window_rows` gives them in rows (steps).
"""

N_LAGS = 24
"""Hourly lags of the net load (hours, whatever the step)."""
PREDICTION_HORIZONS = (6, 12, 24)
"""Hours ahead of the weather prediction columns ``<variable>_predicted_<hours>h``."""
WEATHER_VARIABLES = (
    "outdoor_dry_bulb_temperature",
    "outdoor_relative_humidity",
    "diffuse_solar_irradiance",
    "direct_solar_irradiance",
)
_CALENDAR = ("month", "hour", "day_type")

FEATURE_NAMES = (
    *(f"net_lag_{j}" for j in range(1, N_LAGS + 1)),
    "load_lag_1",
    "solar_lag_1",
    "net_mean_24h",
    "net_std_24h",
    "net_mean_168h",
    "load_mean_168h",
    "pv_per_irradiance_168h",
    *(f"{v}_now" for v in WEATHER_VARIABLES),
    "net_same_hour_1d",
    "net_same_hour_2d",
    "net_same_hour_7d",
    "net_same_hour_mean_7d",
    "load_same_hour_1d",
    "load_same_hour_7d",
    "solar_same_hour_1d",
    "solar_same_hour_max_7d",
    *(f"{v}_target" for v in WEATHER_VARIABLES),
    "irradiance_target_prev",
    "irradiance_target_next",
    "expected_solar_target",
    "hour_target",
    "hour_target_sin",
    "hour_target_cos",
    "day_type_target",
    "month",
)


def check_steps_per_hour(steps_per_hour) -> int:
    """``steps_per_hour`` as an int, if it is a whole number >= 1; else ValueError naming it."""
    if isinstance(steps_per_hour, bool) or not isinstance(steps_per_hour, (int, np.integer)):
        raise ValueError(f"steps_per_hour: {steps_per_hour!r} is not an int (1 = 60-min steps)")
    if steps_per_hour < 1:
        raise ValueError(f"steps_per_hour: {steps_per_hour} must be >= 1 (1 = 60-min steps)")
    return int(steps_per_hour)


def window_rows(steps_per_hour: int = 1) -> int:
    """Rows of history one forecast reads at ``steps_per_hour``: a week of steps."""
    return WINDOW * check_steps_per_hour(steps_per_hour)


def step_minutes(steps_per_hour: int) -> str:
    """``steps_per_hour`` for messages: ``"4 steps per hour (15-min)"``."""
    return f"{steps_per_hour} steps per hour ({60 / steps_per_hour:g}-min)"


def _rows(origins: np.ndarray, offsets) -> np.ndarray:
    """Row indices ``origins + offsets`` (broadcast) for offsets < 0: the one causal gate of this
    module.
    """
    offsets = np.asarray(offsets)
    if offsets.size and offsets.max() >= 0:
        raise ValueError(f"offsets: non-causal offset {int(offsets.max())} (must be < 0)")
    return origins + offsets


def _past(array: np.ndarray, origins: np.ndarray, offsets) -> np.ndarray:
    return array[_rows(origins, offsets)]


def _same_hour_offset(lead: int, days_back: int = 0, steps_per_hour: int = 1) -> int:
    """Offset of the same time of day as the target, in the newest published day (or earlier)."""
    steps_per_day = 24 * steps_per_hour
    days = math.ceil(lead / steps_per_day) + days_back
    return lead - 1 - steps_per_day * days


def _hour_means(rows: np.ndarray, steps_per_hour: int) -> np.ndarray:
    """Rows [O, hours * steps_per_hour, B], newest first, to each hour's mean [O, hours, B]."""
    if steps_per_hour == 1:
        return rows
    o, n, b = rows.shape
    return rows.reshape(o, n // steps_per_hour, steps_per_hour, b).mean(axis=2)


ENERGY_FEATURES = tuple(
    name
    for name in FEATURE_NAMES
    if name.startswith(("net_", "load_", "solar_", "expected_")) and name != "load_mean_168h"
)
"""Per-building kWh features; the model divides them (and the target) by ``load_mean_168h``."""
LEVEL_FEATURE = "load_mean_168h"


class FeatureBuilder:
    """Builds the feature matrix for given origins and leads from [rows, building] history arrays.

    ``exogenous_names`` locates the weather and calendar columns by name, so the exogenous column
    order of the caller does not matter. ``steps_per_hour``: rows per hour (1 = hourly rows).
    """

    def __init__(self, exogenous_names, *, steps_per_hour: int = 1):
        self.steps_per_hour = check_steps_per_hour(steps_per_hour)
        self.steps_per_day = 24 * self.steps_per_hour
        self.window = window_rows(self.steps_per_hour)
        """Rows of history a forecast reads (``WINDOW`` hours)."""
        self.exogenous_names = tuple(exogenous_names)
        index = {name: i for i, name in enumerate(self.exogenous_names)}
        required = (
            list(WEATHER_VARIABLES)
            + list(_CALENDAR)
            + [f"{v}_predicted_{h}h" for v in WEATHER_VARIABLES for h in PREDICTION_HORIZONS]
        )
        missing = [name for name in required if name not in index]
        if missing:
            raise ValueError(f"exogenous_names: missing {', '.join(missing)}")
        self._actual = {v: index[v] for v in WEATHER_VARIABLES}
        self._predicted = {
            (v, h): index[f"{v}_predicted_{h}h"]
            for v in WEATHER_VARIABLES
            for h in PREDICTION_HORIZONS
        }
        self._calendar = {c: index[c] for c in _CALENDAR}
        self.names = FEATURE_NAMES

    # ---------------------------------------------------------------- build
    def build(self, load, solar, exogenous, origins, leads) -> np.ndarray:
        """Features [len(leads), len(origins), B, F] from load, solar [rows, B] and exogenous
        [rows, F].

        Needs ``window <= origin <= rows`` for every origin; rows at and after each origin are
        never read. Vectorised over origins and leads alike: training calls it with every origin
        and one lead, the online forecaster with one origin and every lead.
        """
        return next(self.build_each_lead(load, solar, exogenous, origins, [leads]))

    def build_each_lead(self, load, solar, exogenous, origins, leads):
        """``build(..., [lead])`` for each lead of ``leads`` in turn (or each group of leads),
        the columns that do not depend on the lead computed once: many origins at every lead
        without holding [L, O, B, F] at once.
        """
        load = np.asarray(load, dtype=float)
        solar = np.asarray(solar, dtype=float)
        exogenous = np.asarray(exogenous, dtype=float)
        origins = np.asarray(origins, dtype=np.int64)
        groups = [np.atleast_1d(np.asarray(g, dtype=np.int64)) for g in leads]
        if origins.size and (origins.min() < self.window or origins.max() > load.shape[0]):
            raise ValueError(
                f"origins: must lie in [{self.window}, {load.shape[0]}] (history rows)"
            )
        if any(g.size and g.min() < 1 for g in groups):
            raise ValueError("leads: must be >= 1")
        net = load - solar
        base = self._origin_columns(net, load, solar, exogenous, origins)
        for group in groups:
            columns = dict(base)
            columns.update(self._lead_columns(net, load, solar, exogenous, origins, group, base))
            shape = (group.size, origins.size, load.shape[1])
            yield np.stack([np.broadcast_to(columns[n], shape) for n in self.names], axis=-1)

    def _origin_columns(self, net, load, solar, exogenous, origins) -> dict[str, np.ndarray]:
        """Columns independent of the lead: [O, B] per building, [O, 1] shared by buildings."""
        o = origins[:, None]
        day = _past(net, o, -np.arange(1, N_LAGS * self.steps_per_hour + 1))  # [O, 24 h, B]
        lags = _hour_means(day, self.steps_per_hour)  # [O, 24, B]
        week = np.arange(-self.window, 0)
        # the series first, then its windows: two columns gathered, not every exogenous one
        irradiance_week = _past(self._irradiance(exogenous), o, week)  # [O, 168 h]
        now = _past(exogenous, origins, -1)
        columns = {f"net_lag_{j}": lags[:, j - 1] for j in range(1, N_LAGS + 1)}
        columns.update(
            load_lag_1=_past(load, origins, -1),
            solar_lag_1=_past(solar, origins, -1),
            net_mean_24h=day.mean(axis=1),
            net_std_24h=day.std(axis=1),
            net_mean_168h=_past(net, o, week).mean(axis=1),
            load_mean_168h=_past(load, o, week).mean(axis=1),
            # PV size and orientation of this building, from its own past week: kWh per W/m2.
            pv_per_irradiance_168h=_past(solar, o, week).sum(axis=1)
            / np.maximum(irradiance_week.sum(axis=1), 1.0)[:, None],
        )
        columns.update({f"{v}_now": now[:, self._actual[v], None] for v in WEATHER_VARIABLES})
        return columns

    def _lead_columns(
        self, net, load, solar, exogenous, origins, leads, base
    ) -> dict[str, np.ndarray]:
        """Columns of the target step: [L, O, B] per building, [L, O, 1] shared by buildings."""
        o = origins[None, :]  # [1, O]
        s, per_day, window = self.steps_per_hour, self.steps_per_day, self.window
        day1 = np.array([_same_hour_offset(h, 0, s) for h in leads], dtype=np.int64)[:, None]
        week1 = np.array([h - 1 - window * math.ceil(h / window) for h in leads], dtype=np.int64)[
            :, None
        ]  # [L, 1]
        days = (day1 - per_day * np.arange(7))[:, None, :]  # [L, 1, 7]
        weather = {v: self._weather_at(exogenous, origins, v, leads) for v in WEATHER_VARIABLES}
        irradiance = weather["diffuse_solar_irradiance"] + weather["direct_solar_irradiance"]
        now = _past(exogenous, origins, -1)
        # Steps from the newest row's local midnight to the target. CityLearn hours run 1..24; at
        # finer steps the column holds hour + 1 + minute / 60, rounded here to the step grid (an
        # integer-valued float, so at 60-min steps these are the hours of before, bit for bit).
        steps_ahead = np.round((now[None, :, self._calendar["hour"]] - 1) * s) + leads[:, None]
        hour = np.mod(steps_ahead, per_day) / s + 1  # fractional at finer steps
        columns = dict(
            net_same_hour_1d=_past(net, o, day1),
            net_same_hour_2d=_past(net, o, day1 - per_day),
            net_same_hour_7d=_past(net, o, week1),
            net_same_hour_mean_7d=_past(net, o[..., None], days).mean(axis=2),
            load_same_hour_1d=_past(load, o, day1),
            load_same_hour_7d=_past(load, o, week1),
            solar_same_hour_1d=_past(solar, o, day1),
            solar_same_hour_max_7d=_past(solar, o[..., None], days).max(axis=2),
            # An hour before / after the target (its neighbouring hours at any step).
            irradiance_target_prev=self._irradiance_ahead(exogenous, origins, leads - s)[
                ..., None
            ],
            irradiance_target_next=self._irradiance_ahead(exogenous, origins, leads + s)[
                ..., None
            ],
            expected_solar_target=base["pv_per_irradiance_168h"][None] * irradiance[..., None],
            hour_target=hour[..., None],
            hour_target_sin=np.sin(2 * np.pi * hour / 24)[..., None],
            hour_target_cos=np.cos(2 * np.pi * hour / 24)[..., None],
            # Day types 1..7 cycle at midnight (the 2022 data has no holiday type 8).
            day_type_target=(
                np.mod(now[None, :, self._calendar["day_type"]] - 1 + steps_ahead // per_day, 7)
                + 1
            )[..., None],
            month=now[:, self._calendar["month"], None],
        )
        columns.update({f"{v}_target": weather[v][..., None] for v in WEATHER_VARIABLES})
        return columns

    # --------------------------------------------------------------- weather
    def _irradiance(self, rows) -> np.ndarray:
        return (
            rows[..., self._actual["diffuse_solar_irradiance"]]
            + rows[..., self._actual["direct_solar_irradiance"]]
        )

    def _irradiance_ahead(self, exogenous, origins, aheads) -> np.ndarray:
        return self._weather_at(
            exogenous, origins, "diffuse_solar_irradiance", aheads
        ) + self._weather_at(exogenous, origins, "direct_solar_irradiance", aheads)

    def _weather_at(self, exogenous, origins, variable, aheads) -> np.ndarray:
        """``variable`` at ``aheads`` [L] steps after row k-1 (<= 0: a published row), [L, O]."""
        offsets, columns = zip(*(self._weather_source(variable, int(a)) for a in aheads))
        offsets = np.array(offsets, dtype=np.int64)[:, None]
        return exogenous[_rows(origins[None, :], offsets), np.array(columns)[:, None]]

    def _weather_source(self, variable, ahead) -> tuple[int, int]:
        """(row offset from origin, column) holding ``variable`` ``ahead`` steps after row k-1.

        The ``<hours>h`` prediction of a row is for ``hours * steps_per_hour`` steps after it.
        """
        if ahead <= 0:
            return ahead - 1, self._actual[variable]
        for horizon in PREDICTION_HORIZONS:
            steps = horizon * self.steps_per_hour
            if ahead <= steps:
                return ahead - 1 - steps, self._predicted[variable, horizon]
        # Beyond every prediction: the longest prediction of the newest row (24 h after it).
        return -1, self._predicted[variable, PREDICTION_HORIZONS[-1]]
