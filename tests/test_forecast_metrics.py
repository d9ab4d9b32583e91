"""Forecast metrics: hand-computed cases, properties,
and the online tracker against a batch recount."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.stats import wasserstein_distance

from ems_metrics.forecast_metrics import (
    ForecastTracker,
    energy_score,
    interval_coverage,
    mac_h,
    mac_v,
    mae,
    pit_histogram,
    sdc_h,
    sdc_v,
    wasserstein_1d,
)

# --- hand-computed cases -------------------------------------------------------------------------


def test_mae():
    assert mae([1, 2, 3], [2, 2, 1]) == pytest.approx(1.0)  # (1 + 0 + 2) / 3
    assert mae([[1, 2], [0, 0]], [[1, 4], [0, 2]]) == pytest.approx(1.0)  # buildings averaged


def test_mac_v_compares_the_same_target_hours():
    now = [1.0, 2.0, 4.0]  # issued at t: hours t+1, t+2, t+3
    prev = [0.0, 1.5, 3.0]  # issued at t-1: hours t, t+1, t+2
    assert mac_v(now, prev) == pytest.approx((0.5 + 1.0) / 2)  # hours t+1, t+2: H - 1 = 2 terms
    assert mac_v(now, prev, shift=2) == pytest.approx(abs(1.0 - 3.0))  # only hour t+1 in common
    assert mac_v(now, now, shift=0) == 0.0


def test_mac_h():
    assert mac_h([1.0, 2.0, 4.0]) == pytest.approx((1 + 2) / 2)
    assert mac_h([[1.0, 2.0, 4.0], [0.0, 0.0, 0.0]]) == pytest.approx(0.75)


def test_energy_score_two_scenarios_two_hours():
    # y = (0, 0); x1 = (3, 4), x2 = (0, 1): ||y - x1|| = 5, ||y - x2|| = 1
    # -> first term (5 + 1) / 2 = 3.
    # ||x1 - x2|| = ||(3, 3)|| = 3 sqrt(2), counted twice in the double sum: 6 sqrt(2) / (2 * 2^2).
    es = energy_score([0.0, 0.0], [[3.0, 4.0], [0.0, 1.0]])
    assert es == pytest.approx(3 - 0.75 * math.sqrt(2), rel=1e-12)


def test_energy_score_of_one_scenario_is_the_euclidean_error():
    assert energy_score([0.0, 0.0], [[3.0, 4.0]]) == pytest.approx(5.0)


def test_wasserstein_equal_sizes_uses_order_statistics():
    assert wasserstein_1d([0, 1, 5], [3, 0, 2]) == pytest.approx(
        (0 + 1 + 2) / 3
    )  # [0,1,5] vs [0,2,3]


def test_wasserstein_unequal_sizes():
    # Quantile functions: a is 0 on (0, 1/2], 1 on (1/2, 1]; b is 0, 1, 2 on thirds.
    # |Q_a - Q_b| = 1 on (1/3, 1/2] and on (2/3, 1]: 1/6 + 1/3.
    assert wasserstein_1d([0, 1], [0, 1, 2]) == pytest.approx(0.5)


def test_sdc_h_compares_sorted_sets_not_labels():
    scen = np.array([[0.0, 2.0, 2.0], [1.0, 0.0, 5.0]])  # N = 2 scenarios, H = 3 hours
    # hour 1 vs 0: [0, 2] vs [0, 1] -> 0.5; hour 2 vs 1: [2, 5] vs [0, 2] -> 2.5
    # (labels would give 1.5, 3.5)
    assert sdc_h(scen) == pytest.approx((0.5 + 2.5) / 2)


def test_sdc_v():
    now = np.array([[1.0, 3.0], [2.0, 0.0]])  # issued at t: hours t+1, t+2
    prev = np.array([[9.0, 0.0], [9.0, 4.0]])  # issued at t-1: hours t, t+1
    # Hour t+1 only: {1, 2} vs {0, 4} -> ([1, 2] - [0, 4]) -> (1 + 2) / 2
    assert sdc_v(now, prev) == pytest.approx(1.5)


def test_shape_errors():
    with pytest.raises(ValueError):
        mae([1, 2], [1, 2, 3])
    with pytest.raises(ValueError):
        mac_h([1.0])
    with pytest.raises(ValueError):
        mac_v([1.0, 2.0], [1.0, 2.0], shift=2)  # no common target hour
    with pytest.raises(ValueError):
        energy_score([0.0, 0.0], [[0.0, 0.0, 0.0]])


# --- properties ----------------------------------------------------------------------------------

values = st.floats(-100, 100, allow_nan=False)


def scenario_sets(n=st.integers(1, 6), h=st.integers(2, 5)):
    return st.tuples(n, h).flatmap(lambda nh: arrays(float, nh, elements=values))


@given(scen=scenario_sets())
def test_sdc_of_a_set_with_itself_is_zero(scen):
    assert sdc_v(scen, scen, shift=0) == 0.0


@given(data=st.data(), scen=scenario_sets())
def test_sdc_symmetric_and_invariant_to_relabelling(data, scen):
    other = data.draw(arrays(float, scen.shape, elements=values))
    perm = data.draw(st.permutations(range(scen.shape[0])))
    assert sdc_v(scen, other, shift=0) == pytest.approx(sdc_v(other, scen, shift=0), abs=1e-9)
    assert sdc_v(scen[perm], other, shift=1) == pytest.approx(
        sdc_v(scen, other, shift=1), abs=1e-9
    )
    assert sdc_h(scen[perm]) == pytest.approx(sdc_h(scen), abs=1e-9)


@given(data=st.data(), scen=scenario_sets())
def test_energy_score_sharp_perfect_zero_nonnegative_relabelling(data, scen):
    actual = data.draw(arrays(float, scen.shape[1], elements=values))
    assert energy_score(actual, np.repeat(actual[None], scen.shape[0], axis=0)) == 0.0
    es = energy_score(actual, scen)
    assert es >= -1e-9
    perm = data.draw(st.permutations(range(scen.shape[0])))
    assert energy_score(actual, scen[perm]) == pytest.approx(es, abs=1e-9)


samples = arrays(float, st.integers(1, 8), elements=values)


@given(a=samples, b=samples)
def test_wasserstein_matches_scipy_and_is_symmetric(a, b):
    assert wasserstein_1d(a, b) == pytest.approx(wasserstein_distance(a, b), abs=1e-9)
    assert wasserstein_1d(a, b) == pytest.approx(wasserstein_1d(b, a), abs=1e-9)


@given(a=samples, k=st.integers(2, 4))
def test_wasserstein_of_a_replicated_sample_is_zero(a, k):
    assert wasserstein_1d(a, np.tile(a, k)) == pytest.approx(0.0, abs=1e-9)


# --- tracker -------------------------------------------------------------------------------------


def batch_metrics(points, scens, actual, leads_at):
    """The tracker's summary recounted from all forecasts at once (origins 0..T-1, every hour)."""
    t_end = len(actual)
    got = {
        k: []
        for k in ("mae", "mac_v", "mac_h", "es", "sdc_v", "sdc_h", "coverage_80", "coverage_90")
    }
    by_lead = [[] for _ in range(points.shape[-1])]
    pit = np.zeros(10)
    for k in range(t_end):
        n = min(leads_at(k), t_end - k)
        point, scen, y = (
            points[k][:, :n],
            scens[k][:, :, :n].transpose(1, 0, 2),
            actual[k : k + n].T,
        )
        got["mae"].append(mae(y, point))
        got["es"].append(energy_score(y, scen))
        got["coverage_80"].append(interval_coverage(y, scen, 0.1, 0.9))
        got["coverage_90"].append(interval_coverage(y, scen, 0.05, 0.95))
        pit += pit_histogram(y, scen)
        for lead in range(n):
            by_lead[lead].append(np.abs(y[:, lead] - point[:, lead]).mean())
        if n >= 2:
            got["mac_h"].append(mac_h(point))
            got["sdc_h"].append(sdc_h(scen))
        n_prev = min(leads_at(k - 1), t_end - k + 1)
        if k > 0 and n_prev >= 2:  # the previous issue covers hour k + 1 onwards
            got["mac_v"].append(mac_v(point, points[k - 1][:, :n_prev]))
            got["sdc_v"].append(sdc_v(scen, scens[k - 1][:, :, :n_prev].transpose(1, 0, 2)))
    out = {k: float(np.mean(v)) if v else None for k, v in got.items()}
    out["mae_by_lead"] = [float(np.mean(v)) for v in by_lead if v]
    out["pit"] = (pit / pit.sum()).tolist()
    return out


