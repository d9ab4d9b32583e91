"""District KPIs at control steps other than 1 hour: load-factor windows (blocks of steps or
labelled windows), ramping per step, the optional export price; the online tracker against the
batch. CityLearn 1.8.0's CostFunction is the reference for the window rule at finer steps."""

import math

import numpy as np
import pandas as pd
import pytest
from citylearn.cost_function import CostFunction
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ems_metrics.kpis import KpiTracker, district_kpis, load_factor_window
from ems_metrics.service import MetricsService

# CityLearn 1.8.0's load_factor sets a column by a partial MultiIndex key (deprecated in pandas 3).
pytestmark = pytest.mark.filterwarnings(
    "ignore:Setting a new column on a DataFrame with a MultiIndex"
)


def random_run(t, b, seed):
    rng = np.random.default_rng(seed)
    base = rng.normal(0.5, 1.5, size=(t, b))
    net = base + rng.uniform(-2.0, 2.0, size=(t, b))
    price = rng.uniform(0.2, 0.6, size=t)
    carbon = rng.uniform(0.05, 0.5, size=t)
    return net, base, price, carbon


def quarter_hours_2022():
    return pd.date_range("2022-01-01", periods=4 * 8760, freq="15min")


def assert_same_kpis(got, expected, rel=1e-9):
    assert got.keys() == expected.keys()
    for name, value in expected.items():
        if math.isnan(value):
            assert math.isnan(got[name]), name
        else:
            assert got[name] == pytest.approx(value, rel=rel, abs=1e-9), name


def test_load_factor_window_is_730_hours_of_steps():
    assert load_factor_window() == 730 and load_factor_window(1.0) == 730
    assert [load_factor_window(h) for h in (0.25, 0.5, 1 / 12, 2.0)] == [2920, 1460, 8760, 365]
    for bad in (0.7, 0.0, -1.0, 1000.0, math.nan):
        with pytest.raises(ValueError, match="step_hours"):
            load_factor_window(bad)


@pytest.mark.parametrize("step_hours", [0.25, 0.5])
def test_finer_steps_match_citylearn_with_the_scaled_window(step_hours):
    # A year of 15- or 30-min steps (the last block partial): CityLearn's rolling KPIs, window
    # 730 / step_hours, are the reference for the raw and the normalised values.
    t = round(8760 / step_hours) + 37
    net, base, price, carbon = random_run(t, 3, round(4 * step_hours))
    window = load_factor_window(step_hours)
    got = district_kpis(net, base, price, carbon, window)
    for name, series in (("raw", net), ("no_battery", base)):
        district = series.sum(axis=1)
        expected = {
            "cost": CostFunction.cost(price * district)[-1],
            "ramping": CostFunction.ramping(district)[-1],
            "one_minus_load_factor": CostFunction.load_factor(district, window=window)[-1],
        }
        for kpi, value in expected.items():
            assert got[f"{kpi}_{name}"] == pytest.approx(value, rel=1e-12), (kpi, name)
    district, no_battery = net.sum(axis=1), base.sum(axis=1)
    assert got["one_minus_load_factor"] == pytest.approx(
        CostFunction.load_factor(district, window=window)[-1]
        / CostFunction.load_factor(no_battery, window=window)[-1],
        rel=1e-12,
    )


def test_four_times_finer_series_of_the_same_hours_give_the_hourly_load_factor():
    # Each hour's energy split evenly into four 15-min steps: same block means and maxima / 4
    net, base, price, carbon = random_run(2000, 2, 3)
    hourly = district_kpis(net, base, price, carbon)
    fine = district_kpis(
        np.repeat(net / 4, 4, axis=0),
        np.repeat(base / 4, 4, axis=0),
        np.repeat(price, 4),
        np.repeat(carbon, 4),
        load_factor_window(0.25),
    )
    for name in ("one_minus_load_factor_raw", "cost_raw", "carbon_raw", "cost", "carbon"):
        assert fine[name] == pytest.approx(hourly[name], rel=1e-12), name


def test_labels_of_blocks_are_the_block_rule_bit_for_bit():
    net, base, price, carbon = random_run(3000, 4, 7)
    for window in (730, 2920, 7):
        labels = np.arange(3000) // window
        by_label = district_kpis(net, base, price, carbon, window_labels=labels)
        assert by_label == district_kpis(net, base, price, carbon, window)


