"""Forecast accuracy and stability metrics (PAPER.md, "Metrics"), and an online tracker.

Array conventions: the last axis is the horizon (lead 0 = the first target hour of an issue);
scenario sets put the scenario axis just before it ([..., N, H]). Any leading axes (e.g. buildings:
[B, H], [B, N, H]) are averaged over, so each function returns one float.

Vertical metrics (MAC_V, SDC_V) compare an issue with an earlier one on the target hours both
cover. Both arrays are passed as issued, and ``shift`` says how many hours earlier ``prev`` was
issued: ``now[..., j]`` and ``prev[..., j + shift]`` forecast the same hour. With two H-lead issues
one hour apart (shift = 1) that is the paper's 1/(H-1) sum_{i=1..H-1}. Horizontal metrics (MAC_H,
SDC_H) compare consecutive leads of one issue: the paper's 1/(H-1) sum_{i=2..H}. SDC uses the MAC
index ranges (PAPER.md notes the printed SDC ranges are swapped) and compares scenario sets by the
1-D Wasserstein-1 distance at each target hour, i.e. by order statistics, not scenario labels.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.distance import pdist


def mae(actual, forecast):
    """Mean absolute error over the horizon (and leading axes)."""
    actual, forecast = np.asarray(actual, dtype=float), np.asarray(forecast, dtype=float)
    _same_shape(actual, forecast)
    return float(np.mean(np.abs(actual - forecast)))


def mac_v(forecast_now, forecast_prev, shift=1):
    """Mean absolute change between an issue and the one issued ``shift`` hours earlier.

    forecast_now [..., L] and forecast_prev [..., L'] as issued; the min(L, L' - shift) target
    hours both cover are compared: now[..., j] with prev[..., j + shift].
    """
    now, prev = _overlap(
        np.asarray(forecast_now, dtype=float), np.asarray(forecast_prev, dtype=float), shift
    )
    _same_shape(now, prev)
    return float(np.mean(np.abs(now - prev)))


def mac_h(forecast):
    """Mean absolute change between consecutive leads of one issue (needs H >= 2)."""
    forecast = np.asarray(forecast, dtype=float)
    _min_horizon(forecast, 2)
    return float(np.mean(np.abs(np.diff(forecast, axis=-1))))


def energy_score(actual, scenarios):
    """Energy score (beta = 1, Euclidean norm over the horizon) of equiprobable scenarios.

    actual [..., H], scenarios [..., N, H]:
    ES = 1/N sum_j ||y - x_j|| - 1/(2 N^2) sum_j sum_k ||x_j - x_k||.
    """
    actual, scenarios = _scenario_pair(actual, scenarios)
    n, h = scenarios.shape[-2:]
    sets = scenarios.reshape(-1, n, h)
    to_actual = np.linalg.norm(sets - actual.reshape(-1, 1, h), axis=-1).mean(axis=-1)
    # pdist gives each unordered pair once: the double sum counts it twice.
    spread = np.array([pdist(s).sum() for s in sets]) / n**2
    return float(np.mean(to_actual - spread))


def wasserstein_1d(a, b):
    """Wasserstein-1 distance between the empirical distributions of samples a [N] and b [M]."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"samples must be 1-D, got {a.shape}, {b.shape}")
    return float(_w1_sets(a[:, None], b[:, None])[0])


def sdc_v(scen_now, scen_prev, shift=1):
    """Scenario distribution change between an issue and the one issued ``shift`` hours earlier.

    scen_now [..., N, H], scen_prev [..., M, H'] as issued (see the module docstring).
    """
    now, prev = _overlap(
        np.asarray(scen_now, dtype=float), np.asarray(scen_prev, dtype=float), shift
    )
    if now.ndim < 2 or now.shape[:-2] != prev.shape[:-2] or now.ndim != prev.ndim:
        raise ValueError(
            "scenario sets must be [..., N, H] with equal leading axes, "
            f"got {now.shape}, {prev.shape}"
        )
    return float(np.mean(_w1_sets(now, prev)))


def sdc_h(scen):
    """Scenario distribution change between consecutive leads of one issue [..., N, H >= 2]."""
    scen = np.asarray(scen, dtype=float)
    _min_horizon(scen, 2)
    return float(np.mean(_w1_sets(scen[..., 1:], scen[..., :-1])))


def interval_coverage(actual, scenarios, lower, upper):
    """Share of targets inside the scenarios' [lower, upper] quantile interval.

    actual [..., H], scenarios [..., N, H]; e.g. lower, upper = 0.1, 0.9 for the 10-90 % interval.
    Quantiles at plotting positions p (N + 1) ("weibull"): then an outcome drawn like the
    scenarios falls inside with probability upper - lower (exactly when the positions are whole
    numbers, to within 1 / (N + 1) otherwise), where the usual p (N - 1) + 1 gives 0.78, not 0.80,
    for the 10-90 % interval of 75 scenarios.
    """
    actual, scenarios = _scenario_pair(actual, scenarios)
    lo, hi = np.quantile(scenarios, [lower, upper], axis=-2, method="weibull")
    return float(np.mean((actual >= lo) & (actual <= hi)))


