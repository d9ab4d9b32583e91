"""The blend of the global and a site model: its weight, its limits, and serving it online."""

import copy

import numpy as np
import pytest

from ems_forecaster.blend import HALF_DAYS, BlendedModel, blend_weight, history_days
from ems_forecaster.model import NetLoadForecaster
from ems_forecaster.online import OnlineForecaster
from ems_forecaster.service import ForecastService
from ems_sim.dataset import EXOGENOUS_COLUMNS, load_phase

N_LEADS = 4
TINY = dict(n_estimators=5, num_leaves=15, min_data_in_leaf=20, num_threads=1)
TRAIN_ROWS = 1200  # 50 days
SERVE_ROWS = 400  # served after the site model's history


def _fit(arrays, rows, n_leads=N_LEADS, seed=0):
    load, solar, exogenous = arrays
    return NetLoadForecaster(n_leads, seed=seed, **TINY).fit(
        load[:rows],
        solar[:rows],
        exogenous[:rows],
        EXOGENOUS_COLUMNS,
        progress=False,
        training={"site": "test", "hours": rows},
    )


def _arrays(data):
    return data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous


@pytest.fixture(scope="module")
def site_arrays():
    """Two phase-3 buildings (not the global model's): the site's history, then what is served."""
    return tuple(a.copy() for a in _arrays(load_phase("3", ["11", "12"])))


@pytest.fixture(scope="module")
def served(site_arrays):
    """Rows after the site model's history (a week before them to read, then SERVE_ROWS)."""
    return tuple(a[TRAIN_ROWS - 168 : TRAIN_ROWS + SERVE_ROWS] for a in site_arrays)


@pytest.fixture(scope="module")
def global_model():
    return _fit(_arrays(load_phase("1", ["1", "2"])), TRAIN_ROWS)


@pytest.fixture(scope="module")
def site_model(site_arrays):
    return _fit(site_arrays, TRAIN_ROWS, seed=1)


def _origins(arrays):
    return np.arange(168, arrays[0].shape[0] - N_LEADS + 1, 7)


def _online(model, arrays, origins):
    """Feed every row to an OnlineForecaster; its forecasts at ``origins`` [O, B, L]."""
    load, solar, exogenous = arrays
    online = OnlineForecaster(model)
    out = []
    for step in range(int(origins[-1])):
        online.observe(step, load[step], solar[step], exogenous[step])
        if step + 1 in origins:
            out.append(online.forecast(step + 1, N_LEADS))
    return np.stack(out)


def test_the_weight_grows_with_the_days_of_history():
    assert blend_weight(0) == 0.0
    assert blend_weight(HALF_DAYS) == 0.5
    assert blend_weight(3 * HALF_DAYS) == 0.75
    assert blend_weight(7, half_days=0) == 1.0 and blend_weight(0, half_days=0) == 0.0
    days = [0, 7, 30, 90, 365]
    assert np.all(np.diff([blend_weight(d) for d in days]) > 0)
    with pytest.raises(ValueError, match="site_days"):
        blend_weight(-1)


def test_the_days_are_read_from_the_training_record(global_model, site_model):
    assert history_days(site_model) == TRAIN_ROWS / 24
    blended = BlendedModel(global_model, site_model)
    assert blended.site_days == 50 and blended.weight == pytest.approx(50 / (50 + HALF_DAYS))
    assert blended.training["site"]["hours"] == TRAIN_ROWS
    unrecorded = copy.copy(site_model)
    unrecorded.training = {}
    with pytest.raises(ValueError, match="site_days"):
        BlendedModel(global_model, unrecorded)
    assert BlendedModel(global_model, unrecorded, site_days=10).site_days == 10


