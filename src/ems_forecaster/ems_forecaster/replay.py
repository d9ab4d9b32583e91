"""The forecasts of a recorded run, issued again at their origins (for ``ems replay``).

Same interface as `ForecastService`, so a forecaster node in mode ``replay`` feeds an optimiser
exactly the forecasts it saw in the recorded run.
"""

from __future__ import annotations

import pathlib

import numpy as np

from .service import IssuedForecast


class RecordedForecasts:
    """Serves the forecasts recorded in a bag at their origins, in place of a ForecastService.

    A year's fans of a large district need not fit in memory (docs/results.md), so the bag is
    read twice over: once at the start for an index (origin -> the last message recorded for
    it), then as the run asks, in order; a request behind the reader starts it again.
    """

    def __init__(self, bag: str | pathlib.Path):
        from ems_sim.bag import ems_typestore

        self.bag, self._store = bag, ems_typestore()
        self._index: dict[int, int] = {}
        first = None
        for i, msg in enumerate(self._messages()):
            origin = int(msg.origin_step)
            self._index[origin] = i
            if first is None or origin < first[0]:
                first = (origin, int(msg.next_origin_step), int(msg.n_scenarios))
        if first is None:
            raise ValueError(f"replay_bag: {bag} has no /ems/forecast messages")
        self.v_f, self.n_scenarios = first[1] - first[0], first[2]
        self._reader, self._position, self._served = None, -1, None

    def _messages(self):
        from ems_sim.bag import read_bag

        for m in read_bag(self.bag, ["/ems/forecast"]):
            yield self._store.deserialize_cdr(m.data, m.msgtype)

    def on_observation(
        self, step: int, load_kwh=None, solar_kwh=None, exogenous_row=None
    ) -> IssuedForecast | None:
        """The forecast recorded at origin ``step``, or None if none was issued then."""
        i = self._index.get(int(step))
        if i is None:
            return None
        if i == self._position:
            return self._served
        if self._reader is None or i < self._position:
            self._reader, self._position = self._messages(), -1
        while self._position < i:
            msg = next(self._reader)
            self._position += 1
        b, h, n = len(msg.building_ids), int(msg.horizon), int(msg.n_scenarios)
        self._served = IssuedForecast(
            int(msg.origin_step),
            int(msg.next_origin_step),
            np.asarray(msg.point, float).reshape(b, h),
            np.asarray(msg.scenarios, float).reshape(n, b, h),
            np.asarray(msg.weights, float),
            f"replay/{msg.method}",
        )
        return self._served
