"""Causal features for the per-lead net-load models.

One function, :meth:`FeatureBuilder.build`, serves both the vectorised training/evaluation path (all
origins of a year, one lead) and the online path (one origin, all leads), so the two agree by
construction.

Causality by construction: a forecast at origin ``k`` may use rows ``0 .. k-1`` only. Every value a
feature reads is fetched by :func:`_past`, which takes a *negative* offset relative to the origin
(``row = k + offset``, ``offset <= -1``) and refuses anything else. Weather at a future target hour
comes from the 6/12/24 h prediction columns of rows already published (the shortest prediction that
reaches the target, as a real forecaster would prefer the freshest forecast).

The target of lead ``h`` (1-based) at origin ``k`` is hour ``t = k + h - 1``.
"""
from __future__ import annotations

import math

import numpy as np

WINDOW = 168
"""Rows of history one forecast reads (the same hour one week before the target, 7-day profiles)."""

N_LAGS = 24
PREDICTION_HORIZONS = (6, 12, 24)
WEATHER_VARIABLES = (
    "outdoor_dry_bulb_temperature",
    "outdoor_relative_humidity",
    "diffuse_solar_irradiance",
    "direct_solar_irradiance",
)
_CALENDAR = ("month", "hour", "day_type")


def _past(array: np.ndarray, origins: np.ndarray, offsets) -> np.ndarray:
    """``array[origins + offsets]`` for offsets < 0 (broadcast); the one causal gate of this module."""
    offsets = np.asarray(offsets)
    if offsets.size and offsets.max() >= 0:
        raise ValueError(f"offsets: non-causal offset {int(offsets.max())} (must be < 0)")
    return array[origins + offsets]


def _same_hour_offset(lead: int, days_back: int = 0) -> int:
    """Offset of the same hour of day as the target, in the most recent published day (or earlier)."""
    days = math.ceil(lead / 24) + days_back
    return lead - 1 - 24 * days