def test_tracker_matches_batch_recount_with_truncated_horizons():
    rng = np.random.default_rng(0)
    t_end, b, n_scen, lead = 40, 3, 5, 6
    actual = rng.normal(size=(t_end, b))
    points = rng.normal(size=(t_end, b, lead))
    scens = points[:, None] + rng.normal(size=(t_end, n_scen, b, lead))
    tracker = ForecastTracker(end_step=t_end)
    for k in range(t_end):
        tracker.add_forecast(k, points[k], scens[k])
        tracker.observe_actual(k, actual[k])
    assert not tracker._pending  # every origin scored, the last ones on their truncated horizon
    got, expected = tracker.summary(), batch_metrics(points, scens, actual, lambda k: lead)
    assert got.keys() == expected.keys()
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, rel=1e-12), name
    assert sum(got["pit"]) == pytest.approx(1.0)


def test_reused_forecast_is_vertically_stable():
    """The effective forecast of FHC between revisions is the same issue shifted:
    MAC_V = SDC_V = 0."""
    rng = np.random.default_rng(1)
    horizon, v_f = 4, 3
    issue = rng.normal(size=(2, horizon + v_f - 1))
    scen = rng.normal(size=(7, 2, horizon + v_f - 1))
    tracker = ForecastTracker()
    for k in range(v_f):
        tracker.add_forecast(k, issue[:, k : k + horizon], scen[:, :, k : k + horizon])
    summary = tracker.summary()
    assert summary["mac_v"] == 0.0 and summary["sdc_v"] == 0.0
    assert summary["mae"] is None and summary["es"] is None and summary["mae_by_lead"] == []


