"""Online point forecasters: the trained model fed hour by hour, and the perfect (oracle) forecast."""
from __future__ import annotations

import numpy as np

from .features import WINDOW
from .history import History
from .model import NetLoadForecaster


class OnlineForecaster:
    """Feeds a :class:`NetLoadForecaster` from a rolling history of observations.

    ``observe(step, ...)`` takes hour ``step``'s observation; ``forecast(origin, n)`` then forecasts
    hours ``origin .. origin+n-1`` and requires ``origin == last observed step + 1``.

    Cold start: the model reads ``WINDOW`` (168) hours. With fewer stored, the history is padded by
    repeating the observed days backwards (:meth:`History.padded`), so a run that starts at hour 1
    (one observation) already gets forecasts; they approach the vectorised path's as the week fills
    and equal it from ``WINDOW`` observations on.
    """

    def __init__(self, model: NetLoadForecaster):
        self.model = model
        self.history: History | None = None

    def observe(self, step: int, load_b, solar_b, exog_row) -> None:
        if self.history is None:
            self.history = History(len(np.atleast_1d(load_b)), self.model.exogenous_names, WINDOW)
        self.history.append(step, load_b, solar_b, exog_row)

    def forecast(self, origin: int, n_leads: int) -> np.ndarray:
        """Net load [B, n_leads] for hours origin .. origin+n_leads-1."""
        if self.history is None:
            raise ValueError(f"origin: no observation yet, cannot forecast from hour {origin}")
        if int(origin) != self.history.last_step + 1:
            raise ValueError(
                f"origin: {origin} does not follow the last observed step {self.history.last_step} "
                f"(expected origin {self.history.last_step + 1})"
            )
        if not 1 <= n_leads <= self.model.n_leads:
            raise ValueError(f"n_leads: {n_leads} outside 1..{self.model.n_leads} (the model's leads)")
        return self.model.predict(self.history.padded(WINDOW), n_leads)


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
        hours = np.mod(int(origin) + np.arange(int(n_leads)), self.net_load.shape[0])
        return self.net_load[hours].T.copy()
