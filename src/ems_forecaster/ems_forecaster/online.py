"""Online point forecasters: the trained model fed step by step, and the perfect (oracle) one."""

from __future__ import annotations

import numpy as np

from .history import History
from .model import NetLoadForecaster, RecentResidualTerm, ResidualCorrector, load_level


class OnlineForecaster:
    """Feeds a :class:`NetLoadForecaster` from a rolling history of observations.

    ``observe(step, ...)`` takes step ``step``'s observation; ``forecast(origin, n)`` then
    forecasts steps ``origin .. origin+n-1`` and requires ``origin == last observed step + 1``.
    ``steps_per_hour`` (keyword, default 1 = 60-min steps): the site's steps; a model trained at
    another step is refused (ValueError naming both).

    Cold start: the model reads a week of steps (``model.window``: 168 hours). With fewer stored,
    the history is padded by repeating the observed days backwards (:meth:`History.padded`), so a
    run that starts at step 1 (one observation) already gets forecasts; they approach the
    vectorised path's as the week fills and equal it from ``model.window`` observations on.

    Online adaptation (model ``adapt_step > 0``, the default): every step the blend of the next
    origin is computed (whether or not a forecast is requested, so the result does not depend on
    ``v_F``), and once all its targets are observed its residuals update a
    :class:`ResidualCorrector`, whose per-building, lead and time-of-day correction is added to
    every forecast. Only blends of origins with a full week of history are learned from, so a run
    fed from hour 0 equals the vectorised ``predict_origins(..., adapt=True)`` exactly.
    """

    def __init__(self, model: NetLoadForecaster, *, steps_per_hour: int = 1):
        model.require_steps_per_hour(steps_per_hour)
        self.model = model
        self.history: History | None = None
        self.corrector: ResidualCorrector | None = None
        self.recent: RecentResidualTerm | None = None
        self._observed = (
            0  # observations received: the vectorised path's row index of the next origin
        )
        self._blends: dict[
            int, np.ndarray
        ] = {}  # origin -> blend [B, n_leads], kept until resolved
        self._current: tuple[int, np.ndarray] | None = (
            None  # (origin, forecast [B, n_leads]) of the next origin
        )

    def observe(self, step: int, load_b, solar_b, exog_row) -> None:
        """A step past a gap (a gateway restarted on wall-clock time) starts the history afresh, a
        cold start; a repeated or earlier step is refused by the history.
        """
        if (
            self.history is not None
            and self.history.last_step is not None
            and int(step) > self.history.last_step + 1
        ):
            self.history, self._observed, self._blends, self._current = None, 0, {}, None
        if self.history is None:
            n_buildings = len(np.atleast_1d(load_b))
            self.history = History(
                n_buildings,
                self.model.exogenous_names,
                max(self.model.window, self.model.n_leads),
                steps_per_hour=self.model.steps_per_hour,
            )
            self.corrector, self.recent = self.model.new_correctors(n_buildings)
        self.history.append(step, load_b, solar_b, exog_row)
        self._observed += 1
        self._current = None
        if not self.model.adapts:
            return
        origin = int(step) + 1
        rows = self.history.arrays()
        net = (rows.load - rows.solar)[-self.model.n_leads :]  # steps origin - n_leads .. step
        # Blends issued at origin - n_leads are now resolved: their last target was step ``step``.
        resolved = self._blends.pop(origin - self.model.n_leads, None)
        if resolved is not None and self.corrector is not None:
            self.corrector.update(origin - self.model.n_leads, net.T - resolved)
        # The blend of every origin is needed (forecast requested or not) to learn from its errors.
        blend = self._blend()
        base = blend if self.corrector is None else blend + self.corrector.correction(origin)
        if self._observed >= self.model.window:  # a full week: the vectorised path's origins
            self._blends[origin] = blend
            if self.recent is not None:
                base = base + self.recent.step(origin, base, net[-1])
        self._current = (origin, base)

    def _blend(self) -> np.ndarray:
        return self.model.predict(self.history.padded(self.model.window), self.model.n_leads)

    def level(self) -> np.ndarray:
        """Each building's mean load of the past week [B] (the model's normalising level)."""
        if self.history is None:
            raise ValueError("level: no observation yet")
        window, steps_per_hour = self.model.window, self.model.steps_per_hour
        load = self.history.padded(window).load[-window:]
        return load_level(load, [window], steps_per_hour=steps_per_hour)[0]

    def forecast(self, origin: int, n_leads: int) -> np.ndarray:
        """Net load [B, n_leads] for steps origin .. origin+n_leads-1."""
        if self.history is None:
            raise ValueError(f"origin: no observation yet, cannot forecast from step {origin}")
        if int(origin) != self.history.last_step + 1:
            raise ValueError(
                f"origin: {origin} does not follow the last observed step "
                f"{self.history.last_step} "
                f"(expected origin {self.history.last_step + 1})"
            )
        if not 1 <= n_leads <= self.model.n_leads:
            raise ValueError(
                f"n_leads: {n_leads} outside 1..{self.model.n_leads} (the model's leads)"
            )
        if not self.model.adapts:
            return self.model.predict(self.history.padded(self.model.window), n_leads)
        return self._current[1][:, :n_leads]


class PerfectForecaster:
    """The oracle: returns the real net load of hours origin .. origin+n_leads-1.

    Past the end of the data the year wraps around (hour T is hour 0 again), as the horizon of the
    last hours of a full-year run reaches beyond the data.
    """

    def __init__(self, net_load):
        self.net_load = np.asarray(net_load, dtype=float)  # [T, B]

    def observe(self, step: int, load_b, solar_b, exog_row) -> None:
        """Nothing to learn; present so that callers treat both forecasters alike."""

    def forecast(self, origin: int, n_leads: int) -> np.ndarray:
        """The real net load [B, n_leads] of hours origin .. origin+n_leads-1."""
        hours = np.mod(int(origin) + np.arange(int(n_leads)), self.net_load.shape[0])
        return self.net_load[hours].T.copy()
