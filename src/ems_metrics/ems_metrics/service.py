"""Online metrics of a run, fed the same observations and forecasts as the other nodes. Pure core.

An observation published at the start of hour k carries hour k-1: it feeds the KPIs and the
actuals. A forecast issued at origin o is scored as issued, and is also the *effective* forecast of
hours o .. next_origin-1 (leads k-o .. k-o+H-1 at hour k, docs/design.md section 4).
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
    """Forecast metrics and district KPIs of a run so far, fed one message at a time."""

    def __init__(
        self,
        horizon: int,
        end_step: int | None = None,
        *,
        load_factor_window: int | None = None,
        labelled_windows: bool = False,
        with_export_price: bool = False,
    ):
        self.horizon = int(horizon)
        # KpiTracker's options: the load-factor block in steps (default 730), or windows by the
        # label each observation gives; an export price each observation gives.
        self.kpis = KpiTracker(
            load_factor_window,
            labelled_windows=labelled_windows,
            with_export_price=with_export_price,
        )
        self.effective = ForecastTracker(end_step=end_step)
        self.issued = ForecastTracker(end_step=end_step)
        self.last_step = None
        self.n_buildings: int | None = None  # fixed by the first observation or forecast accepted
        self.last_forecast: tuple[int, int] | None = (
            None  # (origin, next_origin) of the newest forecast
        )
        self.recent_actuals = collections.deque(maxlen=2 * self.horizon)  # (step, actual[B])
        self._labels = self._export = None  # per absolute step (for_data)

    @classmethod
    def for_data(cls, horizon: int, end_step: int | None, data) -> "MetricsService":
        """The service of a run on ``data`` (a CommunityData): the load-factor window of its
        step, its calendar-month windows where the site asks for them, its export price; the
        observations then need not carry them.
        """
        from .kpis import load_factor_window

        labels = data.window_labels()
        service = cls(
            horizon,
            end_step,
            load_factor_window=None if labels is not None else load_factor_window(data.step_hours),
            labelled_windows=labels is not None,
            with_export_price=data.export_price_per_kwh is not None,
        )
        service._labels, service._export = labels, data.export_price_per_kwh
        return service

    def on_observation(
        self,
        step,
        net_kwh,
        load_kwh,
        solar_kwh,
        previous_price,
        previous_carbon,
        window_label=None,
        previous_export_price=None,
    ) -> dict:
        """Take the observation of hour ``step`` and return the report; ValueError if unusable.

        ``window_label`` and ``previous_export_price`` are those of the step it carries (step - 1),
        given when the KPI tracker takes them (see ``__init__``).
        """
        # Every check before any state changes: a rejected observation leaves no trace.
        step = int(step)
        if self._labels is not None and window_label is None and 0 < step <= len(self._labels):
            window_label = self._labels[step - 1]
        if self._export is not None and previous_export_price is None:
            if 0 < step <= len(self._export):
                previous_export_price = float(self._export[step - 1])
        if self.last_step is not None and step <= self.last_step:
            raise ValueError(
                f"step: {step} is not after the last observation's {self.last_step} "
                "(a repeat or out of order)"
            )
        b = self.n_buildings
        net = _checked("net_consumption_kwh", net_kwh, b)
        b = net.shape[0]
        uncontrollable = _checked("non_shiftable_load_kwh", load_kwh, b) - _checked(
            "solar_generation_kwh", solar_kwh, b
        )
        for name, value in (
            ("previous_price_per_kwh", previous_price),
            ("previous_carbon_kg_per_kwh", previous_carbon),
        ):
            if not 0.0 <= float(value) <= MAX_ABS:
                raise ValueError(
                    f"{name}: expected a finite value in [0, {MAX_ABS:g}], got {value}"
                )
        if previous_export_price is not None and not abs(float(previous_export_price)) <= MAX_ABS:
            raise ValueError(
                "previous_export_price_per_kwh: expected a finite value in "
                f"[-{MAX_ABS:g}, {MAX_ABS:g}], got {previous_export_price}"
            )
        # the tracker checks its options before it changes: first, so a rejection leaves no trace
        self.kpis.update(
            net,
            uncontrollable,
            previous_price,
            previous_carbon,
            window_label,
            previous_export_price,
        )
        self.n_buildings = b
        self.recent_actuals.append((step - 1, uncontrollable))
        self.effective.observe_actual(step - 1, uncontrollable)
        self.issued.observe_actual(step - 1, uncontrollable)
        self.last_step = step
        return self.report()

    def on_forecast(self, origin_step, next_origin_step, point, scenarios=None) -> None:
        """Point [B, H_F], scenarios [N, B, H_F] or None; ValueError naming the field if
        unusable.
        """
        origin_step, next_origin_step = int(origin_step), int(next_origin_step)
        point = np.asarray(point, float)
        if next_origin_step <= origin_step:
            raise ValueError(
                f"next_origin_step: {next_origin_step} must follow origin_step {origin_step}"
            )
        if self.last_forecast is not None and origin_step < self.last_forecast[1]:
            raise ValueError(
                f"origin_step: {origin_step} is before the newest forecast's next_origin_step "
                f"{self.last_forecast[1]} (a repeat, out of order or overlapping)"
            )
        if point.ndim != 2 or (
            self.n_buildings is not None and point.shape[0] != self.n_buildings
        ):
            raise ValueError(
                f"point: expected [{self.n_buildings or 'B'}, H_F], got shape {point.shape}"
            )
        need = next_origin_step - origin_step + self.horizon - 1
        if point.shape[1] < need:
            raise ValueError(
                f"horizon: {point.shape[1]} leads do not cover horizon {self.horizon} "
                f"for revision period {next_origin_step - origin_step} (need {need})"
            )
        _bounded("point", point)
        if scenarios is not None:
            scenarios = np.asarray(scenarios, float)
            if scenarios.ndim != 3 or scenarios.shape[1:] != point.shape:
                raise ValueError(
                    f"scenarios: expected [N, {point.shape[0]}, {point.shape[1]}], "
                    f"got shape {scenarios.shape}"
                )
            _bounded("scenarios", scenarios)
        self.n_buildings = point.shape[0]
        self.last_forecast = (origin_step, next_origin_step)
        self.issued.add_forecast(origin_step, point, scenarios)
        for k in range(origin_step, next_origin_step):
            lead = k - origin_step
            window = slice(lead, lead + self.horizon)
            self.effective.add_forecast(
                k, point[:, window], None if scenarios is None else scenarios[:, :, window]
            )
        for step, actual in self.recent_actuals:  # hours that arrived before this forecast
            if step >= origin_step:
                self.issued.observe_actual(step, actual)
                self.effective.observe_actual(step, actual)

    def on_observation_msg(self, msg) -> dict:
        """From a CommunityObservation (rclpy's, or rosbags' from a bag: same field names)."""
        return self.on_observation(
            msg.step,
            msg.net_consumption_kwh,
            msg.non_shiftable_load_kwh,
            msg.solar_generation_kwh,
            msg.previous_price_per_kwh,
            msg.previous_carbon_kg_per_kwh,
        )

    def on_forecast_msg(self, msg) -> None:
        """From a ScenarioForecast; a malformed one raises ValueError naming the field."""
        b, h, n = len(msg.building_ids), int(msg.horizon), int(msg.n_scenarios)
        for name, value in (("building_ids", b), ("horizon", h), ("n_scenarios", n)):
            if value < 1:
                raise ValueError(f"{name}: expected >= 1, got {value}")
        if self.n_buildings is not None and b != self.n_buildings:
            raise ValueError(
                f"building_ids: {b} buildings, the observations have {self.n_buildings}"
            )
        point = np.asarray(msg.point, float)
        if point.size != b * h or not np.all(np.isfinite(point)):
            raise ValueError(f"point: expected {b}*{h} finite values, got {point.size}")
        scenarios = None
        if n > 1:
            scenarios = np.asarray(msg.scenarios, float)
            if scenarios.size != n * b * h:
                raise ValueError(f"scenarios: expected {n}*{b}*{h} values, got {scenarios.size}")
            scenarios = scenarios.reshape(n, b, h)
        self.on_forecast(
            int(msg.origin_step), int(msg.next_origin_step), point.reshape(b, h), scenarios
        )

    def report(self) -> dict:
        """Flat name -> value of everything known so far (NaN-free: unknown metrics are left
        out).
        """
        out = {}
        if self.kpis.hours:
            out.update({k: v for k, v in self.kpis.result().items() if not _missing(v)})
        for prefix, tracker in (("", self.effective), ("issued_", self.issued)):
            summary = tracker.summary()
            by_lead, pit = summary.pop("mae_by_lead"), summary.pop("pit")
            out.update({f"{prefix}{k}": v for k, v in summary.items() if not _missing(v)})
            out.update(
                {f"{prefix}mae_lead_{i + 1}": v for i, v in enumerate(by_lead) if not _missing(v)}
            )
            out.update({f"{prefix}pit_{i}": v for i, v in enumerate(pit)})
        return out


# Beyond this magnitude (kWh per building and hour; $ or kg per kWh) a value is a unit or encoding
# error, not data: reject it rather than let squares overflow into inf/NaN metrics.
MAX_ABS = 1e6


def _bounded(field: str, array: np.ndarray) -> None:
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{field}: non-finite value")
    if array.size and np.max(np.abs(array)) > MAX_ABS:
        raise ValueError(
            f"{field}: |value| {np.max(np.abs(array)):.3g} > {MAX_ABS:g} (wrong units?)"
        )


def _checked(field: str, values, n: int | None) -> np.ndarray:
    array = np.asarray(values, float)
    if array.ndim != 1 or array.size < 1 or (n is not None and array.shape != (n,)):
        raise ValueError(
            f"{field}: expected {n or 'one value per building (>= 1)'} values, "
            f"got shape {array.shape}"
        )
    _bounded(field, array)
    return array


def _missing(value) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))