def test_tracker_hand_case():
    tracker = ForecastTracker(end_step=3)
    tracker.add_forecast(0, [[1.0, 3.0]])  # hours 0, 1
    tracker.observe_actual(0, [2.0])
    tracker.add_forecast(1, [[2.0, 2.0]])  # hours 1, 2
    tracker.observe_actual(1, [2.0])
    tracker.add_forecast(2, [[0.0, 9.0]])  # hour 2 (hour 3 is past the end of the data)
    tracker.observe_actual(2, [1.0])
    summary = tracker.summary()
    # origin 0: |2-1|, |2-3| -> 1; origin 1: |2-2|, |1-2| -> 0.5; origin 2: |1-0| -> 1
    assert summary["mae"] == pytest.approx((1 + 0.5 + 1) / 3)
    assert summary["mae_by_lead"] == pytest.approx([(1 + 0 + 1) / 3, (1 + 1) / 2])
    assert summary["mac_v"] == pytest.approx((abs(2 - 3) + abs(0 - 2)) / 2)  # hour 1, then hour 2
    assert summary["mac_h"] == pytest.approx((2 + 0) / 2)  # origin 2 has a single lead left
    assert summary["es"] is None and summary["sdc_v"] is None and summary["sdc_h"] is None


def test_tracker_memory_is_bounded_over_a_year():
    rng = np.random.default_rng(2)
    tracker, lead = ForecastTracker(), 24
    for k in range(8760):
        tracker.add_forecast(k, rng.normal(size=(2, lead)))
        tracker.observe_actual(k, rng.normal(size=2))
        assert len(tracker._pending) <= lead
    assert len(tracker.summary()["mae_by_lead"]) == lead


def test_forecast_with_a_missed_hour_is_dropped():
    tracker = ForecastTracker()
    tracker.add_forecast(0, [[1.0, 1.0]])
    tracker.observe_actual(0, [1.0])
    tracker.observe_actual(2, [1.0])  # hour 1 never observed
    assert not tracker._pending and tracker.summary()["mae"] is None


