"""Build the forecast service from parameters (shared by the node and the in-process runner)."""
from __future__ import annotations

import os
import pathlib

from .service import ForecastService

FORECAST_MODES = ("point", "perfect")


def default_model_path(n_leads: int, seed: int) -> pathlib.Path:
    root = pathlib.Path(os.environ.get("EMS_MODEL_DIR", pathlib.Path.home() / ".cache" / "ems" / "models"))
    return root / f"forecaster_leads{n_leads}_seed{seed}.pkl"


def load_or_train(n_leads: int, seed: int, path: str | os.PathLike | None = None, progress: bool = True):
    """The trained global model (buildings 1-5), trained and saved first if missing."""
    from .model import NetLoadForecaster
    from .training import train_from_phase

    path = pathlib.Path(path) if path else default_model_path(n_leads, seed)
    if path.exists():
        model = NetLoadForecaster.load(path)
        if model.n_leads >= n_leads:
            return model
    path.parent.mkdir(parents=True, exist_ok=True)
    return train_from_phase("1", n_leads=n_leads, seed=seed, path=path, progress=progress)


def make_forecast_service(params: dict) -> ForecastService:
    mode = str(params.get("forecast", "point"))
    if mode not in FORECAST_MODES:
        raise ValueError(f"forecast: unknown mode {mode!r}; choose one of {', '.join(FORECAST_MODES)}")
    v_f, horizon, seed = int(params["v_f"]), int(params["horizon"]), int(params.get("seed", 0))
    first_step = int(params.get("start_step", 0)) + 1
    n_leads = horizon + v_f - 1
    if mode == "perfect":
        from ems_sim.dataset import load_phase

        from .online import PerfectForecaster

        buildings = [b for b in str(params.get("buildings", "")).split(",") if b.strip()] or None
        data = load_phase(str(params.get("phase", "3")), buildings)
        return ForecastService(PerfectForecaster(data.uncontrollable_net_load_kwh), v_f, horizon, first_step, "perfect")
    from .online import OnlineForecaster

    model = load_or_train(n_leads, seed, params.get("model_path") or None)
    return ForecastService(OnlineForecaster(model), v_f, horizon, first_step, "lgbm+linear/point")
