"""The forecaster at any control step (``steps_per_hour`` rows per hour): features against a naive
reading of their definitions, the 60-min constants, a 15-min series that repeats an hourly one,
causality, the online corrections, the model file and the refusal of a model of another step."""

import json
import math
import zipfile

import numpy as np
import pytest

from ems_forecaster import store
from ems_forecaster.features import (
    FEATURE_NAMES,
    WINDOW,
    FeatureBuilder,
    _same_hour_offset,
    check_steps_per_hour,
    window_rows,
)
from ems_forecaster.history import History
from ems_forecaster.model import NetLoadForecaster, ResidualCorrector, load_level
from ems_forecaster.online import OnlineForecaster
from ems_sim.dataset import EXOGENOUS_COLUMNS, load_phase

COL = {name: i for i, name in enumerate(EXOGENOUS_COLUMNS)}
HOUR = COL["hour"]
IRRADIANCE = ("diffuse_solar_irradiance", "direct_solar_irradiance")
SMALL = dict(n_estimators=5, num_leaves=7, min_data_in_leaf=20, num_threads=1)
HOURS = 300  # hourly rows of phase 1 the 15-min series repeat


@pytest.fixture(scope="module")
def hourly():
    data = load_phase("1", ["1", "2"])
    arrays = data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous
    return tuple(a[:HOURS].copy() for a in arrays)


def _finer(arrays, s):
    """Each hourly row repeated ``s`` times; the calendar hour becomes hour + 1 + minute / 60."""
    load, solar, exogenous = (np.repeat(a, s, axis=0) for a in arrays)
    exogenous[:, HOUR] += np.tile(np.arange(s) / s, len(arrays[0]))
    return load, solar, exogenous


@pytest.fixture(scope="module")
def quarter(hourly):
    return _finer(hourly, 4)


@pytest.fixture(scope="module")
def model4(quarter):
    return NetLoadForecaster(3, seed=0, steps_per_hour=4, **SMALL).fit(
        *quarter, EXOGENOUS_COLUMNS, progress=False
    )


