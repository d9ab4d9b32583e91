"""The point forecaster: one model per lead, each the equal blend of LightGBM and least squares.

A single global model is trained across buildings (rows = origin x building), on the causal
features of :mod:`ems_forecaster.features`. To transfer to buildings of other sizes, the target and
every kWh feature are divided by the building's own mean load of the past week (``load_mean_168h``,
kept raw as a feature too), and predictions multiplied back: this lowered out-of-sample MAE at
every lead. After training every booster is rebuilt from its model string, so the in-memory model
is exactly the one :mod:`ems_forecaster.store` writes and reads.

A model is trained for one control step, ``steps_per_hour`` rows per hour (1 = 60-min rows, the
default): its features read a week of those rows, and it refuses to serve another step
(:meth:`NetLoadForecaster.require_steps_per_hour`).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Protocol

import lightgbm as lgb
import numpy as np
from tqdm.auto import tqdm

from .features import (
    ENERGY_FEATURES,
    LEVEL_FEATURE,
    FeatureBuilder,
    check_steps_per_hour,
    step_minutes,
    window_rows,
)

LGBM_WEIGHT = 0.5
MIN_LEVEL_KWH = 0.05  # floor of the normalising level: a building that is nearly idle for a week
ADAPT_STEP_KWH = 0.02
"""Rate of the online residual correction (:class:`ResidualCorrector`); 0 switches it off."""
ADAPT_KIND = "mean"
AR_LAGS = 3
"""Recent lead-1 residuals regressed on by :class:`RecentResidualTerm`; 0 switches it off."""
AR_FORGET = 0.999
"""Forgetting factor per origin of the :class:`RecentResidualTerm` least squares."""
AR_RIDGE_KWH2 = 100.0
"""Ridge (kWh^2) of each building-lead regression of :class:`RecentResidualTerm`."""


@dataclasses.dataclass(frozen=True)
class Corrections:
    """The online corrections a run applies on top of the trained blend.

    They are learned during the run, not in training, so a run chooses them (the forecast
    settings ``residual_rate``, ``recent_*``, whose defaults were chosen on phase 2) without a new
    model: :meth:`NetLoadForecaster.with_corrections`. These defaults are what a model file
    records as made with (its residual library's folds run with them); they are not a run's.
    """

    rate: float = ADAPT_STEP_KWH  # ResidualCorrector's weight per day; 0: off
    lags: int = AR_LAGS  # RecentResidualTerm's lead-1 residuals; 0: off
    forget: float = AR_FORGET  # its forgetting factor per origin
    ridge: float = AR_RIDGE_KWH2  # its ridge, kWh^2

    def __post_init__(self):
        # the rules are the run keys' (ems_core.settings): ValueError names the key
        from ems_core.settings import CORRECTION_KEYS, SPECS

        for key, value in zip(CORRECTION_KEYS, dataclasses.astuple(self)):
            SPECS[key].check(value)


def load_level(load: np.ndarray, origins, *, steps_per_hour: int = 1) -> np.ndarray:
    """Each building's normalising level at each origin [O, B]: its mean load (kWh per step) over
    the WINDOW hours before the origin (the ``load_mean_168h`` feature), floored at MIN_LEVEL_KWH.
    """
    window = window_rows(steps_per_hour)
    load = np.asarray(load, dtype=float)
    origins = np.asarray(origins, dtype=np.int64)
    csum = np.vstack([np.zeros((1, load.shape[1])), np.cumsum(load, axis=0)])
    return np.maximum((csum[origins] - csum[origins - window]) / window, MIN_LEVEL_KWH)


class HistoryArrays(Protocol):
    """What :meth:`NetLoadForecaster.predict` reads: the newest rows, oldest first."""

    load: np.ndarray  # [rows, B]
    solar: np.ndarray  # [rows, B]
    exogenous: np.ndarray  # [rows, F]


class LinearModel:
    """Least squares with intercept on standardised features (numpy lstsq: min-norm, no tuning)."""

    def __init__(self, mean: np.ndarray, scale: np.ndarray, coef: np.ndarray, intercept: float):
        self.mean, self.scale, self.coef, self.intercept = mean, scale, coef, float(intercept)

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray) -> "LinearModel":
        """Fit least squares of ``y`` on the standardised columns of ``x``."""
        mean = x.mean(axis=0)
        scale = x.std(axis=0)
        scale[scale == 0] = 1.0
        z = np.column_stack([(x - mean) / scale, np.ones(len(x))])
        solution = np.linalg.lstsq(z, y, rcond=None)[0]
        return cls(mean, scale, solution[:-1], solution[-1])

    def predict(self, x: np.ndarray) -> np.ndarray:
        """The least-squares prediction for the rows of ``x``."""
        return ((x - self.mean) / self.scale) @ self.coef + self.intercept


class ResidualCorrector:
    """Causal online correction of the blend: a running level of each building's residual.

    One value per (origin time of day, building, lead), i.e. per building, lead and target time
    of day: ``steps_per_day = 24 * steps_per_hour`` classes (24 at 60-min steps). The forecasts
    issued at origin ``p`` are fully resolved at origin ``p + n_leads`` (their last target is step
    ``p + n_leads - 1``); their residuals (actual - blend) then update the values of class
    ``p mod steps_per_day``: ``kind="mean"`` an exponential moving average with weight ``rate``
    per day, ``kind="median"`` a sign step of ``rate`` kWh (a running median). The forecast at
    origin ``o`` adds the values of class ``o mod steps_per_day``, so it reads residuals of
    origins ``<= o - n_leads`` only, whose targets are all ``<= o - 1``. The base stays the trained
    blend.

    Phase 3 (buildings 11-17, v=1, switching costs): the median (0.02) had the lower MAE (0.517 vs
    0.526) but the mean the better closed-loop score: 0.8883 without correction, mean at rate
    0.05 / 0.03 / 0.02 / 0.01: 0.8834 / 0.8822 / 0.8816 / 0.8819 (full year, in-process, PIQP).
    """

    def __init__(
        self,
        n_buildings: int,
        n_leads: int,
        rate: float,
        kind: str = ADAPT_KIND,
        *,
        steps_per_hour: int = 1,
    ):
        if kind not in ("mean", "median"):
            raise ValueError(f"kind: {kind!r}, expected 'mean' or 'median'")
        self.n_leads = int(n_leads)
        self.rate = float(rate)
        self.kind = kind
        self.steps_per_day = 24 * check_steps_per_hour(steps_per_hour)
        self.values = np.zeros((self.steps_per_day, int(n_buildings), self.n_leads))

    def correction(self, origin: int) -> np.ndarray:
        """[B, n_leads] to add to the blend issued at ``origin``."""
        return self.values[int(origin) % self.steps_per_day]

    def update(self, origin: int, residual: np.ndarray) -> None:
        """Residuals [B, n_leads] of the blend issued at ``origin`` (all leads resolved)."""
        values = self.values[int(origin) % self.steps_per_day]
        if self.kind == "mean":
            values += self.rate * (residual - values)
        else:
            values += self.rate * np.sign(residual - values)


class RecentResidualTerm:
    """Causal online correction from the most recent errors (spiky loads persist).

    Fed every origin ``o`` in order with the base forecast (blend + :class:`ResidualCorrector`)
    ``base_o`` [B, L] and the newest observed net load ``net[o - 1]`` [B]. Keeps the lead-1
    residuals ``r_t = net[t] - base_t[:, 0]`` of the last ``lags`` targets ``t = o-1 .. o-lags`` as
    the regressors ``x_o`` [B, lags]; lead ``h`` of building ``b`` at origin ``o`` gets
    ``x_o[b] @ phi[b, h]``. ``phi[b, h]`` is exponentially weighted (factor ``forget`` per origin)
    ridge least squares on the resolved pairs ``(x_p[b], net[p + h - 1, b] - base_p[b, h - 1])``:
    at origin ``o`` the pair of origin ``p = o - h`` (target ``o - 1``) is added. So everything
    read at origin ``o`` is a row ``<= o - 1``.

    Phase 3, full year, in-process, PIQP (150 trees): score 0.88163 without it; 3 lags, forget
    0.999: one phi shared by the buildings 0.88074; per building, ridge 0.1 / 10 / 30 / 100 kWh^2:
    0.88045 / 0.88036 / 0.88024 / 0.88009 (MAE lead 1 0.4159 -> 0.4057, mean 0.5282 -> 0.5269).
    """

    def __init__(
        self,
        n_buildings: int,
        n_leads: int,
        lags: int,
        forget: float = AR_FORGET,
        ridge: float = AR_RIDGE_KWH2,
    ):
        self.n_leads, self.lags = int(n_leads), int(lags)
        self.forget, self.ridge = float(forget), float(ridge)
        b = int(n_buildings)
        self.recent = np.zeros((b, self.lags))  # lead-1 residuals of targets o-1, o-2, ...
        self.sxx = np.zeros((b, self.n_leads, self.lags, self.lags))
        self.sxe = np.zeros((b, self.n_leads, self.lags))
        self.phi = np.zeros((b, self.n_leads, self.lags))
        self._past: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # origin -> (base, x)

    def step(self, origin: int, base: np.ndarray, net_previous: np.ndarray) -> np.ndarray:
        """Correction [B, L] to add to ``base`` [B, L] at ``origin``; ``net_previous`` is
        net[origin-1].
        """
        origin = int(origin)
        newest = self._past.get(origin - 1)
        if newest is not None:
            self.recent = np.column_stack([net_previous - newest[0][:, 0], self.recent[:, :-1]])
        # leads h whose pair (origin o - h, target o - 1) resolves now, all at once (element-wise,
        # so the same bits as one lead at a time)
        h = np.array([k for k in range(1, self.n_leads + 1) if origin - k in self._past], int)
        if h.size:
            pairs = [self._past[origin - k] for k in h]
            x = np.stack([pair[1] for pair in pairs], axis=1)  # [B, h, lags]
            base_h = np.stack([pair[0][:, k - 1] for pair, k in zip(pairs, h)], axis=1)
            e = net_previous[:, None] - base_h  # [B, h]
            i = h - 1
            self.sxx[:, i] = self.forget * self.sxx[:, i] + x[..., :, None] * x[..., None, :]
            self.sxe[:, i] = self.forget * self.sxe[:, i] + x * e[..., None]
        self._past.pop(origin - self.n_leads, None)
        if h.size:
            eye = self.ridge * np.eye(self.lags)
            self.phi = np.linalg.solve(self.sxx + eye, self.sxe[..., None])[..., 0]
        x = self.recent.copy()
        self._past[origin] = (np.array(base, dtype=float), x)
        return np.einsum("bk,blk->bl", x, self.phi)


class NetLoadForecaster:
    """Forecasts each building's uncontrollable net load (load - solar) for leads 1..n_leads.

    LightGBM is trained with ``deterministic=True``, a fixed seed and a fixed thread count, so two
    fits with the same seed and data give identical predictions. Prediction runs single-threaded:
    online calls predict a handful of rows, where thread start-up would dominate. Training defaults
    to one thread too: the result depends on the thread count (so it is fixed), and OpenMP's
    busy-waiting made 2-thread training many times slower whenever another process shared the 2
    cores.

    Trees per lead (``n_estimators``) were chosen on phase 2 (buildings 6-10: neither the training
    buildings nor the reported ones), closed loop, full year, v = 1, with switching costs: 150 /
    400 / 600 / 1000 trees scored 0.80767 / 0.80727 / 0.80701 / 0.80693, at 3.6 / 6.1 / 8.1 /
    13.7 ms per online 24-lead forecast. 600 keeps most of the gain at a little over twice the time
    of 150.

    ``steps_per_hour`` (keyword, default 1 = 60-min rows): the rows per hour of the data it is
    trained on and serves; leads are steps. It is a setting (a model of another step is another
    model), recorded in :meth:`settings` when it is not 1.
    """

    def __init__(
        self,
        n_leads: int,
        seed: int = 0,
        n_estimators: int = 600,
        learning_rate: float = 0.1,
        num_leaves: int = 31,
        min_data_in_leaf: int = 50,
        feature_fraction: float = 0.8,
        num_threads: int = 1,
        adapt_step: float = ADAPT_STEP_KWH,
        adapt_kind: str = ADAPT_KIND,
        ar_lags: int = AR_LAGS,
        ar_forget: float = AR_FORGET,
        *,
        steps_per_hour: int = 1,
    ):
        if n_leads < 1:
            raise ValueError("n_leads: must be >= 1")
        self.steps_per_hour = check_steps_per_hour(steps_per_hour)
        self.n_leads = int(n_leads)
        self.seed = int(seed)
        self.params = {
            "objective": "regression_l1",  # MAE is the metric that matters downstream
            "learning_rate": learning_rate,
            "num_leaves": num_leaves,
            "min_data_in_leaf": min_data_in_leaf,
            "feature_fraction": feature_fraction,
            "num_threads": num_threads,
            "deterministic": True,
            "force_row_wise": True,
            "seed": self.seed,
            "verbosity": -1,
        }
        self.n_estimators = int(n_estimators)
        self.adapt_step = float(adapt_step)
        self.adapt_kind = str(adapt_kind)
        self.ar_lags = int(ar_lags)
        self.ar_forget = float(ar_forget)
        self.ar_ridge = AR_RIDGE_KWH2  # a run's choice (Corrections), not the model file's
        self.exogenous_names: tuple[str, ...] | None = None
        self.boosters: list[lgb.Booster] = []
        self.linear: list[LinearModel] = []
        self.training: dict = {}  # what it was fitted on (recorded in the model file)

    # ---------------------------------------------------------------- fit
    def fit(
        self,
        load,
        solar,
        exogenous,
        exogenous_names,
        progress: bool = True,
        training: dict | None = None,
    ) -> "NetLoadForecaster":
        """Train on a year of [T, B] load and solar and [T, F] exogenous rows (all origins, all
        buildings).

        ``training`` describes those rows (:func:`ems_forecaster.training.describe`), by default
        their counts only: a cached model is current only for the data it was fitted on.
        """
        load = np.asarray(load, dtype=float)
        leads = range(1, self.n_leads + 1)
        parts = self.fit_leads(load, solar, exogenous, exogenous_names, leads, progress)
        counts = {"hours": load.shape[0], "n_buildings": load.shape[1]}
        self.boosters = [booster for booster, _ in parts]
        self.linear = [linear for _, linear in parts]
        self.training = dict(training) if training else counts
        return self

    def fit_leads(
        self, load, solar, exogenous, exogenous_names, leads, progress: bool = False
    ) -> list[tuple[lgb.Booster, "LinearModel"]]:
        """The fitted (booster, least squares) of each lead in ``leads``, without keeping them:
        each lead's fit is independent of the others', so leads can be fitted apart (in other
        processes) and joined with :meth:`from_parts`, bit for bit as :meth:`fit` does.
        """
        load, solar, exogenous = (np.asarray(a, dtype=float) for a in (load, solar, exogenous))
        n_rows = load.shape[0]
        window = self.window
        if n_rows < window + self.n_leads:
            raise ValueError(
                f"load: {n_rows} rows, need at least {window + self.n_leads} to train"
            )
        self._set_builder(exogenous_names)
        builder = self._builder
        self._check_step_of(exogenous)
        net = load - solar
        parts = []
        for lead in tqdm(leads, desc="forecaster leads", disable=not progress):
            origins = np.arange(window, n_rows - lead + 1)
            x = builder.build(load, solar, exogenous, origins, [lead])[0].reshape(
                -1, len(builder.names)
            )
            x, level = self._normalise(x)
            y = net[origins + lead - 1].reshape(-1) / level
            data = lgb.Dataset(x, y, feature_name=list(builder.names), free_raw_data=True)
            booster = lgb.train(self.params, data, num_boost_round=self.n_estimators)
            parts.append((lgb.Booster(model_str=booster.model_to_string()), LinearModel.fit(x, y)))
        return parts

    def settings(self) -> dict:
        """Everything that decides what a fit learns (not the learned trees): equal settings and
        data give the same model, so a cached model with other settings is stale.

        ``steps_per_hour`` is there only when it is not 1: the settings of a 60-min model (so its
        file's bytes and the recipe digests of its caches) are those of before the setting existed.
        """
        settings = {
            "n_leads": self.n_leads,
            "seed": self.seed,
            "params": self.params,
            "n_estimators": self.n_estimators,
            "adapt_step": self.adapt_step,
            "adapt_kind": self.adapt_kind,
            "ar_lags": self.ar_lags,
            "ar_forget": self.ar_forget,
        }
        if self.steps_per_hour != 1:
            settings["steps_per_hour"] = self.steps_per_hour
        return settings

    @classmethod
    def from_settings(cls, settings: dict) -> "NetLoadForecaster":
        """An untrained model with these :meth:`settings` (no ``steps_per_hour``: 1)."""
        model = cls(
            settings["n_leads"],
            seed=settings["seed"],
            n_estimators=settings["n_estimators"],
            adapt_step=settings["adapt_step"],
            adapt_kind=settings["adapt_kind"],
            ar_lags=settings["ar_lags"],
            ar_forget=settings["ar_forget"],
            steps_per_hour=settings.get("steps_per_hour", 1),
        )
        model.params = dict(settings["params"])
        return model

    def unfitted_copy(self) -> "NetLoadForecaster":
        """A new, untrained model with the same settings (for cross-fitting)."""
        return self.from_settings(self.settings())

    @classmethod
    def from_parts(
        cls, settings: dict, exogenous_names, boosters, linear, training: dict | None = None
    ) -> "NetLoadForecaster":
        """A fitted model from its parts (what :mod:`ems_forecaster.store` reads or cuts)."""
        if not len(boosters) == len(linear) == int(settings["n_leads"]):
            raise ValueError(
                f"n_leads: {settings['n_leads']}, but {len(boosters)} boosters and "
                f"{len(linear)} least squares"
            )
        model = cls.from_settings(settings)
        model._set_builder(exogenous_names)
        model.boosters, model.linear = list(boosters), list(linear)
        model.training = dict(training or {})
        return model

    @property
    def window(self) -> int:
        """Rows of history a forecast reads: a week of steps (168 at 60-min steps)."""
        return window_rows(self.steps_per_hour)

    def require_steps_per_hour(self, steps_per_hour: int) -> None:
        """Raise ValueError unless the model was trained for ``steps_per_hour`` rows per hour."""
        wanted = check_steps_per_hour(steps_per_hour)
        if wanted != self.steps_per_hour:
            raise ValueError(
                f"steps_per_hour: the model was trained at {step_minutes(self.steps_per_hour)} "
                f"steps, but {step_minutes(wanted)} steps are needed: train a model at "
                f"steps_per_hour={wanted}"
            )

    def _check_step_of(self, exogenous: np.ndarray) -> None:
        """Refuse training rows whose calendar ``hour`` column advances by another step."""
        if exogenous.shape[0] < 2:
            return
        hour = exogenous[:, self._builder.exogenous_names.index("hour")]
        advance = float(np.median(np.mod(np.diff(hour), 24)))
        if not math.isclose(advance, 1.0 / self.steps_per_hour, rel_tol=1e-6):
            raise ValueError(
                f"steps_per_hour: {step_minutes(self.steps_per_hour)}, but the exogenous 'hour' "
                f"column advances {advance:g} h per row (pass the data's steps_per_hour)"
            )

    @property
    def feature_names(self) -> tuple[str, ...]:
        """The feature columns the boosters and least squares read, in order."""
        return tuple(self._builder.names)

    # ------------------------------------------------------------ predict
    def predict_features(self, features: np.ndarray, leads) -> np.ndarray:
        """Blend predictions [L, ...] for features [L, ..., F] of the given leads (1-based)."""
        self._require_fitted()
        leads = [int(h) for h in leads]
        if len(leads) != features.shape[0]:
            raise ValueError(f"leads: {len(leads)} given for {features.shape[0]} feature blocks")
        if leads and not 1 <= min(leads) <= max(leads) <= self.n_leads:
            raise ValueError(
                f"n_leads: lead {max(leads)} requested, model trained for 1..{self.n_leads}"
            )
        out = np.empty(features.shape[:-1])
        for i, (lead, x) in enumerate(zip(leads, features)):
            rows = x.reshape(-1, x.shape[-1])
            rows, level = self._normalise(rows)
            tree = self.boosters[lead - 1].predict(rows, num_threads=1, validate_features=False)
            blend = LGBM_WEIGHT * tree + (1.0 - LGBM_WEIGHT) * self.linear[lead - 1].predict(rows)
            out[i] = (blend * level).reshape(x.shape[:-1])
        return out

    def _normalise(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Divide the kWh columns of [rows, F] features by each row's level; returns (x, level)."""
        level = np.maximum(x[:, self._level_column], MIN_LEVEL_KWH)
        x = x.copy()
        x[:, self._energy_columns] /= level[:, None]
        return x, level

    def _set_builder(self, exogenous_names) -> None:
        self.exogenous_names = tuple(exogenous_names)
        self._builder = FeatureBuilder(self.exogenous_names, steps_per_hour=self.steps_per_hour)
        self._level_column = self._builder.names.index(LEVEL_FEATURE)
        self._energy_columns = [self._builder.names.index(n) for n in ENERGY_FEATURES]

    def predict(self, history: HistoryArrays, n_leads: int | None = None) -> np.ndarray:
        """Forecast [B, n_leads] at the origin right after the newest history row (needs
        :attr:`window` rows).
        """
        n_leads = self.n_leads if n_leads is None else int(n_leads)
        rows = history.load.shape[0]
        leads = np.arange(1, n_leads + 1)
        x = self._builder.build(history.load, history.solar, history.exogenous, [rows], leads)
        return self.predict_features(x, leads)[:, 0, :].T

    def predict_origins(
        self, load, solar, exogenous, origins, n_leads: int | None = None, adapt: bool = True
    ) -> np.ndarray:
        """Vectorised forecasts [O, B, n_leads] at many origins of full [T, ...] arrays.

        With ``adapt`` (and ``adapt_step > 0``) the online residual correction is included exactly
        as :class:`~ems_forecaster.online.OnlineForecaster` applies it to a run fed from row 0: it
        is learned from the blends at every origin ``window .. max(origins)``, in origin order.
        """
        n_leads = self.n_leads if n_leads is None else int(n_leads)
        origins = np.asarray(origins, dtype=np.int64)
        if not (adapt and self.adapts and origins.size):
            return self._blend_origins(load, solar, exogenous, origins, n_leads)
        net = np.asarray(load, dtype=float) - np.asarray(solar, dtype=float)
        every = np.arange(self.window, int(origins.max()) + 1)
        blend = self._blend_origins(load, solar, exogenous, every, self.n_leads)  # [O_all, B, L]
        corrector, recent = self.new_correctors(net.shape[1])
        corrected = np.empty_like(blend)
        for i, origin in enumerate(every):
            base = blend[i]
            if corrector is not None:
                resolved = i - self.n_leads  # the origin whose last target is origin - 1
                if resolved >= 0:
                    p = int(every[resolved])
                    corrector.update(p, net[p : p + self.n_leads].T - blend[resolved])
                base = base + corrector.correction(int(origin))
            if recent is not None:
                base = base + recent.step(int(origin), base, net[int(origin) - 1])
            corrected[i] = base
        return corrected[origins - self.window][..., :n_leads]

    @property
    def adapts(self) -> bool:
        """Whether an online correction is on (residual level or recent errors)."""
        return self.adapt_step > 0 or self.ar_lags > 0

    @property
    def corrections(self) -> Corrections:
        """The online corrections this model applies."""
        return Corrections(self.adapt_step, self.ar_lags, self.ar_forget, self.ar_ridge)

    def with_corrections(self, corrections: Corrections) -> "NetLoadForecaster":
        """The same trained model (shared boosters) applying ``corrections`` online."""
        model = copy.copy(self)
        model.adapt_step, model.ar_lags = float(corrections.rate), int(corrections.lags)
        model.ar_forget, model.ar_ridge = float(corrections.forget), float(corrections.ridge)
        return model

    def new_correctors(self, n_buildings: int):
        """Fresh (ResidualCorrector | None, RecentResidualTerm | None) for a run."""
        corrector = (
            ResidualCorrector(
                n_buildings,
                self.n_leads,
                self.adapt_step,
                self.adapt_kind,
                steps_per_hour=self.steps_per_hour,
            )
            if self.adapt_step > 0
            else None
        )
        recent = (
            RecentResidualTerm(
                n_buildings, self.n_leads, self.ar_lags, self.ar_forget, self.ar_ridge
            )
            if self.ar_lags > 0
            else None
        )
        return corrector, recent

    def _blend_origins(self, load, solar, exogenous, origins, n_leads: int) -> np.ndarray:
        # One lead at a time keeps the feature array small ([O, B, F] rather than [L, O, B, F]).
        leads = range(1, n_leads + 1)
        features = self._builder.build_each_lead(load, solar, exogenous, origins, leads)
        out = [self.predict_features(x, [lead])[0] for lead, x in zip(leads, features)]
        return np.stack(out, axis=-1)

    def _require_fitted(self) -> None:
        if not self.boosters:
            raise RuntimeError("NetLoadForecaster: call fit() or store.load() first")