class FeatureBuilder:
    """Builds the feature matrix for given origins and leads from [rows, building] history arrays.

    ``exogenous_names`` locates the weather and calendar columns by name, so the exogenous column order
    of the caller does not matter.
    """

    def __init__(self, exogenous_names):
        self.exogenous_names = tuple(exogenous_names)
        index = {name: i for i, name in enumerate(self.exogenous_names)}
        required = list(WEATHER_VARIABLES) + list(_CALENDAR) + [
            f"{v}_predicted_{h}h" for v in WEATHER_VARIABLES for h in PREDICTION_HORIZONS
        ]
        missing = [name for name in required if name not in index]
        if missing:
            raise ValueError(f"exogenous_names: missing {', '.join(missing)}")
        self._actual = {v: index[v] for v in WEATHER_VARIABLES}
        self._predicted = {
            (v, h): index[f"{v}_predicted_{h}h"] for v in WEATHER_VARIABLES for h in PREDICTION_HORIZONS
        }
        self._calendar = {c: index[c] for c in _CALENDAR}
        self.names = self._feature_names()

    # ------------------------------------------------------------------ names
    @staticmethod
    def _feature_names() -> tuple[str, ...]:
        names = [f"net_lag_{j}" for j in range(1, N_LAGS + 1)]
        names += ["load_lag_1", "solar_lag_1", "net_mean_24h", "net_std_24h", "net_mean_168h",
                  "load_mean_168h", "pv_per_irradiance_168h"]
        names += [f"{v}_now" for v in WEATHER_VARIABLES]
        names += ["net_same_hour_1d", "net_same_hour_2d", "net_same_hour_7d", "net_same_hour_mean_7d",
                  "load_same_hour_1d", "load_same_hour_7d", "solar_same_hour_1d", "solar_same_hour_max_7d"]
        names += [f"{v}_target" for v in WEATHER_VARIABLES]
        names += ["irradiance_target_prev", "irradiance_target_next", "expected_solar_target"]
        names += ["hour_target", "hour_target_sin", "hour_target_cos", "day_type_target", "month"]
        return tuple(names)

    # --------------------------------------------------------------- weather
    def _weather_at(self, exogenous, origins, variable, ahead) -> np.ndarray:
        """``variable`` at ``ahead`` hours after row k-1 (ahead <= 0: a published row), [n_origins]."""
        if ahead <= 0:
            return _past(exogenous, origins, ahead - 1)[:, self._actual[variable]]
        for horizon in PREDICTION_HORIZONS:
            if ahead <= horizon:
                return _past(exogenous, origins, ahead - 1 - horizon)[:, self._predicted[variable, horizon]]
        # Beyond every prediction: the longest prediction of the newest row (hour k+23).
        return _past(exogenous, origins, -1)[:, self._predicted[variable, PREDICTION_HORIZONS[-1]]]

    # ---------------------------------------------------------------- build
    def build(self, load, solar, exogenous, origins, leads) -> np.ndarray:
        """Features [len(leads), len(origins), B, F] from load, solar [rows, B] and exogenous [rows, F].

        Needs ``WINDOW <= origin <= rows`` for every origin; rows at and after each origin are never read.
        """
        load = np.asarray(load, dtype=float)
        solar = np.asarray(solar, dtype=float)
        exogenous = np.asarray(exogenous, dtype=float)
        origins = np.asarray(origins, dtype=np.int64)
        if origins.size and (origins.min() < WINDOW or origins.max() > load.shape[0]):
            raise ValueError(f"origins: must lie in [{WINDOW}, {load.shape[0]}] (history rows)")
        net = load - solar
        n_buildings = load.shape[1]
        base = self._origin_features(net, load, solar, exogenous, origins)  # [O, B, F0]
        per_lead = [
            np.concatenate([base, self._lead_features(net, load, solar, exogenous, origins, int(h), base)], axis=2)
            for h in leads
        ]
        out = np.stack(per_lead) if per_lead else np.empty((0, origins.size, n_buildings, len(self.names)))
        return out

    def _origin_features(self, net, load, solar, exogenous, origins) -> np.ndarray:
        o = origins[:, None]
        n_buildings = net.shape[1]
        lags = _past(net, o, -np.arange(1, N_LAGS + 1))  # [O, 24, B]
        week = _past(net, o, np.arange(-WINDOW, 0))  # [O, 168, B]
        load_week = _past(load, o, np.arange(-WINDOW, 0))
        solar_week = _past(solar, o, np.arange(-WINDOW, 0))
        irr_week = self._irradiance(_past(exogenous, o, np.arange(-WINDOW, 0)))  # [O, 168]
        pv_ratio = solar_week.sum(axis=1) / np.maximum(irr_week.sum(axis=1), 1.0)[:, None]
        now = _past(exogenous, origins, -1)
        columns = [lags.transpose(0, 2, 1)]
        columns += [c[:, :, None] for c in (
            _past(load, origins, -1), _past(solar, origins, -1),
            lags.mean(axis=1), lags.std(axis=1), week.mean(axis=1), load_week.mean(axis=1), pv_ratio,
        )]
        weather_now = np.stack([now[:, self._actual[v]] for v in WEATHER_VARIABLES], axis=1)  # [O, 4]
        columns.append(np.broadcast_to(weather_now[:, None, :], (origins.size, n_buildings, len(WEATHER_VARIABLES))))
        return np.concatenate(columns, axis=2)

    def _irradiance(self, rows) -> np.ndarray:
        return rows[..., self._actual["diffuse_solar_irradiance"]] + rows[..., self._actual["direct_solar_irradiance"]]

    def _lead_features(self, net, load, solar, exogenous, origins, lead, base) -> np.ndarray:
        n_origins, n_buildings = origins.size, net.shape[1]
        d1, d2 = _same_hour_offset(lead), _same_hour_offset(lead, 1)
        w7 = lead - 1 - 168 * math.ceil(lead / 168)
        o = origins[:, None]
        days = d1 - 24 * np.arange(7)
        net_days = _past(net, o, days)  # [O, 7, B]
        per_building = [
            _past(net, origins, d1), _past(net, origins, d2), _past(net, origins, w7), net_days.mean(axis=1),
            _past(load, origins, d1), _past(load, origins, w7), _past(solar, origins, d1),
            _past(solar, o, days).max(axis=1),
        ]
        weather = {v: self._weather_at(exogenous, origins, v, lead) for v in WEATHER_VARIABLES}
        irr = lambda ahead: (self._weather_at(exogenous, origins, "diffuse_solar_irradiance", ahead)
                             + self._weather_at(exogenous, origins, "direct_solar_irradiance", ahead))
        irr_target = weather["diffuse_solar_irradiance"] + weather["direct_solar_irradiance"]
        pv_ratio = base[:, :, self.names.index("pv_per_irradiance_168h")]
        per_building.append(pv_ratio * irr_target[:, None])

        now = _past(exogenous, origins, -1)
        hours_ahead = now[:, self._calendar["hour"]] - 1 + lead  # CityLearn hours run 1..24
        hour = np.mod(hours_ahead, 24) + 1
        day_type = np.mod(now[:, self._calendar["day_type"]] - 1 + hours_ahead // 24, 7) + 1
        shared = [*(weather[v] for v in WEATHER_VARIABLES), irr(lead - 1), irr(lead + 1)]
        calendar = [hour, np.sin(2 * np.pi * hour / 24), np.cos(2 * np.pi * hour / 24), day_type,
                    now[:, self._calendar["month"]]]
        pb = np.stack(per_building, axis=2)  # [O, B, n_pb]
        sh = np.stack(shared, axis=1)[:, None, :]
        cal = np.stack(calendar, axis=1)[:, None, :]
        # Order must follow _feature_names: per-building same-hour block (8), weather at target (4),
        # irradiance prev/next (2), expected solar (1), calendar (5).
        return np.concatenate([
            pb[:, :, :8],
            np.broadcast_to(sh[:, :, :4], (n_origins, n_buildings, 4)),
            np.broadcast_to(sh[:, :, 4:], (n_origins, n_buildings, 2)),
            pb[:, :, 8:],
            np.broadcast_to(cal, (n_origins, n_buildings, cal.shape[2])),
        ], axis=2)
