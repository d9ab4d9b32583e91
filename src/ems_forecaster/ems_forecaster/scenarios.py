"""Scenario generators: N equiprobable scenarios [N, B, L] around a point forecast [B, L].

Pure core. Every draw at origin k uses its own generator seeded by (seed, k), so a run's scenarios
depend only on the seed and the origin, never on how many forecasts came before (graph ==
in-process, any v_F).

- ``gaussian_proportional`` (the study's): y_hat + N(0, sigma_h |y_hat_h|), independent across
  leads and buildings, sigma = 1.05 [0.35, 0.38, 0.40, 0.40, ...].
- ``residual_trajectories`` (ours): whole error trajectories (all leads) of the forecaster on the
  in-sample buildings, each measured with a model that never saw that building (cross-fitting by
  building, :func:`fit_residual_library`), in units of the building's mean load of the past week.
  A scenario draws one in-sample day with the origin's hour of day (never one whose targets
  overlap the forecast's: all phases share one weather year) and, for each building, one
  in-sample building's trajectory of that day, scaled by the building's own level: errors keep
  their correlation across leads (an error in the morning persists), their daily shape (solar
  hours) and, across buildings, the weather they shared that day.
- ``perfect``: every scenario is the point forecast itself (used with the perfect forecaster: the
  real future, the oracle bound).
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import tempfile
import zipfile

import numpy as np
from tqdm.auto import tqdm

from ems_core.settings import GENERATORS  # the names are the settings'; make_generator maps them

from .features import WINDOW
from .model import load_level

STUDY_SIGMA = 1.05 * np.array([0.35, 0.38, 0.40])  # lead 1, 2, then 0.40 for lead >= 3 (x 1.05)


class GaussianProportional:
    """The study's generator: independent Gaussian noise proportional to the point forecast."""

    name = "gaussian_proportional"

    def __init__(self, n_scenarios: int, seed: int = 0):
        self.n_scenarios, self.seed = _check_n(n_scenarios), int(seed)

    @staticmethod
    def sigma(n_leads: int) -> np.ndarray:
        """Relative noise standard deviation of each of ``n_leads`` leads."""
        return np.concatenate([STUDY_SIGMA, np.full(max(0, n_leads - 3), STUDY_SIGMA[-1])])[
            :n_leads
        ]

    def draw(self, origin: int, point: np.ndarray, level: np.ndarray | None = None) -> np.ndarray:
        """N scenarios around ``point`` [B, L], seeded by ``origin``; ``level`` is not used."""
        point = _check_point(point)
        rng = np.random.default_rng([self.seed, int(origin)])
        noise = rng.standard_normal((self.n_scenarios,) + point.shape)
        return point + noise * self.sigma(point.shape[1]) * np.abs(point)


class PerfectScenarios:
    """Every scenario is the point forecast itself (with the perfect forecaster: the oracle)."""

    name = "perfect"

    def __init__(self, n_scenarios: int):
        self.n_scenarios = _check_n(n_scenarios)

    def draw(self, origin: int, point: np.ndarray, level: np.ndarray | None = None) -> np.ndarray:
        """N copies of ``point`` [B, L]."""
        return np.repeat(_check_point(point)[np.newaxis], self.n_scenarios, axis=0)


