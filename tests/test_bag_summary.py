"""What a run's outputs read from its bag (ems_bringup.bag_summary): the right values, and no
more memory than those values take, however large each hour's fan."""

import tracemalloc

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.serialization import serialize_message

from ems_bringup.bag_summary import read_run_bag
from ems_bringup.report import chart_fan, is_fan_origin
from ems_core.contract import FORECAST
from ems_forecaster.forecaster_node import forecast_msg
from ems_forecaster.service import IssuedForecast
from ems_sim.bag import BagRecorder

B, H, N, HOURS = 4, 6, 300, 120  # a fan of 57.6 kB an hour; its point is 192 bytes


def _fan(k):
    rng = np.random.default_rng(k)
    point = rng.normal(2.0, 1.0, (B, H))
    fan = point + 0.3 * rng.standard_normal((N, B, H))
    return IssuedForecast(k, k + 1, point, fan, np.full(N, 1 / N), "test")


def test_the_summary_keeps_every_point_and_the_fan_charts_fans_not_the_messages(tmp_path):
    bag = BagRecorder(tmp_path / "bag", topics=[FORECAST.name])
    for k in range(1, HOURS + 1):
        bag.write(FORECAST.name, k, serialize_message(forecast_msg(_fan(k), list("abcd"), Time())))
    bag.close()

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
    # message (120 x 57.6 kB = 6.9 MB when each point was a view of its message's bytes).
    needed = HOURS * B * H * 8 + len(fans) * N * H * 8
    assert held < needed + 1_000_000, (held, needed)
    assert summary["counts"][FORECAST.name] == HOURS
