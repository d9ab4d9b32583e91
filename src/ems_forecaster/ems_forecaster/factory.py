"""Build the forecast service from parameters (shared by the node and the in-process runner)."""
from __future__ import annotations

import os
import pathlib
import re

from .service import ForecastService

FORECAST_MODES = ("point", "scenarios", "perfect", "replay")  # replay: the forecasts of `replay_bag`


def default_model_path(n_leads: int, seed: int) -> pathlib.Path:
    root = pathlib.Path(os.environ.get("EMS_MODEL_DIR", pathlib.Path.home() / ".cache" / "ems" / "models"))
    return root / f"forecaster_leads{n_leads}_seed{seed}.pkl"


def load_or_train(n_leads: int, seed: int, path: str | os.PathLike | None = None, progress: bool = True):
    """The trained global model (buildings 1-5), trained and saved first if missing.

    A model given by ``path`` is used as it is (if it has the leads); the cached default model is
    trained again when its settings are not the current defaults (e.g. after an upgrade), or cut
    from a current cached model with more leads (:meth:`NetLoadForecaster.truncated`: the same
    model, without training it again)."""
    from .model import NetLoadForecaster
    from .training import train_from_phase

    explicit = path is not None
    path = model_path(n_leads, seed, path)
    if path.exists():
        model = NetLoadForecaster.load(path)
        if model.n_leads >= n_leads and (explicit or _is_current(model)):
            return model
    path.parent.mkdir(parents=True, exist_ok=True)
    if not explicit and (larger := _larger_cached_model(n_leads, seed)) is not None:
        model = larger.truncated(n_leads)
        model.save(path)
        return model
    return train_from_phase("1", n_leads=n_leads, seed=seed, path=path, progress=progress)


def _is_current(model) -> bool:
    from .model import NetLoadForecaster

    return model.settings() == NetLoadForecaster(model.n_leads, seed=model.seed).settings()


def _larger_cached_model(n_leads: int, seed: int):
    """The cached default model with the fewest leads above ``n_leads`` and current settings, or None."""
    from .model import NetLoadForecaster

    root = default_model_path(n_leads, seed).parent
    found = (re.fullmatch(rf"forecaster_leads(\d+)_seed{int(seed)}\.pkl", p.name) for p in root.glob("forecaster_leads*.pkl"))
    for leads in sorted(int(m.group(1)) for m in found if m and int(m.group(1)) > n_leads):
        model = NetLoadForecaster.load(default_model_path(leads, seed))
        if model.n_leads == leads and _is_current(model):
            return model
    return None


def model_path(n_leads: int, seed: int, path: str | os.PathLike | None = None) -> pathlib.Path:
    return pathlib.Path(path) if path else default_model_path(n_leads, seed)


def uses_model(params: dict) -> bool:
    mode = str(params.get("forecast", "point"))
    return mode == "point" or (mode == "scenarios" and str(params.get("generator")) != "perfect")


def prepare(params: dict, progress: bool = True) -> str:
    """Train the model (and fit the residual library) a config needs, once, cached; its path or ''."""
    if not uses_model(params):
        return ""
    n_leads = int(params["horizon"]) + int(params["v_f"]) - 1
    seed = int(params.get("seed", 0))
    given = params.get("model_path") or None
    path = model_path(n_leads, seed, given)
    model = load_or_train(n_leads, seed, given, progress)
    if params.get("forecast") == "scenarios" and params.get("generator") == "residual_trajectories":
        from .scenarios import load_or_fit_library

        load_or_fit_library(model, path, progress)
    return str(path)


def make_forecast_service(params: dict, progress: bool = True):
    """``forecast``: point (N = 1), scenarios (``generator``, ``n_scenarios``), perfect (N = 1) or
    replay (the forecasts recorded in ``replay_bag``, issued again at their origins).

    The ``perfect`` generator forecasts with the perfect forecaster: N copies of the real future.
    """
    from .scenarios import GENERATORS, make_generator

    mode = str(params.get("forecast", "point"))
    if mode not in FORECAST_MODES:
        raise ValueError(f"forecast: unknown mode {mode!r}; choose one of {', '.join(FORECAST_MODES)}")
    generator_name = str(params.get("generator", "gaussian_proportional"))
    if mode == "scenarios" and generator_name not in GENERATORS:
        raise ValueError(f"generator: unknown {generator_name!r}; choose one of {', '.join(GENERATORS)}")
    if mode == "replay":
        from .replay import RecordedForecasts

        return RecordedForecasts(str(params.get("replay_bag", "")))
    v_f, horizon, seed = int(params["v_f"]), int(params["horizon"]), int(params.get("seed", 0))
    n_scenarios = int(params.get("n_scenarios", 75))
    first_step = int(params.get("start_step", 0)) + 1
    n_leads = horizon + v_f - 1
    blend = float(params.get("revision_blend", 0.0))
    if not uses_model(params):
        from ems_sim.dataset import load_phase

        from .online import PerfectForecaster

        buildings = [b for b in str(params.get("buildings", "")).split(",") if b.strip()] or None
        data = load_phase(str(params.get("phase", "3")), buildings)
        oracle = PerfectForecaster(data.uncontrollable_net_load_kwh)
        if mode == "perfect":
            return ForecastService(oracle, v_f, horizon, first_step, "perfect")
        return ForecastService(oracle, v_f, horizon, first_step, "perfect/perfect",
                               make_generator("perfect", n_scenarios, seed))
    from .online import OnlineForecaster

    given = params.get("model_path") or None
    model = load_or_train(n_leads, seed, given, progress)  # as `prepare`: cached, trained only if missing
    forecaster = OnlineForecaster(model)
    if mode == "point":
        return ForecastService(forecaster, v_f, horizon, first_step, "lgbm+linear/point", revision_blend=blend)
    library = None
    if generator_name == "residual_trajectories":
        from .scenarios import load_or_fit_library

        library = load_or_fit_library(model, model_path(n_leads, seed, given), progress)
    generator = make_generator(generator_name, n_scenarios, seed, library)
    return ForecastService(forecaster, v_f, horizon, first_step, f"lgbm+linear/{generator_name}",
                           generator, forecaster.level if library is not None else None, blend)