class ResidualLibrary:
    """Normalised error trajectories residuals[o, k, lead] = (actual - forecast) / level of
    in-sample building k at origin origins[o] (data row = hour of the year, shared by every phase).
    ``source`` identifies the model file it was fitted for (:func:`model_digest`).
    """

    def __init__(self, origins: np.ndarray, residuals: np.ndarray, source: str = ""):
        origins, residuals = np.asarray(origins, np.int64), np.asarray(residuals, float)
        if residuals.ndim != 3 or residuals.shape[0] != origins.shape[0]:
            raise ValueError(
                f"residuals: expected [origins, buildings, leads], got {residuals.shape}"
            )
        if not np.all(np.isfinite(residuals)):
            raise ValueError("residuals: non-finite values")
        self.origins, self.residuals, self.source = origins, residuals, str(source)
        self._by_hour = [np.flatnonzero(origins % 24 == h) for h in range(24)]

    @property
    def n_leads(self) -> int:
        """Leads of each stored trajectory."""
        return self.residuals.shape[2]

    def candidates(self, origin: int, n_leads: int) -> np.ndarray:
        """Library rows whose origin has the hour of day of ``origin`` and whose ``n_leads``
        targets do not overlap hours origin .. origin + n_leads - 1.
        """
        rows = self._by_hour[int(origin) % 24]
        rows = rows[np.abs(self.origins[rows] - int(origin)) >= n_leads]
        if rows.size == 0:
            raise ValueError(
                f"origin: the residual library has no trajectory for hour {int(origin) % 24}"
            )
        return rows

    def save(self, path) -> None:
        """Write the library to ``path`` (compressed numpy arrays)."""
        np.savez_compressed(
            path, origins=self.origins, residuals=self.residuals, source=self.source
        )

    @classmethod
    def load(cls, path) -> "ResidualLibrary":
        """Read a library that :meth:`save` wrote."""
        with np.load(path, allow_pickle=False) as f:  # numbers and one string: never a pickle
            return cls(f["origins"], f["residuals"], str(f["source"]) if "source" in f else "")


class ResidualTrajectories:
    """Our generator: whole in-sample error trajectories, scaled by each building's level."""

    name = "residual_trajectories"

    def __init__(self, library: ResidualLibrary, n_scenarios: int, seed: int = 0):
        self.library, self.n_scenarios, self.seed = library, _check_n(n_scenarios), int(seed)

    def draw(self, origin: int, point: np.ndarray, level: np.ndarray | None = None) -> np.ndarray:
        """N scenarios: ``point`` [B, L] plus drawn error trajectories scaled by ``level`` [B]."""
        point = _check_point(point)
        n_buildings, n_leads = point.shape
        if level is None or np.shape(level) != (n_buildings,):
            raise ValueError(
                f"level: expected the {n_buildings} buildings' load levels, got {level!r}"
            )
        if n_leads > self.library.n_leads:
            raise ValueError(
                f"n_leads: {n_leads} beyond the library's {self.library.n_leads} leads"
            )
        rng = np.random.default_rng([self.seed, int(origin)])
        rows = self.library.candidates(origin, n_leads)
        days = rng.choice(rows, self.n_scenarios, replace=self.n_scenarios > rows.size)
        donors = rng.integers(0, self.library.residuals.shape[1], (self.n_scenarios, n_buildings))
        errors = self.library.residuals[days[:, None], donors, :n_leads]  # [N, B, L]
        return point + errors * np.asarray(level, float)[:, None]


class Spread:
    """Another generator's scenarios with each one's deviation from the point scaled by
    ``spread``: point + spread (scenario - point). The fan that is best to plan with need not be
    the one with the best Energy Score, so its width is a decision setting (chosen on phase 2).
    """

    def __init__(self, inner, spread: float):
        if not (np.isfinite(spread) and spread >= 0):
            raise ValueError(f"scenario_spread: expected a finite value >= 0, got {spread}")
        self.inner, self.spread = inner, float(spread)
        self.name, self.n_scenarios = inner.name, inner.n_scenarios

    def draw(self, origin: int, point: np.ndarray, level: np.ndarray | None = None) -> np.ndarray:
        """The inner generator's scenarios [N, B, L], widened or narrowed about ``point``."""
        fan = self.inner.draw(origin, point, level)
        point = np.asarray(point, float)
        return point + self.spread * (fan - point)