def test_calendar_month_windows_match_citylearn_month_by_month():
    months = quarter_hours_2022().month.to_numpy()
    net, base, price, carbon = random_run(len(months), 3, 8)
    got = district_kpis(net, base, price, carbon, window_labels=months)
    for name, series in (("raw", net), ("no_battery", base)):
        district = series.sum(axis=1)
        per_month = [
            CostFunction.load_factor(district[months == m], window=int(np.sum(months == m)))[-1]
            for m in range(1, 13)
        ]
        assert got[f"one_minus_load_factor_{name}"] == pytest.approx(np.mean(per_month), rel=1e-12)


def test_windows_by_label_by_hand():
    district = np.array([1.0, 3.0, 2.0, 2.0, 1.0, 3.0])
    ones = np.ones(6)
    # a label seen again after another opens a new window: [1, 3], [2, 2], [1, 3]
    got = district_kpis(
        district[:, None], district[:, None], ones, ones, window_labels=[5, 5, 6, 6, 5, 5]
    )
    assert got["one_minus_load_factor_raw"] == pytest.approx((1 / 3 + 0 + 1 / 3) / 3)
    # uneven windows weigh alike: [1, 3, 2] and [2, 1, 3]
    got = district_kpis(
        district[:, None], district[:, None], ones, ones, window_labels=[0, 0, 0, 1, 1, 1.0]
    )
    assert got["one_minus_load_factor_raw"] == pytest.approx(((1 - 2 / 3) + (1 - 2 / 3)) / 2)
    got = district_kpis(
        district[:, None], district[:, None], ones, ones, window_labels=list("aabbbb")
    )
    assert got["one_minus_load_factor_raw"] == pytest.approx(((1 - 2 / 3) + (1 - 2 / 3)) / 2)


def test_ramping_is_per_step():
    # |3 - 1| + |2 - 3| whatever the step: ramping is on the series as given
    got = district_kpis([[1.0], [3.0], [2.0]], [[1.0], [1.0], [2.0]], np.ones(3), np.ones(3))
    assert got["ramping_raw"] == 3.0 and got["ramping"] == 3.0


def test_export_price_cost_by_hand():
    # district: import 2, export 3 (two buildings), import 1, export 1 at a negative export price
    net = np.array([[2.0, 0.0], [-4.0, 1.0], [0.5, 0.5], [-1.0, 0.0]])
    price, export = [0.5, 0.4, 0.2, 0.3], [0.1, 0.05, 0.07, -0.02]
    got = district_kpis(net, net, price, np.ones(4), export_price_per_kwh=export)
    assert got["cost_raw"] == pytest.approx(0.5 * 2 - 0.05 * 3 + 0.2 * 1 + 0.02 * 1, abs=1e-15)
    assert got["cost"] == pytest.approx(1.0)
    flat = district_kpis(net, net, price, np.ones(4), export_price_per_kwh=0.1)  # one value
    assert flat["cost_raw"] == pytest.approx(1.0 - 0.3 + 0.2 - 0.1, abs=1e-15)
    # without it: today's clip of the district at zero
    today = district_kpis(net, net, price, np.ones(4))
    assert today["cost_raw"] == pytest.approx(1.0 + 0.2, abs=1e-15)


def test_without_export_price_the_cost_is_todays_arithmetic():
    net, base, price, carbon = random_run(5000, 4, 9)
    got = district_kpis(net, base, price, carbon, load_factor_window(0.25))
    assert got["cost_raw"] == float(np.maximum(0.0, price * net.sum(axis=1)).sum())
    zero = district_kpis(net, base, price, carbon, export_price_per_kwh=np.zeros(5000))
    assert zero["cost_raw"] == pytest.approx(got["cost_raw"], rel=1e-12)  # prices >= 0


def test_option_errors():
    net, base, price, carbon = random_run(10, 2, 0)
    for kwargs, match in (
        ({"window": 5, "window_labels": np.zeros(10)}, "not both"),
        ({"window_labels": np.zeros(9)}, "window_labels"),
        ({"window_labels": np.full(10, np.nan)}, "window_labels"),
        ({"export_price_per_kwh": np.zeros(9)}, "export_price"),
        ({"window": 0}, "window"),
        ({"window": 2.5}, "window"),
    ):
        with pytest.raises(ValueError, match=match):
            district_kpis(net, base, price, carbon, **kwargs)
    with pytest.raises(ValueError, match="not both"):
        KpiTracker(5, labelled_windows=True)
    with pytest.raises(ValueError, match="window"):
        KpiTracker(0)
    labelled, exporting = KpiTracker(labelled_windows=True), KpiTracker(with_export_price=True)
    for tracker, kwargs in (
        (labelled, {}),
        (labelled, {"window_label": [1, 2]}),
        (labelled, {"window_label": math.nan}),
        (KpiTracker(), {"window_label": 1}),
        (exporting, {}),
        (KpiTracker(), {"export_price_per_kwh": 0.1}),
    ):
        with pytest.raises(ValueError, match="window_label|export_price"):
            tracker.update(net[0], base[0], price[0], carbon[0], **kwargs)
        assert tracker.steps == 0