# ------------------------------------------------- the definitions, read naively
def _synthetic(s, rows, n_buildings=2):
    """Rows whose values name them: load (b+1) * row, solar a quarter of it, weather column c
    1000 (c+1) + row, and the calendar of row ``row`` at ``s`` steps per hour."""
    r = np.arange(rows, dtype=float)
    load = r[:, None] * np.arange(1, n_buildings + 1)
    exogenous = 1000.0 * (np.arange(len(EXOGENOUS_COLUMNS)) + 1) + r[:, None]
    per_day = 24 * s
    exogenous[:, HOUR] = np.mod(r, per_day) / s + 1
    exogenous[:, COL["day_type"]] = np.mod(r // per_day, 7) + 1
    exogenous[:, COL["month"]] = np.mod(r // (per_day * 31), 12) + 1
    exogenous[:, COL["daylight_savings_status"]] = 0
    return load, 0.25 * load, exogenous


def _naive(load, solar, exogenous, k, h, s, b):
    """Every feature of building ``b``, lead ``h``, origin ``k``, by its definition (loops)."""
    net, t, per_day, week = load - solar, k + h - 1, 24 * s, WINDOW * s

    def latest(period, back=0):  # newest row <= k-1 at the target's time of day/week
        row = t
        while row > k - 1:
            row -= period
        return row - back * period

    def weather(variable, ahead):  # ``variable`` ``ahead`` steps after row k-1
        if ahead <= 0:
            return exogenous[k - 1 + ahead, COL[variable]]
        for hours in (6, 12, 24):
            if ahead <= hours * s:
                return exogenous[k - 1 + ahead - hours * s, COL[f"{variable}_predicted_{hours}h"]]
        return exogenous[k - 1, COL[f"{variable}_predicted_24h"]]

    def irradiance(ahead):
        return sum(weather(v, ahead) for v in IRRADIANCE)

    past_week = range(k - week, k)
    pv = solar[k - week : k, b].sum() / max(sum(irradiance(r - k + 1) for r in past_week), 1.0)
    hour = (t % per_day) / s + 1
    f = {f"net_lag_{j}": net[k - j * s : k - (j - 1) * s, b].mean() for j in range(1, 25)}
    f.update(
        load_lag_1=load[k - 1, b],
        solar_lag_1=solar[k - 1, b],
        net_mean_24h=net[k - per_day : k, b].mean(),
        net_std_24h=net[k - per_day : k, b].std(),
        net_mean_168h=net[k - week : k, b].mean(),
        load_mean_168h=load[k - week : k, b].mean(),
        pv_per_irradiance_168h=pv,
        net_same_hour_1d=net[latest(per_day), b],
        net_same_hour_2d=net[latest(per_day, 1), b],
        net_same_hour_7d=net[latest(week), b],
        net_same_hour_mean_7d=np.mean([net[latest(per_day, d), b] for d in range(7)]),
        load_same_hour_1d=load[latest(per_day), b],
        load_same_hour_7d=load[latest(week), b],
        solar_same_hour_1d=solar[latest(per_day), b],
        solar_same_hour_max_7d=max(solar[latest(per_day, d), b] for d in range(7)),
        irradiance_target_prev=irradiance(h - s),
        irradiance_target_next=irradiance(h + s),
        expected_solar_target=pv * irradiance(h),
        hour_target=hour,
        hour_target_sin=math.sin(2 * math.pi * hour / 24),
        hour_target_cos=math.cos(2 * math.pi * hour / 24),
        day_type_target=(t // per_day) % 7 + 1,
        month=exogenous[k - 1, COL["month"]],
    )
    variables = ("outdoor_dry_bulb_temperature", "outdoor_relative_humidity", *IRRADIANCE)
    f.update({f"{v}_now": exogenous[k - 1, COL[v]] for v in variables})
    f.update({f"{v}_target": weather(v, h) for v in variables})
    return np.array([f[name] for name in FEATURE_NAMES])


@pytest.mark.parametrize("s", [1, 2, 4])
def test_features_follow_their_definitions_at_every_step(s):
    window = WINDOW * s
    arrays = _synthetic(s, window + 3 * 24 * s)
    origins = [window, window + 7 * s + 1, arrays[0].shape[0]]
    leads = sorted({1, 2, s, s + 1, 6 * s, 6 * s + 1, 24 * s, 24 * s + 1, 30 * s + 3, 49 * s})
    x = FeatureBuilder(EXOGENOUS_COLUMNS, steps_per_hour=s).build(*arrays, origins, leads)
    for i, h in enumerate(leads):
        for j, k in enumerate(origins):
            for b in range(2):
                expected = _naive(*arrays, k, h, s, b)
                np.testing.assert_allclose(x[i, j, b], expected, rtol=1e-12, atol=1e-9)
    hours = x[..., FEATURE_NAMES.index("hour_target")]
    assert set(np.unique(np.mod(hours, 1))) <= set(np.arange(s) / s)  # fractional at s > 1


# ------------------------------------------------------------ the 60-min constants
def test_at_60_min_the_offsets_are_todays_constants():
    builder = FeatureBuilder(EXOGENOUS_COLUMNS)
    assert (builder.window, builder.steps_per_day, window_rows()) == (168, 24, 168)
    assert (
        builder.names == FEATURE_NAMES == FeatureBuilder(EXOGENOUS_COLUMNS, steps_per_hour=4).names
    )
    assert [_same_hour_offset(h) for h in (1, 2, 23, 24, 25, 48, 49)] == [
        -24, -23, -2, -1, -24, -1, -24
    ]  # fmt: skip
    column = {h: COL[f"direct_solar_irradiance_predicted_{h}h"] for h in (6, 12, 24)}
    sources = {a: builder._weather_source("direct_solar_irradiance", a) for a in range(-1, 27)}
    assert sources[0] == (-1, COL["direct_solar_irradiance"])
    assert sources[-1] == (-2, COL["direct_solar_irradiance"])
    assert sources[1] == (-6, column[6]) and sources[6] == (-1, column[6])
    assert sources[7] == (-6, column[12]) and sources[12] == (-1, column[12])
    assert sources[13] == (-12, column[24]) and sources[24] == (-1, column[24])
    assert sources[26] == (-1, column[24])  # beyond every prediction: the newest row's 24 h
    fine = FeatureBuilder(EXOGENOUS_COLUMNS, steps_per_hour=4)
    assert (fine.window, fine.steps_per_day, window_rows(4)) == (672, 96, 672)
    assert [_same_hour_offset(h, 0, 4) for h in (1, 96, 97)] == [-96, -1, -96]
    assert fine._weather_source("direct_solar_irradiance", 24) == (-1, column[6])
    assert fine._weather_source("direct_solar_irradiance", 25) == (-24, column[12])
    assert ResidualCorrector(2, 3, 0.1).values.shape == (24, 2, 3)
    corrector = ResidualCorrector(2, 3, 0.1, steps_per_hour=4)
    corrector.update(1, np.ones((2, 3)))
    assert corrector.values.shape == (96, 2, 3) and corrector.correction(97)[0, 0] == 0.1
    assert "steps_per_hour" not in NetLoadForecaster(3).settings()  # 60-min files: as before
    for bad in (0, 1.5, True, "4"):
        with pytest.raises(ValueError, match="steps_per_hour"):
            check_steps_per_hour(bad)


def test_padding_repeats_whole_days_of_steps():
    history = History(1, ["x"], window=300, steps_per_hour=4)
    for step in range(100):
        history.append(step, [step], [0.0], [0.0])
    padded = history.padded(200).load[:, 0]
    assert padded.shape == (200,) and np.array_equal(padded[-100:], np.arange(100))
    assert np.array_equal(padded[:100], np.mod(np.arange(-100, 0), 96))  # a 96-step day


# ------------------------------------------------ 15 min repeating an hourly series
def test_a_repeated_hourly_series_gives_the_hourly_features(hourly, quarter):
    hourly_builder = FeatureBuilder(EXOGENOUS_COLUMNS)
    fine = FeatureBuilder(EXOGENOUS_COLUMNS, steps_per_hour=4)
    origins = np.array([WINDOW, WINDOW + 13, HOURS - 30, HOURS])
    leads = np.array([1, 2, 6, 7, 12, 13, 24, 25, 30])
    expected = hourly_builder.build(*hourly, origins, leads)
    # The first step of target hour H is lead 4H - 3; its time of day is the hour's.
    got = fine.build(*quarter, 4 * origins, 4 * leads - 3)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(
        load_level(quarter[0], 4 * origins, steps_per_hour=4), load_level(hourly[0], origins)
    )


def test_no_row_at_or_after_the_origin_is_read_at_15_min(quarter):
    builder = FeatureBuilder(EXOGENOUS_COLUMNS, steps_per_hour=4)
    leads = [1, 3, 4, 5, 95, 96, 97, 200]
    for origin in (672, 801, 1003):
        cut = [a[:origin] for a in quarter]
        assert np.array_equal(
            builder.build(*cut, [origin], leads), builder.build(*quarter, [origin], leads)
        )


# ----------------------------------------------------------- a 15-min model
def test_online_equals_vectorised_at_15_min(model4, quarter):
    assert model4.window == 672 and model4.adapts
    origins = np.arange(672, 900, 19)
    vectorised = model4.predict_origins(*quarter, origins)
    online = OnlineForecaster(model4, steps_per_hour=4)
    assert online.history is None
    for step in range(origins[-1]):
        online.observe(step, *(a[step] for a in quarter))
        if step + 1 in origins:
            i = int(np.flatnonzero(origins == step + 1)[0])
            np.testing.assert_allclose(
                online.forecast(step + 1, 3), vectorised[i], rtol=0, atol=1e-12
            )
    assert online.corrector.values.shape[0] == 96 and np.any(online.corrector.values != 0)


def test_a_model_of_another_step_is_refused(model4, quarter):
    with pytest.raises(ValueError, match=r"4 steps per hour \(15-min\).*1 steps per hour \(60"):
        OnlineForecaster(model4)
    with pytest.raises(ValueError, match=r"1 steps per hour \(60-min\).*4 steps per hour \(15"):
        OnlineForecaster(NetLoadForecaster(3), steps_per_hour=4)
    with pytest.raises(ValueError, match=r"steps_per_hour: 1 steps .* advances 0.25 h per row"):
        NetLoadForecaster(2, **SMALL).fit(*quarter, EXOGENOUS_COLUMNS, progress=False)


def test_the_model_file_records_the_step(model4, quarter, tmp_path):
    path = tmp_path / f"m4{store.SUFFIX}"
    store.save(model4, path)
    with zipfile.ZipFile(path) as archive:
        assert json.loads(archive.read(store.MANIFEST))["settings"]["steps_per_hour"] == 4
    loaded = store.load(path, 3, store.recipe(model4), model4.training)
    assert loaded.steps_per_hour == 4 and loaded.settings() == model4.settings()
    origins = np.arange(672, 1000, 41)
    assert np.array_equal(
        loaded.predict_origins(*quarter, origins), model4.predict_origins(*quarter, origins)
    )
    assert store.truncated(loaded, 2).steps_per_hour == 4
    hourly_recipe = store.recipe(NetLoadForecaster(3, seed=0, **SMALL))
    with pytest.raises(store.ModelFileError, match=r"settings\.steps_per_hour: 4, 1 needed"):
        store.load(path, recipe=hourly_recipe)
    assert store.find(path, 3, hourly_recipe, model4.training) is None
    # A 60-min file (no steps_per_hour, as every file before it) reads as 1, written 1 too.
    settings = {k: v for k, v in model4.settings().items() if k != "steps_per_hour"}
    hourly_model = NetLoadForecaster.from_parts(
        settings, model4.exogenous_names, model4.boosters, model4.linear
    )
    old = tmp_path / f"m1{store.SUFFIX}"
    store.save(hourly_model, old)
    with zipfile.ZipFile(old) as archive:
        assert "steps_per_hour" not in json.loads(archive.read(store.MANIFEST))["settings"]
    assert store.load(old).steps_per_hour == 1