def test_tracker_rejects_bad_input():
    tracker = ForecastTracker()
    tracker.add_forecast(5, [[1.0, 2.0]])
    with pytest.raises(ValueError):
        tracker.add_forecast(5, [[1.0, 2.0]])
    with pytest.raises(ValueError):
        tracker.add_forecast(6, [[1.0, 2.0]], scenarios=np.zeros((3, 2, 2)))


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    t_end=st.integers(1, 12),
    lead=st.integers(1, 5),
    b=st.integers(1, 3),
)
def test_tracker_matches_batch_recount_property(seed, t_end, lead, b):
    rng = np.random.default_rng(seed)
    actual = rng.normal(size=(t_end, b))
    points = rng.normal(size=(t_end, b, lead))
    scens = rng.normal(size=(t_end, 3, b, lead))
    leads = rng.integers(1, lead + 1, size=t_end)  # horizons may also vary between origins
    tracker = ForecastTracker(end_step=t_end)
    for k in range(t_end):
        tracker.add_forecast(k, points[k][:, : leads[k]], scens[k][..., : leads[k]])
        tracker.observe_actual(k, actual[k])
    expected = batch_metrics(points, scens, actual, lambda k: leads[k])
    got = tracker.summary()
    for name, value in expected.items():
        if value is None:  # no origin had it (e.g. a single lead)
            assert got[name] is None, name
        else:
            assert got[name] == pytest.approx(value, rel=1e-12), name


# --- calibration: interval coverage and PIT ------------------------------------------------------


def test_interval_coverage_hand_case():
    # 0..10 (N = 11): quantile p at position 12 p: 0.2 (10 %), 9.8 (90 %); 5-95 %: clamped to 0, 10
    scen = np.arange(11.0)[:, None]
    assert interval_coverage([0.1], scen, 0.1, 0.9) == 0.0
    assert interval_coverage([0.25], scen, 0.1, 0.9) == 1.0
    assert interval_coverage([9.9], scen, 0.1, 0.9) == 0.0
    assert interval_coverage([9.9], scen, 0.05, 0.95) == 1.0
    # two buildings x two hours: 3 of 4 targets inside
    scen2 = np.broadcast_to(np.arange(11.0)[:, None], (2, 11, 2))
    assert interval_coverage([[5.0, 0.0], [2.0, 8.0]], scen2, 0.1, 0.9) == 0.75


def test_pit_hand_cases():
    scen = np.array([[1.0], [2.0], [3.0]])  # N = 3: PIT intervals of width 1/4
    # y = 2.5 exceeds 2 scenarios: PIT uniform on [2/4, 3/4] -> bins 5, 6 (of 10) get 0.4, 0.6...
    # exactly:
    hist = pit_histogram([2.5], scen)
    expected = np.zeros(10)
    expected[5], expected[6], expected[7] = 0.4, 0.4, 0.2  # [0.5, 0.75] over bins of 0.1
    np.testing.assert_allclose(hist, expected, atol=1e-12)
    # below every scenario: [0, 1/4]
    np.testing.assert_allclose(pit_histogram([0.0], scen)[:3], [0.4, 0.4, 0.2], atol=1e-12)
    # a perfect sharp forecast (every scenario equals y): ties spread the PIT over [0, 1], flat
    np.testing.assert_allclose(
        pit_histogram([2.0], np.full((3, 1), 2.0)), np.full(10, 0.1), atol=1e-12
    )


def test_pit_is_flat_and_coverage_nominal_for_a_calibrated_ensemble():
    rng = np.random.default_rng(1)
    n, targets = 75, 20000
    y = rng.normal(size=(targets, 1))
    scen = rng.normal(size=(targets, n, 1))  # same distribution as y: calibrated
    hist = pit_histogram(y, scen) / targets
    np.testing.assert_allclose(hist, 0.1, atol=0.01)
    assert interval_coverage(y, scen, 0.1, 0.9) == pytest.approx(0.8, abs=0.015)
    assert interval_coverage(y, scen, 0.05, 0.95) == pytest.approx(0.9, abs=0.015)
    # too narrow a spread: the PIT piles up in the outer bins and coverage falls short
    narrow = pit_histogram(y, 0.5 * scen) / targets
    assert narrow[0] > 0.15 and narrow[-1] > 0.15 and narrow[5] < 0.1
    assert interval_coverage(y, 0.5 * scen, 0.1, 0.9) < 0.6


@settings(max_examples=50, deadline=None)
@given(
    arrays(float, (3, 6, 4), elements=st.floats(-5, 5)),
    arrays(float, (3, 4), elements=st.floats(-5, 5)),
)
def test_pit_counts_every_target_once_and_ignores_labels(scen, y):
    hist = pit_histogram(y, scen)
    assert hist.sum() == pytest.approx(y.size)
    assert np.all(hist >= -1e-12)
    np.testing.assert_allclose(pit_histogram(y, scen[:, ::-1]), hist, atol=1e-9)