def make_generator(
    name: str,
    n_scenarios: int,
    seed: int = 0,
    library: ResidualLibrary | None = None,
    spread: float = 1.0,
):
    """The generator called ``name``; ``residual_trajectories`` needs the ``library``. A
    ``spread`` other than 1 scales the scenarios' deviations from the point (:class:`Spread`).
    """
    if name == "gaussian_proportional":
        generator = GaussianProportional(n_scenarios, seed)
    elif name == "perfect":
        generator = PerfectScenarios(n_scenarios)
    elif name == "residual_trajectories":
        if library is None:
            raise ValueError("generator: residual_trajectories needs a residual library")
        generator = ResidualTrajectories(library, n_scenarios, seed)
    else:
        raise ValueError(f"generator: unknown {name!r}; choose one of {', '.join(GENERATORS)}")
    return generator if spread == 1.0 else Spread(generator, spread)


FOLD_TREES = 100
"""Trees per lead of a fold model, at most (the model's own count if lower)."""


def fold_settings(model) -> dict:
    """The settings the fold models of ``model``'s library are trained with: the model's, with at
    most :data:`FOLD_TREES` trees per lead. A fold model only measures how large and how shaped
    the errors on a building it never saw are; fewer trees measure them as well (docs/results.md,
    "The residual library in four minutes") in a fraction of the training time.
    """
    settings = dict(model.settings())
    settings["n_estimators"] = min(int(settings["n_estimators"]), FOLD_TREES)
    return settings


def fit_residual_library(
    model, phase: str = "1", progress: bool = True, folds=None, workers: int | None = None
) -> ResidualLibrary:
    """Cross-fit the in-sample error trajectories of ``model``'s recipe, one building out at a
    time.

    For each in-sample building k a fold model (:func:`fold_settings`) is trained on the others
    and run (online corrections included, exactly as the online forecaster) on k alone, so each
    trajectory is an out-of-building error, as the forecaster makes on new buildings. ``folds``: a
    folder where those fold models are kept and looked up; one with more leads is cut to
    ``model``'s (the same model, see :func:`ems_forecaster.store.truncated`), so the libraries of
    every lead count of a sweep share one cross-fitting.

    The work runs in ``workers`` processes at once (default: one per core; in a daemonic
    process, such as a Dask worker, one task after the other): one task per lead of each missing
    fold, so that every core stays busy to the end, and one per fold for its errors, run as soon
    as that fold is whole.
    Each training is single-threaded with a fixed seed, so the folds are the same bits either way.
    """
    from ems_sim.dataset import EXOGENOUS_COLUMNS, load_phase

    from . import parallel, store
    from .model import NetLoadForecaster
    from .training import describe

    data = load_phase(phase)
    load, solar, exog = data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous
    n_rows, n_buildings = load.shape
    leads = model.n_leads
    settings = fold_settings(model)
    recipe = store.recipe(NetLoadForecaster.from_settings(settings))
    origins = np.arange(WINDOW, n_rows - leads + 1)
    with tempfile.TemporaryDirectory(prefix="ems-folds-") as scratch:
        where = pathlib.Path(folds) if folds else pathlib.Path(scratch)
        jobs = []  # (building, others, training, stored path) of every fold
        for k in range(n_buildings):
            others = [b for b in range(n_buildings) if b != k]
            training = describe(data.select([data.building_ids[b] for b in others]))
            stored = where / f"without_{data.building_ids[k]}{store.SUFFIX}"
            jobs.append((k, others, training, stored))
        missing = [job for job in jobs if store.find(job[3], leads, recipe, job[2]) is None]
        left = {k: set(range(1, leads + 1)) for k, *_ in missing}
        parts: dict[int, dict[int, tuple]] = {k: {} for k in left}
        out = np.empty((origins.size, n_buildings, leads))

        def errors_of(k):  # the task that measures fold k's errors, once it is stored
            _, _, training, stored = jobs[k]
            return _fold_errors, (str(stored), k, leads, recipe, training, origins)

        def then(task, result):  # what a finished task leads to: the new tasks, first in line
            bar.update()
            fn, args = task[:2]
            if fn is _fold_errors:
                out[:, args[1]] = result
                return []
            k, lead = task[2], args[2]
            parts[k][lead] = result
            left[k].discard(lead)
            if left[k]:
                return []
            where.mkdir(parents=True, exist_ok=True)  # the fold is whole: join and keep it
            whole = [parts[k].pop(j) for j in range(1, leads + 1)]
            store.save(parallel.joined(settings, EXOGENOUS_COLUMNS, whole, jobs[k][2]), jobs[k][3])
            return [errors_of(k)]

        tasks = [errors_of(k) for k, *_ in jobs if k not in left]
        tasks += [
            (parallel.fit_lead, (settings, others, lead), k)
            for k, others, _, _ in missing
            for lead in range(1, leads + 1)
        ]
        with tqdm(
            total=len(tasks) + len(missing),
            desc="residual library (building out)",
            disable=not progress,
        ) as bar:
            arrays = (load, solar, exog, EXOGENOUS_COLUMNS)
            with parallel.Workers(workers, len(tasks), arrays) as pool:
                pool.run(tasks, then)
    return ResidualLibrary(origins, out)


