"""Build the forecast service from parameters (shared by the node and the in-process runner)."""

from __future__ import annotations

from ems_core.settings import (
    FORECAST_MODES,
)  # the option names are the settings' (replay: `replay_bag`)
from ems_site.source import forecaster, step_minutes

from .service import ForecastService


def uses_model(params: dict) -> bool:
    """Whether the config's forecast needs the trained model (point, or scenarios around it)."""
    mode = str(params.get("forecast", "point"))
    return mode == "point" or (mode == "scenarios" and str(params.get("generator")) != "perfect")


def prepare(params: dict, progress: bool = True) -> str:
    """Train the model (and fit the residual library) a config needs, once, cached.

    Returns its path; '' when the config needs no model, or when the cached default model serves
    blended with the site's own (docs/site-format.md, ``forecaster: blend``).
    """
    if not uses_model(params):
        return ""
    from . import store

    n_leads = int(params["horizon"]) + int(params["v_f"]) - 1
    seed = int(params.get("seed", 0))
    given = params.get("model_path") or None
    if not given and step_minutes(params) != 60:  # no global model at this step: the site's own
        return str(site_model(params, n_leads, seed, progress))
    if not given and forecaster(params) == "blend":  # trained now, before any node starts
        blended_site_model(params, n_leads, seed, progress)
    path = store.model_path(n_leads, seed, given)
    model = store.load_or_train(n_leads, seed, given, progress)
    if (
        params.get("forecast") == "scenarios"
        and params.get("generator") == "residual_trajectories"
    ):
        from .scenarios import load_or_fit_library

        load_or_fit_library(model, path, progress)
    return "" if not given and forecaster(params) == "blend" else str(path)


def site_model(params: dict, n_leads: int, seed: int, progress: bool = True):
    """The path of the site's own model (trained on its history once, then cached)."""
    from ems_site.source import of_params

    from . import store
    from .training import train_on_site

    data = of_params({**params, "buildings": ""})
    path = store.site_model_path(data, n_leads, seed)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        train_on_site(data, n_leads, seed, path, progress)
    return path


def blended_site_model(params: dict, n_leads: int, seed: int, progress: bool = True):
    """The site's own model to blend with the global one, or None while its history is shorter
    than a week and the horizon (the global model then serves alone).
    """
    from . import store

    try:
        return store.load(site_model(params, n_leads, seed, progress), n_leads)
    except ValueError:  # train_on_site: too little history yet
        return None


def make_forecast_service(params: dict, progress: bool = True, on_reload=None):
    """``forecast``: point (N = 1), scenarios (``generator``, ``n_scenarios``), perfect (N = 1) or
    replay (the forecasts recorded in ``replay_bag``, issued again at their origins).

    The ``perfect`` generator forecasts with the perfect forecaster: N copies of the real future.

    A model read from ``model_path`` is watched (:class:`~ems_forecaster.service.ModelWatcher`):
    when a retrain swaps a new model in, the next revision forecasts with it; ``on_reload(ok,
    message)`` hears of each reload or refused file. Not with the site blend (``forecaster:
    blend``) or the residual-trajectory library, which are fitted to the model once.
    """
    from .scenarios import GENERATORS, make_generator

    mode = str(params.get("forecast", "point"))
    if mode not in FORECAST_MODES:
        raise ValueError(
            f"forecast: unknown mode {mode!r}; choose one of {', '.join(FORECAST_MODES)}"
        )
    generator_name = str(params.get("generator", "gaussian_proportional"))
    if mode == "scenarios" and generator_name not in GENERATORS:
        raise ValueError(
            f"generator: unknown {generator_name!r}; choose one of {', '.join(GENERATORS)}"
        )
    if mode == "replay":
        from .replay import RecordedForecasts

        return RecordedForecasts(str(params.get("replay_bag", "")))
    v_f, horizon, seed = int(params["v_f"]), int(params["horizon"]), int(params.get("seed", 0))
    n_scenarios = int(params.get("n_scenarios", 75))
    first_step = int(params.get("start_step", 0)) + 1
    n_leads = horizon + v_f - 1
    blend = float(params.get("revision_blend", 0.0))
    if not uses_model(params):
        from ems_site.source import of_params

        from .online import PerfectForecaster

        data = of_params(params)
        oracle = PerfectForecaster(data.uncontrollable_net_load_kwh)
        if mode == "perfect":
            return ForecastService(oracle, v_f, horizon, first_step, "perfect")
        return ForecastService(
            oracle,
            v_f,
            horizon,
            first_step,
            "perfect/perfect",
            make_generator("perfect", n_scenarios, seed),
        )
    from . import store
    from .online import OnlineForecaster

    given = params.get("model_path") or None
    model = store.load_or_train(n_leads, seed, given, progress)  # as `prepare`: cached
    library_model = model  # with a given model_path there is no blend: the model itself
    if not given and forecaster(params) == "blend":
        from .blend import BlendedModel

        model = BlendedModel(model, blended_site_model(params, n_leads, seed, progress))
    corrections = corrections_of(params)
    model = model.with_corrections(corrections)
    steps_per_hour = 60 // step_minutes(params)
    online = OnlineForecaster(model, steps_per_hour=steps_per_hour)
    watcher = None
    if given and (mode == "point" or generator_name != "residual_trajectories"):
        watcher = model_watcher(
            given, n_leads, steps_per_hour, model.exogenous_names, on_reload, corrections
        )
    if mode == "point":
        return ForecastService(
            online,
            v_f,
            horizon,
            first_step,
            "lgbm+linear/point",
            revision_blend=blend,
            watcher=watcher,
        )
    library = None
    if generator_name == "residual_trajectories":
        from .scenarios import load_or_fit_library

        library = load_or_fit_library(
            library_model, store.model_path(n_leads, seed, given), progress
        )
    spread = float(params.get("scenario_spread", 1.0))
    generator = make_generator(generator_name, n_scenarios, seed, library, spread)
    return ForecastService(
        online,
        v_f,
        horizon,
        first_step,
        f"lgbm+linear/{generator_name}",
        generator,
        online.level if library is not None else None,
        blend,
        watcher if library is None else None,
    )


