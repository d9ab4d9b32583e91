"""The forecasts of a recorded run, issued again at their origins (for ``ems replay``).

Same interface as `ForecastService`, so a forecaster node in mode ``replay`` feeds an optimiser
exactly the forecasts it saw in the recorded run.
"""

from __future__ import annotations

import pathlib

import numpy as np

from .service import IssuedForecast


class RecordedForecasts:
    """Serves the forecasts recorded in a bag at their origins, in place of a ForecastService."""

    def __init__(self, bag: str | pathlib.Path):
        from ems_sim.bag import ems_typestore, read_bag

        store = ems_typestore()
        self.by_origin: dict[int, IssuedForecast] = {}
        for m in read_bag(bag, ["/ems/forecast"]):
            msg = store.deserialize_cdr(m.data, m.msgtype)
            b, h, n = len(msg.building_ids), int(msg.horizon), int(msg.n_scenarios)
            self.by_origin[int(msg.origin_step)] = IssuedForecast(
                int(msg.origin_step),
                int(msg.next_origin_step),
                np.asarray(msg.point, float).reshape(b, h),
                np.asarray(msg.scenarios, float).reshape(n, b, h),
                np.asarray(msg.weights, float),
                f"replay/{msg.method}",
            )
        if not self.by_origin:
            raise ValueError(f"replay_bag: {bag} has no /ems/forecast messages")
        first = self.by_origin[min(self.by_origin)]
        self.v_f = first.next_origin_step - first.origin_step
        self.n_scenarios = first.scenarios.shape[0]

    def on_observation(
        self, step: int, load_kwh=None, solar_kwh=None, exogenous_row=None
    ) -> IssuedForecast | None:
        """The forecast recorded at origin ``step``, or None if none was issued then."""
        return self.by_origin.get(int(step))
