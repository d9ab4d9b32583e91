"""What is read back from a run's bag: the run's summary for its outputs
(ems_bringup.bag_summary) and the forecasts a replay issues again (ems_forecaster.replay). Each
gives the right values and holds no more memory than it needs, however large each hour's fan."""

import tracemalloc

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from rclpy.serialization import serialize_message

from ems_bringup.bag_summary import read_run_bag
from ems_bringup.report import chart_fan, is_fan_origin
from ems_core.contract import FORECAST
from ems_forecaster.forecaster_node import forecast_msg
from ems_forecaster.replay import RecordedForecasts
from ems_forecaster.service import IssuedForecast
from ems_sim.bag import BagRecorder

B, H, N, HOURS = 4, 6, 600, 120  # a fan of 115 kB an hour; its point is 192 bytes


def _fan(k):
    rng = np.random.default_rng(k)
    point = rng.normal(2.0, 1.0, (B, H))
    fan = point + 0.3 * rng.standard_normal((N, B, H))
    return IssuedForecast(k, k + 1, point, fan, np.full(N, 1 / N), "test")


def _record(path, origins):
    bag = BagRecorder(path, topics=[FORECAST.name])
    for t, (k, variant) in enumerate(origins):
        fc = _fan(k)
        if variant:  # a forecast re-issued for the same origin: other numbers
            fc = IssuedForecast(
                k, k + 1, fc.point + variant, fc.scenarios + variant, fc.weights, "x"
            )
        bag.write(FORECAST.name, t + 1, serialize_message(forecast_msg(fc, list("abcd"), Time())))
    bag.close()


def test_the_summary_keeps_every_point_and_the_fan_charts_fans_not_the_messages(tmp_path):
    _record(tmp_path / "bag", [(k, 0) for k in range(1, HOURS + 1)])

    tracemalloc.start()
    try:
        summary = read_run_bag(tmp_path / "bag", start=0)
        held, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()

    assert sorted(summary["points"]) == list(range(1, HOURS + 1))
    for k in (1, 57, HOURS):
        np.testing.assert_array_equal(summary["points"][k], _fan(k).point)
    fans = [k for k in range(1, HOURS + 1) if is_fan_origin(k, 0)]
    assert sorted(summary["forecasts"]) == fans
    for k in fans:  # the chart's: the district's fan
        district = summary["forecasts"][k]
        assert district.shape == (N, 1, H)
        np.testing.assert_allclose(district, chart_fan(_fan(k).scenarios), rtol=1e-12)
        np.testing.assert_allclose(district[:, 0], _fan(k).scenarios.sum(axis=1), rtol=1e-12)
    # What it returns is its whole cost: the points and the district fans, not every hour's
    # message (120 x 115 kB = 13.8 MB when each point was a view of its message's bytes).
    needed = HOURS * B * H * 8 + len(fans) * N * H * 8
    assert held < needed + 1_000_000, (held, needed)
    assert summary["counts"][FORECAST.name] == HOURS


def test_a_replay_serves_each_origins_last_forecast_in_any_order_holding_one_fan(tmp_path):
    # origins 1..HOURS, with 30 re-issued at once and 5 re-issued much later, 70 missing
    origins = [(k, 0) for k in range(1, HOURS + 1) if k != 70]
    origins.insert(30, (30, 1.0))
    origins.append((5, 2.0))
    _record(tmp_path / "bag", origins)

    tracemalloc.start()
    try:
        replay = RecordedForecasts(tmp_path / "bag")
        peak = 0
        assert (replay.v_f, replay.n_scenarios) == (1, N)
        for k in list(range(1, HOURS + 3)) + [40, 3, 119]:  # on to the end, then back
            fc = replay.on_observation(k)
            if k == 70 or k > HOURS:
                assert fc is None
                continue
            shift = {30: 1.0, 5: 2.0}.get(k, 0.0)  # the last recorded for its origin
            assert (fc.origin_step, fc.next_origin_step) == (k, k + 1)
            np.testing.assert_allclose(fc.point, _fan(k).point + shift, rtol=1e-12)
            np.testing.assert_allclose(fc.scenarios, _fan(k).scenarios + shift, rtol=1e-12)
            assert fc.method == "replay/" + ("x" if shift else "test")
            held, _ = tracemalloc.get_traced_memory()
            peak = max(peak, held)
        # a fan or two and the reader's chunk, not all of them (13.9 MB when it kept every one)
        assert peak < len(origins) * N * B * H * 8 / 3, peak
    finally:
        tracemalloc.stop()


def test_a_replay_of_a_bag_without_forecasts_says_so(tmp_path):
    bag = BagRecorder(tmp_path / "bag", topics=[FORECAST.name])
    bag.close()
    with pytest.raises(ValueError, match="no /ems/forecast messages"):
        RecordedForecasts(tmp_path / "bag")
