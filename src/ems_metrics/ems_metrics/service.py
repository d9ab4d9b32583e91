"""Online metrics of a run, fed the same observations and forecasts as the other nodes. Pure core.

An observation published at the start of hour k carries hour k-1: it feeds the KPIs and the
actuals. A forecast issued at origin o is scored as issued, and is also the *effective* forecast of
hours o .. next_origin-1 (leads k-o .. k-o+H-1 at hour k, DESIGN.md section 4).
In a graph, a forecast may reach this node after the observation carrying its first target hour
(two publishers, no order between them): recent actuals are kept and replayed to late forecasts,
so the result does not depend on arrival order.
"""
from __future__ import annotations

import collections
import math

import numpy as np

from .forecast_metrics import ForecastTracker
from .kpis import KpiTracker


class MetricsService:
    def __init__(self, horizon: int, end_step: int | None = None):
        self.horizon = int(horizon)
        self.kpis = KpiTracker()
        self.effective = ForecastTracker(end_step=end_step)
        self.issued = ForecastTracker(end_step=end_step)
        self.last_step = None
        self.recent_actuals = collections.deque(maxlen=2 * self.horizon)  # (step, actual[B])

    def on_observation(self, step, net_kwh, load_kwh, solar_kwh, previous_price, previous_carbon) -> dict:
        net = np.asarray(net_kwh, float)
        uncontrollable = np.asarray(load_kwh, float) - np.asarray(solar_kwh, float)
        if net.shape != uncontrollable.shape or not np.all(np.isfinite(net)) or not np.all(np.isfinite(uncontrollable)):
            raise ValueError("net_consumption_kwh, non_shiftable_load_kwh, solar_generation_kwh: "
                             "must be finite and of one length")
        self.kpis.update(net, uncontrollable, previous_price, previous_carbon)
        self.recent_actuals.append((step - 1, uncontrollable))
        self.effective.observe_actual(step - 1, uncontrollable)
        self.issued.observe_actual(step - 1, uncontrollable)
        self.last_step = step
        return self.report()

    def on_forecast(self, origin_step, next_origin_step, point, scenarios=None) -> None:
        point = np.asarray(point, float)
        self.issued.add_forecast(origin_step, point, scenarios)
        for k in range(origin_step, next_origin_step):
            lead = k - origin_step
            window = slice(lead, lead + self.horizon)
            self.effective.add_forecast(k, point[:, window], None if scenarios is None else scenarios[:, :, window])
        for step, actual in self.recent_actuals:  # hours that arrived before this forecast
            if step >= origin_step:
                self.issued.observe_actual(step, actual)
                self.effective.observe_actual(step, actual)

    def on_observation_msg(self, msg) -> dict:
        """From a CommunityObservation (rclpy's, or rosbags' from a bag: same field names)."""
        return self.on_observation(msg.step, msg.net_consumption_kwh, msg.non_shiftable_load_kwh,
                                   msg.solar_generation_kwh, msg.previous_price_per_kwh,
                                   msg.previous_carbon_kg_per_kwh)

    def on_forecast_msg(self, msg) -> None:
        """From a ScenarioForecast; a malformed one raises ValueError naming the field."""
        b, h, n = len(msg.building_ids), int(msg.horizon), int(msg.n_scenarios)
        point = np.asarray(msg.point, float)
        if point.size != b * h or not np.all(np.isfinite(point)):
            raise ValueError(f"point: expected {b}*{h} finite values, got {point.size}")
        scenarios = None
        if n > 1:
            scenarios = np.asarray(msg.scenarios, float)
            if scenarios.size != n * b * h:
                raise ValueError(f"scenarios: expected {n}*{b}*{h} values, got {scenarios.size}")
            scenarios = scenarios.reshape(n, b, h)
        self.on_forecast(int(msg.origin_step), int(msg.next_origin_step), point.reshape(b, h), scenarios)

    def report(self) -> dict:
        """Flat name -> value of everything known so far (NaN-free: unknown metrics are left out)."""
        out = {}
        if self.kpis.hours:
            out.update({k: v for k, v in self.kpis.result().items() if not _missing(v)})
        for prefix, tracker in (("", self.effective), ("issued_", self.issued)):
            summary = tracker.summary()
            by_lead, pit = summary.pop("mae_by_lead"), summary.pop("pit")
            out.update({f"{prefix}{k}": v for k, v in summary.items() if not _missing(v)})
            out.update({f"{prefix}mae_lead_{i + 1}": v for i, v in enumerate(by_lead) if not _missing(v)})
            out.update({f"{prefix}pit_{i}": v for i, v in enumerate(pit)})
        return out


def _missing(value) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))
