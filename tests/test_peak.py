"""The FHC's peak term in the planner: the running window peaks it is priced against."""

import numpy as np
import pytest
from test_planner import B, H, forecast, state

from ems_core.schedule import ReplanSchedule
from ems_metrics.kpis import district_kpis
from ems_optimizer.factory import make_planner
from ems_optimizer.fhc import FhcProblem
from ems_optimizer.peak import RunningPeaks
from ems_optimizer.planner import Planner, PlanningState


def test_running_peaks_by_hand():
    peaks = RunningPeaks(first_step=10, window=4)  # windows: 10-13, 14-17, 18-21
    peaks.observe(9, 99.0)  # before the run: not counted
    assert np.all(np.isinf(peaks.reference(11, 3)))  # nothing measured in window 0 yet
    peaks.observe(10, 3.0)
    peaks.observe(11, 5.0)
    peaks.observe(12, 4.0)
    peaks.observe(12, float("nan"))  # a missing value is skipped, not a peak
    np.testing.assert_array_equal(peaks.reference(13, 3), [5.0, np.inf, np.inf])
    assert np.all(np.isinf(peaks.reference(14, 3)))  # window 1 starts: nothing measured in it
    peaks.observe(14, 2.0)
    np.testing.assert_array_equal(peaks.reference(15, 4), [2.0, 2.0, 2.0, np.inf])
    with pytest.raises(ValueError, match="window"):
        RunningPeaks(0, 0)


def test_calendar_month_labels_and_hours_past_them():
    labels = np.array([7, 7, 7, 8, 8, 9])  # a label per step of the data (e.g. year * 12 + month)
    peaks = RunningPeaks(first_step=1, labels=labels)
    values = [50.0, 1.0, 3.0, 2.0, 4.0, 6.0]
    peaks.observe(0, values[0])  # before the run
    peaks.observe(1, values[1])
    np.testing.assert_array_equal(peaks.reference(2, 3), [1.0, np.inf, np.inf])
    peaks.observe(2, values[2])
    peaks.observe(3, values[3])
    np.testing.assert_array_equal(peaks.reference(4, 3), [2.0, np.inf, np.inf])
    peaks.observe(4, values[4])
    peaks.observe(5, values[5])
    assert np.all(np.isinf(peaks.reference(6, 2)))  # past the data: no window
    with pytest.raises(ValueError, match="not both"):
        RunningPeaks(0, 4, labels)
    # a long run keeps only the newest two windows
    assert set(peaks._peak) == {8, 9}


def test_the_windows_are_the_metrics_windows():
    """Each window's peak is the maximum the load-factor KPI divides that window's mean by."""
    rng = np.random.default_rng(0)
    start, hours, window = 5, 23, 7  # blocks of 7, 7, 7 and a partial 2
    district = rng.uniform(0, 10, hours)
    peaks, maxima = RunningPeaks(start, window), []
    for k, value in enumerate(district):
        peaks.observe(start + k, value)
        if (k + 1) % window == 0 or k == hours - 1:  # the window's last hour, once measured
            maxima.append(peaks.reference(start + k, 1)[0])
    means = [b.mean() for b in np.split(district, [7, 14, 21])]
    ones = np.ones(hours)
    kpi = district_kpis(district[:, None], district[:, None], ones, ones, window=window)
    expected = np.mean([1 - m / p for m, p in zip(means, maxima)])
    assert kpi["one_minus_load_factor_raw"] == pytest.approx(expected, rel=1e-12)


def test_every_state_feeds_the_peaks_and_the_plan_uses_them():
    peaks = RunningPeaks(first_step=9, window=730)
    planner = Planner(
        FhcProblem(B, H, 1, 0.5, peak_weight=1.0), ReplanSchedule(10, 2), 0, peaks=peaks
    )
    planner.on_forecast(forecast(10, v_f=4))
    planner.on_state(
        PlanningState.from_observation(state(10, net_consumption_kwh=np.array([2.0, 1.0])))
    )
    planner.on_state(
        PlanningState.from_observation(state(11, net_consumption_kwh=np.array([4.0, 1.0])))
    )
    assert peaks.reference(12, 1)[0] == 5.0  # hour 10 (seen at 11, not a re-plan hour) counts
    plan = planner.on_state(PlanningState.from_observation(state(12)))
    assert plan.ok
    with pytest.raises(ValueError, match="peaks"):
        Planner(FhcProblem(B, H, 1, 0.5, peak_weight=1.0), ReplanSchedule(10, 2))


def test_the_settings_build_the_peak_term_over_730_hour_windows():
    planner = make_planner({"peak_weight": 0.5, "start_step": 100}, 3)
    assert planner.problem.peak_weight == 0.5
    assert (planner.peaks.first_step, planner.peaks.window) == (100, 730)
    assert make_planner({}, 3).peaks is None