PIT_BINS = 10


def pit_histogram(actual, scenarios, bins=PIT_BINS):
    """Counts [bins] of the randomised PIT of each target, spread exactly rather than drawn.

    With N scenarios an outcome that exceeds r of them (and ties t) has a PIT uniform on
    [r, r + t + 1] / (N + 1); each target adds that interval's share of each bin, so the counts sum
    to the number of targets and are flat (in expectation) for a calibrated forecast.
    """
    actual, scenarios = _scenario_pair(actual, scenarios)
    n = scenarios.shape[-2]
    below = (scenarios < actual[..., None, :]).sum(axis=-2).ravel()
    ties = (scenarios == actual[..., None, :]).sum(axis=-2).ravel()
    a, b = below / (n + 1), (below + ties + 1) / (n + 1)
    edges = np.linspace(0.0, 1.0, bins + 1)
    overlap = np.clip(
        np.minimum(b[:, None], edges[1:]) - np.maximum(a[:, None], edges[:-1]), 0.0, None
    )
    return (overlap / (b - a)[:, None]).sum(axis=0)


def _scenario_pair(actual, scenarios):
    actual, scenarios = np.asarray(actual, dtype=float), np.asarray(scenarios, dtype=float)
    if scenarios.ndim < 2 or scenarios.shape[:-2] + scenarios.shape[-1:] != actual.shape:
        raise ValueError(
            "scenarios must be [..., N, H] for actual [..., H], "
            f"got {scenarios.shape}, {actual.shape}"
        )
    return actual, scenarios


def _w1_sets(a, b):
    """W1 between sample sets along axis -2, for each remaining index.

    a [..., N, H], b [..., M, H].

    The distance is the integral over u in (0, 1] of |Q_a(u) - Q_b(u)| for the empirical quantile
    functions, which are steps at u = i/N and j/M. Integer breakpoints (in units of 1/(N M)) keep
    the merge exact. For N == M it is the mean absolute difference of the order statistics.
    """
    a, b = np.sort(a, axis=-2), np.sort(b, axis=-2)
    n, m = a.shape[-2], b.shape[-2]
    if n == m:
        return np.mean(np.abs(a - b), axis=-2)
    breaks = np.union1d(np.arange(1, n + 1) * m, np.arange(1, m + 1) * n)
    widths = np.diff(breaks, prepend=0) / (n * m)
    ia, ib = (breaks - 1) // m, (breaks - 1) // n  # order statistic in force on each piece
    return np.einsum("k,...kh->...h", widths, np.abs(a[..., ia, :] - b[..., ib, :]))


def _same_shape(x, y):
    if x.shape != y.shape:
        raise ValueError(f"shapes differ: {x.shape} vs {y.shape}")


def _min_horizon(x, h):
    if x.ndim == 0 or x.shape[-1] < h:
        raise ValueError(f"need a horizon of at least {h}, got shape {x.shape}")


def _overlap(now, prev, shift):
    """The parts of two issues ``shift`` hours apart that forecast the same target hours."""
    if shift < 0:
        raise ValueError(f"shift must be >= 0, got {shift}")
    common = min(now.shape[-1], prev.shape[-1] - shift)
    if common < 1:
        raise ValueError(
            f"issues {shift} h apart with horizons {now.shape[-1]}, {prev.shape[-1]} "
            "do not overlap"
        )
    return now[..., :common], prev[..., shift : shift + common]


@dataclass
class _Pending:
    """A forecast waiting for the actuals of its targets."""

    point: np.ndarray  # [B, L]
    scenarios: np.ndarray | None  # [B, N, L]
    actual: np.ndarray  # [B, L], filled as hours are observed
    seen: np.ndarray  # [L] bool