def _feed(tracker, net, base, price, carbon, labels=None, export=None):
    for t in range(len(price)):
        tracker.update(
            net[t],
            base[t],
            price[t],
            carbon[t],
            None if labels is None else labels[t],
            None if export is None else export[t],
        )
        yield t + 1


def test_tracker_equals_batch_on_every_prefix_with_labels_and_export():
    net, base, price, carbon = random_run(60, 3, 10)
    labels = np.repeat([3, 3, 4, 1, 1, 1, 3, 2], [5, 9, 1, 20, 3, 7, 10, 5])
    export = np.random.default_rng(10).uniform(-0.1, 0.3, 60)
    tracker = KpiTracker(labelled_windows=True, with_export_price=True)
    for n in _feed(tracker, net, base, price, carbon, labels, export):
        batch = district_kpis(
            net[:n],
            base[:n],
            price[:n],
            carbon[:n],
            window_labels=labels[:n],
            export_price_per_kwh=export[:n],
        )
        assert_same_kpis(tracker.result(), batch)


@pytest.mark.parametrize("labelled", [False, True])
def test_tracker_equals_batch_on_a_quarter_hour_year(labelled):
    months = quarter_hours_2022().month.to_numpy()
    net, base, price, carbon = random_run(len(months), 3, 11)
    export = price / 3
    if labelled:
        tracker = KpiTracker(labelled_windows=True, with_export_price=True)
        list(_feed(tracker, net, base, price, carbon, months, export))
        batch = district_kpis(
            net, base, price, carbon, window_labels=months, export_price_per_kwh=export
        )
    else:
        tracker = KpiTracker(load_factor_window(0.25))
        list(_feed(tracker, net, base, price, carbon))
        batch = district_kpis(net, base, price, carbon, load_factor_window(0.25))
    assert tracker.steps == tracker.hours == len(months)
    assert_same_kpis(tracker.result(), batch, rel=1e-11)


loads = st.floats(-10, 10, allow_nan=False).map(lambda x: round(x, 3))


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    t=st.integers(1, 30),
    b=st.integers(1, 4),
    window=st.one_of(st.none(), st.integers(1, 12)),
    exporting=st.booleans(),
)
def test_tracker_equals_batch_property(data, t, b, window, exporting):
    net = data.draw(arrays(float, (t, b), elements=loads))
    base = data.draw(arrays(float, (t, b), elements=loads))
    price = data.draw(arrays(float, t, elements=st.floats(-1, 1)))
    carbon = data.draw(arrays(float, t, elements=st.floats(0, 1)))
    export = data.draw(arrays(float, t, elements=st.floats(-1, 1))) if exporting else None
    labels = None if window else data.draw(arrays(int, t, elements=st.integers(0, 3)))
    tracker = KpiTracker(window, labelled_windows=labels is not None, with_export_price=exporting)
    list(_feed(tracker, net, base, price, carbon, labels, export))
    batch = district_kpis(
        net, base, price, carbon, window, window_labels=labels, export_price_per_kwh=export
    )
    assert_same_kpis(tracker.result(), batch)


def test_metrics_service_passes_the_kpi_options():
    net, base, price, carbon = random_run(50, 2, 12)
    labels, export = np.arange(50) // 12 % 3, price / 2
    svc = MetricsService(4, end_step=50, labelled_windows=True, with_export_price=True)
    for k in range(1, 51):  # the observation of step k carries step k - 1
        args = (k, net[k - 1], base[k - 1], np.zeros(2), price[k - 1], carbon[k - 1])
        if k == 7:
            for bad in ({"window_label": labels[6]}, {"previous_export_price": export[6]}):
                with pytest.raises(ValueError):
                    svc.on_observation(*args, **bad)
            with pytest.raises(ValueError, match="previous_export_price"):
                svc.on_observation(*args, labels[6], math.nan)
            assert svc.kpis.steps == 6 and svc.last_step == 6  # rejections leave no trace
        report = svc.on_observation(*args, labels[k - 1], export[k - 1])
    batch = district_kpis(
        net, base, price, carbon, window_labels=labels, export_price_per_kwh=export
    )
    for name in ("score", "cost_raw", "one_minus_load_factor_raw", "ramping"):
        assert report[name] == pytest.approx(batch[name], rel=1e-12), name
    hourly = MetricsService(4, load_factor_window=5)
    hourly.on_observation(1, net[0], base[0], np.zeros(2), price[0], carbon[0])
    assert hourly.kpis._run.window == 5