def _fold_errors(path, k, leads, recipe, training, origins) -> np.ndarray:
    """Building k's error trajectories [O, leads] with the fold model that never saw it, in
    units of its level (a worker's task).
    """
    from . import parallel, store

    load, solar, exog, _ = parallel.shared()
    fold = store.find(path, leads, recipe, training)
    if fold is None:
        raise RuntimeError(f"residual library: fold model {path} was not written")
    forecast = fold.predict_origins(load[:, [k]], solar[:, [k]], exog, origins, leads)[:, 0]
    net = load[:, k] - solar[:, k]
    actual = net[origins[:, None] + np.arange(leads)]
    return (actual - forecast) / load_level(load[:, [k]], origins)


def folds_path(model, model_path, phase: str = "1") -> pathlib.Path:
    """Where the cross-fitting folds of ``model``'s library are kept beside its file: one folder
    per phase and fold settings (the lead count aside), shared by every lead count.
    """
    from . import store
    from .model import NetLoadForecaster

    fold = NetLoadForecaster.from_settings(fold_settings(model))
    recipe = json.dumps(store.recipe(fold), sort_keys=True).encode()
    digest = hashlib.sha256(recipe).hexdigest()[:12]
    return pathlib.Path(model_path).parent / "residual_folds" / f"phase{phase}_{digest}"


def residual_library_path(model_path) -> pathlib.Path:
    """Where the residual library of the model file ``model_path`` is kept: beside it."""
    path = pathlib.Path(model_path)
    return path.with_name(path.stem + ".residuals.npz")


def model_digest(model_path) -> str:
    """Short digest of a model file's bytes."""
    return hashlib.sha256(pathlib.Path(model_path).read_bytes()).hexdigest()[:16]


def library_source(model, model_path) -> str:
    """The ``source`` a library records: the model file's digest and its folds' folder (their
    phase and settings), so a retrained model or other fold settings get a new library.
    """
    return f"{model_digest(model_path)}/{folds_path(model, model_path).name}"


def load_or_fit_library(model, model_path, progress: bool = True) -> ResidualLibrary:
    """The library beside the model file, fitted and saved first if missing, unreadable or fitted
    for another model file or other folds (:func:`library_source`).
    """
    path = residual_library_path(model_path)
    digest = library_source(model, model_path)
    if path.exists():
        try:
            library = ResidualLibrary.load(path)
        except (ValueError, KeyError, OSError, zipfile.BadZipFile):  # damaged or foreign: refit
            library = None
        if library is not None and library.source == digest and library.n_leads >= model.n_leads:
            return library
    library = fit_residual_library(model, progress=progress, folds=folds_path(model, model_path))
    library.source = digest
    library.save(path)
    return library


def _check_n(n: int) -> int:
    if int(n) < 1:
        raise ValueError(f"n_scenarios: must be >= 1, got {n}")
    return int(n)


def _check_point(point) -> np.ndarray:
    point = np.asarray(point, float)
    if point.ndim != 2:
        raise ValueError(f"point: expected [buildings, leads], got shape {point.shape}")
    if not np.all(np.isfinite(point)):
        raise ValueError("point: non-finite values")
    return point
