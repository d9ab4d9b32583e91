"""Train the forecaster on a CityLearn phase, score it out of sample (vectorised, all origins)."""

from __future__ import annotations

import numpy as np

from ems_sim.dataset import EXOGENOUS_COLUMNS, load_phase

from . import parallel
from .features import WINDOW
from .model import NetLoadForecaster


def train_from_phase(
    phase: str = "1",
    buildings=None,
    n_leads: int = 24,
    seed: int = 0,
    path=None,
    progress: bool = True,
    **model_options,
) -> NetLoadForecaster:
    """Fit a global model on the buildings of ``phase`` (in-sample: 1); save it to ``path`` if
    given.
    """
    data = load_phase(phase, buildings)
    return _fit_all(NetLoadForecaster(n_leads, seed=seed, **model_options), data, path, progress)


def _fit_all(model: NetLoadForecaster, data, path, progress: bool) -> NetLoadForecaster:
    """``model`` fitted on every step of ``data`` (on every core); saved to ``path`` if given."""
    model = parallel.fit(
        model,
        data.non_shiftable_load_kwh,
        data.solar_generation_kwh,
        data.exogenous,
        EXOGENOUS_COLUMNS,
        describe(data),
        progress,
    )
    if path is not None:
        from . import store

        store.save(model, path)
    return model


def describe(data) -> dict:
    """What a model was fitted on, as its file records it (a cached model is current for it
    only).
    """
    return {"phase": data.phase, "buildings": list(data.building_ids), "hours": int(data.n_steps)}


def evaluate(
    model: NetLoadForecaster, phase: str = "3", buildings=None, n_leads: int | None = None
) -> dict:
    """Out-of-sample MAE (kWh), overall and by lead, over buildings and origins
    WINDOW .. T-n_leads.

    Every lead is scored on the same origins, so the by-lead values are comparable.
    """
    n_leads = model.n_leads if n_leads is None else int(n_leads)
    data = load_phase(phase, buildings)
    net = data.uncontrollable_net_load_kwh
    origins = np.arange(WINDOW, net.shape[0] - n_leads + 1)
    forecast = model.predict_origins(
        data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous, origins, n_leads
    )  # [O, B, L]
    actual = net[origins[:, None] + np.arange(n_leads)].transpose(0, 2, 1)
    error = np.abs(forecast - actual)
    return {
        "phase": data.phase,
        "buildings": list(data.building_ids),
        "n_origins": int(origins.size),
        "mae": float(error.mean()),
        "mae_by_lead": error.mean(axis=(0, 1)).tolist(),
        "mae_by_building": dict(zip(data.building_ids, error.mean(axis=(0, 2)).tolist())),
    }


SITE_TREES = 100
"""LightGBM trees per lead of a site's own model: training time grows with leads x steps (96 leads
at 15 minutes), and a site's history is short beside the 600 trees of the global model's year."""


def train_on_site(
    data,
    n_leads: int,
    seed: int = 0,
    path=None,
    progress: bool = True,
    validation_fraction: float = 0.2,
    **model_options,
):
    """Fit a model on a site's own history (a CommunityData at its step), time-ordered.

    The first ``1 - validation_fraction`` of the steps train a model scored on the rest (its
    forecasts from origins there, beside the same-time-yesterday forecast); the model returned,
    and saved to ``path``, is then fitted on the whole history. Returns (model, report).
    """
    s = data.steps_per_hour
    model_options.setdefault("n_estimators", SITE_TREES)
    model = NetLoadForecaster(n_leads, seed=seed, steps_per_hour=s, **model_options)
    need = model.window + n_leads
    if data.n_steps < need:
        raise ValueError(
            f"history: {data.n_steps} steps, need at least {need} (a week and the horizon) to "
            "train on the site; until then the global model serves"
        )
    report = {"site": data.phase, "steps": int(data.n_steps), "step_minutes": data.step_minutes}
    split = int(data.n_steps * (1 - validation_fraction))
    if validation_fraction > 0 and split >= need and data.n_steps - split >= n_leads + 1:
        early = parallel.fit(
            NetLoadForecaster(n_leads, seed=seed, steps_per_hour=s, **model_options),
            data.non_shiftable_load_kwh[:split],
            data.solar_generation_kwh[:split],
            data.exogenous[:split],
            EXOGENOUS_COLUMNS,
            progress=progress,
        )
        net = data.uncontrollable_net_load_kwh
        origins = np.arange(max(split, model.window), data.n_steps - n_leads + 1)
        forecast = early.predict_origins(
            data.non_shiftable_load_kwh,
            data.solar_generation_kwh,
            data.exogenous,
            origins,
            n_leads,
        )
        actual = net[origins[:, None] + np.arange(n_leads)].transpose(0, 2, 1)
        day = 24 * s  # the same time a day before each target, as published at the origin
        lag = day * np.ceil(np.arange(1, n_leads + 1) / day).astype(int)
        naive = net[origins[:, None] + np.arange(n_leads) - lag].transpose(0, 2, 1)
        report.update(
            train_steps=split,
            validation_origins=int(origins.size),
            validation_mae=float(np.abs(forecast - actual).mean()),
            validation_mae_same_time_yesterday=float(np.abs(naive - actual).mean()),
        )
    return _fit_all(model, data, path, progress), report
