"""Blend the global model with a site's own model as the site's history accrues. Pure core.

A site model trained on little history has seen few days of the site, while the global model
has seen a year of other buildings. :class:`BlendedModel` weighs the site model by
``w = n_days / (n_days + half_days)``, where ``n_days`` is the history it was trained on, and
forecasts ``w * site + (1 - w) * global`` lead by lead. It serves wherever
:class:`~ems_forecaster.model.NetLoadForecaster` serves prediction: in
:class:`~ems_forecaster.online.OnlineForecaster` (``predict`` and the online corrections) and in
the vectorised ``predict_origins``. The online corrections (residual level, recent errors) are
the global model's settings, learned on the blended forecast, as for a single model.

Without a site model (none yet: history shorter than a week and the horizon, which
:func:`~ems_forecaster.training.train_on_site` refuses) the weight is 0 and the global model
serves alone.
"""

from __future__ import annotations

import copy

import numpy as np

from .model import HistoryArrays, NetLoadForecaster

HALF_DAYS = 30.0
"""Days of site history at which the site model gets half the weight: a month shows its daily and
weekly pattern four times, where the global model's year of other buildings is no longer ahead.
"""


def blend_weight(site_days: float, half_days: float = HALF_DAYS) -> float:
    """The site model's weight ``site_days / (site_days + half_days)``; 0 without history.

    ``half_days = 0`` gives the site model all the weight as soon as it has any history.
    """
    site_days, half_days = float(site_days), float(half_days)
    if site_days < 0 or half_days < 0:
        raise ValueError(f"site_days, half_days: must be >= 0, got {site_days:g}, {half_days:g}")
    if site_days == 0:
        return 0.0
    return site_days / (site_days + half_days)


def history_days(model: NetLoadForecaster) -> float:
    """Days of history a model was trained on, from its training record (``hours``: steps)."""
    steps = model.training.get("hours")
    if steps is None:
        raise ValueError("site_days: the model's training record has no 'hours'; pass site_days")
    return float(steps) / (24 * model.steps_per_hour)


class BlendedModel:
    """``w * site_model + (1 - w) * global_model`` lead by lead, ``w`` = :func:`blend_weight`.

    ``site_model`` None: no site model yet, the global model serves (w = 0). ``site_days``: days
    of site history the site model was trained on; None reads them from its training record
    (:func:`history_days`). Both models must serve the same step and exogenous columns; the one
    with more leads is cut to the other's (:func:`~ems_forecaster.store.truncated`). At w = 0 or
    1 only the model with the weight is evaluated, so its forecasts are returned exactly.
    """

    def __init__(
        self,
        global_model: NetLoadForecaster,
        site_model: NetLoadForecaster | None = None,
        site_days: float | None = None,
        half_days: float = HALF_DAYS,
    ):
        if site_model is None:
            days = 0.0 if site_days is None else float(site_days)
        else:
            days = history_days(site_model) if site_days is None else float(site_days)
            _check_compatible(global_model, site_model)
            n_leads = min(global_model.n_leads, site_model.n_leads)
            global_model, site_model = _cut(global_model, n_leads), _cut(site_model, n_leads)
        self.weight = blend_weight(days, half_days) if site_model is not None else 0.0
        self.global_model = global_model
        self.site_model = site_model
        self.site_days = days
        self.half_days = float(half_days)

    # ------------------------------------------------ what the online forecaster reads
    @property
    def n_leads(self) -> int:
        """Leads of each forecast (the fewer of the two models')."""
        return self.global_model.n_leads

    @property
    def steps_per_hour(self) -> int:
        """Rows per hour both models were trained at."""
        return self.global_model.steps_per_hour

    @property
    def window(self) -> int:
        """Rows of history a forecast reads (a week of steps)."""
        return self.global_model.window

    @property
    def exogenous_names(self) -> tuple[str, ...]:
        """The exogenous columns both models read."""
        return self.global_model.exogenous_names

    @property
    def adapts(self) -> bool:
        """Whether an online correction is on (the global model's settings)."""
        return self.global_model.adapts

    @property
    def training(self) -> dict:
        """What the blend is made of: each model's training record, the days and the weight."""
        return {
            "global": dict(self.global_model.training),
            "site": None if self.site_model is None else dict(self.site_model.training),
            "site_days": self.site_days,
            "half_days": self.half_days,
            "weight": self.weight,
        }

    def require_steps_per_hour(self, steps_per_hour: int) -> None:
        """Raise ValueError unless both models were trained for ``steps_per_hour``."""
        self.global_model.require_steps_per_hour(steps_per_hour)

    @property
    def corrections(self):
        """The online corrections the blend applies (the global model's)."""
        return self.global_model.corrections

    def with_corrections(self, corrections) -> "BlendedModel":
        """The same blend applying ``corrections`` online (on the global model)."""
        blend = copy.copy(self)
        blend.global_model = self.global_model.with_corrections(corrections)
        return blend

    def new_correctors(self, n_buildings: int):
        """Fresh online corrections for a run, as the global model's (sized by the blend)."""
        return self.global_model.new_correctors(n_buildings)

    # ------------------------------------------------------------------- predict
    def predict(self, history: HistoryArrays, n_leads: int | None = None) -> np.ndarray:
        """Blended forecast [B, n_leads] at the origin right after the newest history row."""
        if self.weight == 0.0:
            return self.global_model.predict(history, n_leads)
        site = self.site_model.predict(history, n_leads)
        if self.weight == 1.0:
            return site
        return self._mix(site, self.global_model.predict(history, n_leads))

    def predict_origins(
        self, load, solar, exogenous, origins, n_leads: int | None = None, adapt: bool = True
    ) -> np.ndarray:
        """Vectorised blended forecasts [O, B, n_leads], with the online corrections (``adapt``)
        learned on the blend exactly as :class:`~ems_forecaster.online.OnlineForecaster` does.
        """
        # The one implementation of the correction loop: it reads only n_leads, window, adapts,
        # new_correctors and _blend_origins, which this class provides.
        return NetLoadForecaster.predict_origins(
            self, load, solar, exogenous, origins, n_leads, adapt
        )

    def _blend_origins(self, load, solar, exogenous, origins, n_leads: int) -> np.ndarray:
        arrays = (load, solar, exogenous, origins, n_leads)
        if self.weight == 0.0:
            return self.global_model.predict_origins(*arrays, adapt=False)
        site = self.site_model.predict_origins(*arrays, adapt=False)
        if self.weight == 1.0:
            return site
        return self._mix(site, self.global_model.predict_origins(*arrays, adapt=False))

    def _mix(self, site: np.ndarray, global_: np.ndarray) -> np.ndarray:
        return self.weight * site + (1.0 - self.weight) * global_


def _check_compatible(global_model: NetLoadForecaster, site_model: NetLoadForecaster) -> None:
    if site_model.steps_per_hour != global_model.steps_per_hour:
        raise ValueError(
            f"site_model: trained at {site_model.steps_per_hour} steps per hour, the global "
            f"model at {global_model.steps_per_hour}: blend models of one step"
        )
    if tuple(site_model.exogenous_names) != tuple(global_model.exogenous_names):
        raise ValueError(
            "site_model: its exogenous columns differ from the global model's: "
            f"{site_model.exogenous_names} vs {global_model.exogenous_names}"
        )


def _cut(model: NetLoadForecaster, n_leads: int) -> NetLoadForecaster:
    if model.n_leads == n_leads:
        return model
    from .store import truncated

    return truncated(model, n_leads)