class ForecastTracker:
    """Online forecast metrics averaged over origins and buildings.

    At each origin hour k, ``add_forecast(k, point, scenarios)`` with the forecast used at k: point
    [B, L] (lead 0 = hour k), optional scenarios [N, B, L] (the ScenarioForecast layout). Then, as
    hours become known, ``observe_actual(step, actual_b)`` with the actual values [B] of hour
    ``step``. Origins and observed hours must each increase; an actual is used only by forecasts
    already added that target its hour (in the EMS loop forecasts target hours not yet observed,
    so nothing is lost). A forecast one of whose hours was skipped is dropped unscored.

    Stability (MAC_V, MAC_H, SDC_V, SDC_H) is scored when a forecast arrives; MAC_V/SDC_V against
    the previous one added, ``shift`` = the hours between them. Accuracy (MAE, ES) is scored once
    every target of an origin is observed; targets at or after ``end_step`` (the end of the data)
    are dropped on arrival, so origins near the end are scored on their shorter horizon. Each
    origin counts once per metric: its building-mean, averaged over origins. Only forecasts
    with unobserved targets are kept, so memory stays bounded over any run length.
    """

    def __init__(self, end_step=None):
        self.end_step = end_step
        self._pending = {}  # origin -> _Pending
        self._last = None  # (origin, point, scenarios) of the previous forecast
        self._sums = {
            name: 0.0
            for name in (
                "mae",
                "mac_v",
                "mac_h",
                "es",
                "sdc_v",
                "sdc_h",
                "coverage_80",
                "coverage_90",
            )
        }
        self._pit = np.zeros(PIT_BINS)
        self._counts = dict.fromkeys(self._sums, 0)
        self._lead_sums = np.zeros(0)
        self._lead_counts = np.zeros(0, dtype=int)

    def add_forecast(self, step, point, scenarios=None):
        """Record the forecast used at origin ``step`` and score its stability against the last."""
        point = np.atleast_2d(np.asarray(point, dtype=float))
        if scenarios is not None:
            scenarios = np.asarray(scenarios, dtype=float)
            if scenarios.ndim != 3 or scenarios.shape[1:] != point.shape:
                raise ValueError(
                    f"scenarios must be [N, B, L] for point {point.shape}, got {scenarios.shape}"
                )
            scenarios = scenarios.transpose(1, 0, 2)  # [B, N, L]: metrics reduce over leading axes
        if self._last is not None and step <= self._last[0]:
            raise ValueError(f"origins must increase: {step} after {self._last[0]}")
        if self.end_step is not None:
            keep = max(0, min(point.shape[-1], self.end_step - step))
            point = point[..., :keep]
            scenarios = None if scenarios is None else scenarios[..., :keep]
        if point.shape[-1] == 0:
            return
        self._score_stability(step, point, scenarios)
        self._pending[step] = _Pending(
            point, scenarios, np.zeros(point.shape), np.zeros(point.shape[-1], dtype=bool)
        )

    def observe_actual(self, step, actual_b):
        """Fill in the actuals [B] of hour ``step`` and score every forecast it completes."""
        actual_b = np.asarray(actual_b, dtype=float)
        for origin, entry in list(self._pending.items()):
            lead = step - origin
            if lead >= len(
                entry.seen
            ):  # an hour it needed was never observed: it cannot be scored
                del self._pending[origin]
                continue
            if lead < 0 or entry.seen[lead]:
                continue
            entry.actual[:, lead] = actual_b
            entry.seen[lead] = True
            if entry.seen.all():
                self._score_accuracy(entry)
                del self._pending[origin]

    def summary(self):
        """Metrics so far: mae, mae_by_lead (list), mac_v, mac_h, es, sdc_v, sdc_h, coverage_80
        (10-90 % interval), coverage_90 (5-95 %) and pit (list: share of targets per PIT bin);
        None (or an empty list) if none yet.
        """
        out = {name: self._sums[name] / n if n else None for name, n in self._counts.items()}
        out["mae_by_lead"] = (self._lead_sums / self._lead_counts).tolist()
        total = self._pit.sum()
        out["pit"] = (self._pit / total).tolist() if total else []
        return out

    def _add(self, name, value):
        self._sums[name] += value
        self._counts[name] += 1

    def _score_stability(self, step, point, scenarios):
        if point.shape[-1] >= 2:
            self._add("mac_h", mac_h(point))
            if scenarios is not None:
                self._add("sdc_h", sdc_h(scenarios))
        if self._last is not None:
            last_step, last_point, last_scen = self._last
            shift = step - last_step
            if last_point.shape[-1] > shift:
                self._add("mac_v", mac_v(point, last_point, shift))
                if scenarios is not None and last_scen is not None:
                    self._add("sdc_v", sdc_v(scenarios, last_scen, shift))
        self._last = (step, point, scenarios)

    def _score_accuracy(self, entry):
        point, actual = entry.point, entry.actual
        self._add("mae", mae(actual, point))
        if entry.scenarios is not None:
            self._add("es", energy_score(actual, entry.scenarios))
            self._add("coverage_80", interval_coverage(actual, entry.scenarios, 0.1, 0.9))
            self._add("coverage_90", interval_coverage(actual, entry.scenarios, 0.05, 0.95))
            self._pit += pit_histogram(actual, entry.scenarios)
        leads = point.shape[-1]
        if leads > len(self._lead_sums):
            self._lead_sums = np.pad(self._lead_sums, (0, leads - len(self._lead_sums)))
            self._lead_counts = np.pad(self._lead_counts, (0, leads - len(self._lead_counts)))
        self._lead_sums[:leads] += np.abs(actual - point).mean(axis=0)
        self._lead_counts[:leads] += 1
