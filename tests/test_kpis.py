"""District KPIs against CityLearn 1.8.0's CostFunction,
and the online tracker against the batch."""

import math

import numpy as np
import pytest
from citylearn.cost_function import CostFunction
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ems_metrics.kpis import KPI_NAMES, KpiTracker, district_kpis

RTOL = 1e-12
# CityLearn 1.8.0's load_factor sets a column by a partial MultiIndex key,
# which pandas 3 deprecates.
pytestmark = pytest.mark.filterwarnings(
    "ignore:Setting a new column on a DataFrame with a MultiIndex"
)


def random_run(t, b, seed):
    """Net load around zero (a net-zero community), the battery run a perturbation of it."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0.5, 1.5, size=(t, b))
    net = base + rng.uniform(-2.0, 2.0, size=(t, b))
    price = rng.uniform(0.2, 0.6, size=t)
    carbon = rng.uniform(0.05, 0.5, size=t)
    return net, base, price, carbon


def citylearn_raw(net, price, carbon):
    """The raw KPIs as CityLearn computes them: the last element of each rolling series."""
    district = net.sum(axis=1)
    return {
        "cost": CostFunction.cost(price * district)[-1],
        "carbon": CostFunction.carbon_emissions((carbon[:, None] * net).clip(min=0).sum(axis=1))[
            -1
        ],
        "ramping": CostFunction.ramping(district)[-1],
        "one_minus_load_factor": CostFunction.load_factor(district, window=730)[-1],
    }


@pytest.mark.parametrize(
    "t,b,seed", [(1000, 5, 0), (8760, 7, 1), (730, 3, 2), (1461, 2, 3), (25, 1, 4)]
)
def test_district_kpis_match_citylearn(t, b, seed):
    net, base, price, carbon = random_run(t, b, seed)
    got = district_kpis(net, base, price, carbon)
    run, no_battery = citylearn_raw(net, price, carbon), citylearn_raw(base, price, carbon)
    expected = {name: run[name] / no_battery[name] for name in KPI_NAMES}
    expected["grid"] = (expected["ramping"] + expected["one_minus_load_factor"]) / 2
    expected["score"] = (expected["cost"] + expected["carbon"] + expected["grid"]) / 3
    expected["score_no_switching"] = (expected["cost"] + expected["carbon"]) / 2
    for name in KPI_NAMES:
        expected[f"{name}_raw"], expected[f"{name}_no_battery"] = run[name], no_battery[name]
    assert got.keys() == expected.keys()
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, rel=RTOL), name


def test_cost_clips_district_and_carbon_clips_buildings():
    # Hour 0: building 0 imports 2, building 1 exports 3. Hour 1: both import 1.
    net = np.array([[2.0, -3.0], [1.0, 1.0]])
    got = district_kpis(net, np.ones((2, 2)), price=[0.5, 0.25], carbon=[0.1, 0.2])
    assert got["cost_raw"] == pytest.approx(0.0 + 0.25 * 2)  # district of hour 0 is -1: clipped
    assert got["carbon_raw"] == pytest.approx(0.1 * 2 + 0.2 * 2)  # building 0's import counts
    assert got["ramping_raw"] == pytest.approx(3.0)  # district -1 -> 2


def test_load_factor_partial_last_block_weighs_as_a_full_block():
    # Block 0: 730 hours of 1 with one hour of 2 -> 1 - (731/730)/2; block 1: [1, 3] -> 1 - 2/3.
    district = np.ones(732)
    district[0], district[-1] = 2.0, 3.0
    alternating = 1.0 + np.arange(732) % 2  # any no-battery run with nonzero KPIs
    got = district_kpis(district[:, None], alternating[:, None], np.ones(732), np.ones(732))
    expected = ((1 - (731 / 730) / 2) + (1 - 2 / 3)) / 2
    assert got["one_minus_load_factor_raw"] == pytest.approx(expected, rel=RTOL)


def test_one_hour_has_undefined_ramping_ratio():
    got = district_kpis([[1.0]], [[2.0]], [0.5], [0.1])
    assert got["ramping_raw"] == 0.0 and math.isnan(got["ramping"])
    assert got["cost"] == pytest.approx(0.5)


def test_shape_errors():
    with pytest.raises(ValueError):
        district_kpis(np.ones((3, 2)), np.ones((3, 1)), np.ones(3), np.ones(3))
    with pytest.raises(ValueError):
        district_kpis(np.ones((3, 2)), np.ones((3, 2)), np.ones(4), np.ones(3))


def assert_same_kpis(got, expected):
    assert got.keys() == expected.keys()
    for name, value in expected.items():
        if math.isnan(value):
            assert math.isnan(got[name]), name
        else:
            assert got[name] == pytest.approx(value, rel=1e-9, abs=1e-9), name


def test_tracker_equals_batch_on_every_prefix_across_blocks():
    window = 7  # small blocks: the prefixes cross many block boundaries
    net, base, price, carbon = random_run(40, 3, 5)
    tracker = KpiTracker(window=window)
    for t in range(len(price)):
        tracker.update(net[t], base[t], price[t], carbon[t])
        assert_same_kpis(
            tracker.result(),
            district_kpis(net[: t + 1], base[: t + 1], price[: t + 1], carbon[: t + 1], window),
        )


def test_tracker_equals_batch_on_a_year():
    net, base, price, carbon = random_run(8760, 5, 6)
    tracker = KpiTracker()
    for t in range(len(price)):
        tracker.update(net[t], base[t], price[t], carbon[t])
    assert tracker.hours == 8760
    for name, value in district_kpis(net, base, price, carbon).items():
        assert tracker.result()[name] == pytest.approx(value, rel=RTOL), name


def test_tracker_without_hours_raises():
    with pytest.raises(ValueError):
        KpiTracker().result()


loads = st.floats(-10, 10, allow_nan=False).map(lambda x: round(x, 3))


@settings(max_examples=60, deadline=None)
@given(data=st.data(), t=st.integers(1, 30), b=st.integers(1, 4), window=st.integers(1, 12))
def test_tracker_equals_batch_property(data, t, b, window):
    net = data.draw(arrays(float, (t, b), elements=loads))
    base = data.draw(arrays(float, (t, b), elements=loads))
    price = data.draw(arrays(float, t, elements=st.floats(0, 1)))
    carbon = data.draw(arrays(float, t, elements=st.floats(0, 1)))
    tracker = KpiTracker(window=window)
    for h in range(t):
        tracker.update(net[h], base[h], price[h], carbon[h])
    assert_same_kpis(tracker.result(), district_kpis(net, base, price, carbon, window))