@pytest.mark.parametrize("how", ["no site model", "no history"])
def test_weight_zero_is_the_global_model_exactly(global_model, site_model, served, how):
    blended = (
        BlendedModel(global_model, None, site_days=7)  # too short to train: the global serves
        if how == "no site model"
        else BlendedModel(global_model, site_model, site_days=0)
    )
    assert blended.weight == 0.0
    origins = _origins(served)
    expected = global_model.predict_origins(*served, origins)
    assert np.array_equal(blended.predict_origins(*served, origins), expected)
    assert np.array_equal(
        _online(blended, served, origins), _online(global_model, served, origins)
    )


def test_weight_one_is_the_site_model_exactly(global_model, site_model, served):
    blended = BlendedModel(global_model, site_model, half_days=0)
    assert blended.weight == 1.0
    origins = _origins(served)
    assert np.array_equal(
        blended.predict_origins(*served, origins), site_model.predict_origins(*served, origins)
    )
    assert np.array_equal(_online(blended, served, origins), _online(site_model, served, origins))


def test_in_between_it_is_the_convex_combination_lead_by_lead(global_model, site_model, served):
    blended = BlendedModel(global_model, site_model, site_days=20, half_days=30)
    w = 0.4
    assert blended.weight == pytest.approx(w)
    origins = _origins(served)
    site = site_model.predict_origins(*served, origins, adapt=False)
    glob = global_model.predict_origins(*served, origins, adapt=False)
    assert not np.allclose(site, glob)  # the two models differ, so the mix is tested
    mix = blended.predict_origins(*served, origins, adapt=False)
    np.testing.assert_allclose(mix, w * site + (1 - w) * glob, rtol=0, atol=1e-12)
    assert np.all(mix <= np.maximum(site, glob) + 1e-12)
    assert np.all(mix >= np.minimum(site, glob) - 1e-12)


def test_it_serves_online_as_the_vectorised_path(global_model, site_model, served):
    """Inside OnlineForecaster (its corrections learned on the blend) and a ForecastService."""
    blended = BlendedModel(global_model, site_model)
    origins = _origins(served)
    online = _online(blended, served, origins)
    np.testing.assert_allclose(
        online, blended.predict_origins(*served, origins), rtol=0, atol=1e-12
    )
    # the corrections act: the online forecast is not the plain blend
    assert not np.allclose(online, blended.predict_origins(*served, origins, adapt=False))
    load, solar, exogenous = served
    service = ForecastService(OnlineForecaster(blended), 1, N_LEADS, 1, "blend/point")
    issued = [
        service.on_observation(step, load[step - 1], solar[step - 1], exogenous[step - 1])
        for step in range(1, 197)
    ]
    assert all(f.point.shape == (2, N_LEADS) and np.isfinite(f.point).all() for f in issued)
    assert np.allclose(issued[-1].point, online[np.flatnonzero(origins == 196)[0]], atol=1e-12)


def test_the_model_with_more_leads_is_cut(global_model, site_arrays, served):
    longer = _fit(site_arrays, TRAIN_ROWS, n_leads=N_LEADS + 2, seed=1)
    blended = BlendedModel(global_model, longer)
    assert blended.n_leads == N_LEADS
    origins = _origins(served)
    cut = longer.predict_origins(*served, origins, N_LEADS, adapt=False)
    glob = global_model.predict_origins(*served, origins, adapt=False)
    w = blended.weight
    np.testing.assert_allclose(
        blended.predict_origins(*served, origins, adapt=False),
        w * cut + (1 - w) * glob,
        rtol=0,
        atol=1e-12,
    )


def test_models_of_another_step_or_columns_are_refused(global_model, site_model):
    other_step = NetLoadForecaster(N_LEADS, steps_per_hour=2)
    with pytest.raises(ValueError, match="steps per hour"):
        BlendedModel(global_model, other_step, site_days=10)
    other_columns = copy.copy(site_model)
    other_columns.exogenous_names = tuple(reversed(site_model.exogenous_names))
    with pytest.raises(ValueError, match="exogenous"):
        BlendedModel(global_model, other_columns)
    with pytest.raises(ValueError, match="steps_per_hour"):
        OnlineForecaster(BlendedModel(global_model, site_model), steps_per_hour=4)