def corrections_of(params: dict):
    """The online corrections the run's forecast settings choose (absent keys: their defaults)."""
    from ems_core.settings import CORRECTION_KEYS, ForecastSettings

    from .model import Corrections

    default = ForecastSettings()
    rate, lags, forget, ridge = (params.get(k, getattr(default, k)) for k in CORRECTION_KEYS)
    return Corrections(float(rate), int(lags), float(forget), float(ridge))


def model_watcher(
    path, n_leads: int, steps_per_hour: int, exogenous_names, on_reload=None, corrections=None
):
    """A :class:`~ems_forecaster.service.ModelWatcher` of the model file at ``path``: a new
    model there (``n_leads`` at least, this step and these exogenous columns) gets a fresh
    :class:`~ems_forecaster.online.OnlineForecaster` fed the old one's history (its online
    corrections, ``corrections`` if given, start again); None if the file cannot be watched.
    """
    from . import store
    from .service import ModelWatcher

    names = tuple(exogenous_names)
    reloaded = _reloaded_class()

    def rebuild(model, old):
        if tuple(model.exogenous_names) != names:
            raise ValueError(
                f"exogenous_names: {list(model.exogenous_names)[:3]}..., the served model's "
                f"{list(names)[:3]}..."
            )
        if corrections is not None:
            model = model.with_corrections(corrections)
        fresh = reloaded(model, steps_per_hour=steps_per_hour)
        history = getattr(old, "history", None)
        if history is not None and history.n_rows:
            rows = history.arrays()
            first = history.last_step - history.n_rows + 1
            for i in range(history.n_rows):
                # a blend of a row before the week is full is never kept: not computed
                fresh.quiet = i + 1 < model.window and i + 1 < history.n_rows
                fresh.observe(first + i, rows.load[i], rows.solar[i], rows.exogenous[i])
            fresh.quiet = False
        return fresh

    try:
        return ModelWatcher(path, lambda p: store.load(p, n_leads), rebuild, on_reload)
    except OSError:
        return None


def _reloaded_class():
    """:class:`OnlineForecaster` that takes a reloaded model's history cheaply (lazy: the
    factory imports no model code until a model is used).
    """
    import numpy as np

    from .online import OnlineForecaster

    class Reloaded(OnlineForecaster):
        """An online forecaster that takes a reloaded model's history without forecasting it.

        Fed from its first observation, an :class:`OnlineForecaster` keeps the blend of a row
        only once it holds a full week (``model.window`` rows); before, it computes and drops
        it. While ``quiet`` that blend is not computed (zeros stand in), so the state after the
        replay is the one a full replay gives, at one forecast's cost instead of a week of them
        (30 s at 96 leads and 15-minute steps).
        """

        quiet = False

        def _blend(self) -> np.ndarray:
            if self.quiet:
                return np.zeros((self.history.n_buildings, self.model.n_leads))
            return super()._blend()

    return Reloaded
