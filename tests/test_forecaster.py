"""Forecaster core: causality, online == vectorised, persistence, determinism,
history validation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ems_forecaster import store
from ems_forecaster.features import WINDOW, FeatureBuilder
from ems_forecaster.history import History
from ems_forecaster.model import NetLoadForecaster
from ems_forecaster.online import OnlineForecaster, PerfectForecaster
from ems_forecaster.training import evaluate, train_from_phase
from ems_sim.dataset import EXOGENOUS_COLUMNS, load_phase

N_LEADS = 3
SMALL = dict(n_estimators=20, num_leaves=15, min_data_in_leaf=20, num_threads=1)
TRAIN_ROWS = 1200
TEST_ROWS = 500


def _fit(data, seed=0):
    return NetLoadForecaster(N_LEADS, seed=seed, **SMALL).fit(
        data.non_shiftable_load_kwh[:TRAIN_ROWS],
        data.solar_generation_kwh[:TRAIN_ROWS],
        data.exogenous[:TRAIN_ROWS],
        EXOGENOUS_COLUMNS,
        progress=False,
    )


@pytest.fixture(scope="module")
def model():
    return _fit(load_phase("1", ["1", "2"]))


@pytest.fixture(scope="module")
def test_data():
    """Out-of-sample arrays (load, solar, exogenous) of three phase-3 buildings."""
    data = load_phase("3", ["11", "12", "15"])
    return (
        data.non_shiftable_load_kwh[:TEST_ROWS].copy(),
        data.solar_generation_kwh[:TEST_ROWS].copy(),
        data.exogenous[:TEST_ROWS].copy(),
    )


def _variant(model, **attributes):
    import copy

    variant = copy.copy(model)
    for name, value in attributes.items():
        setattr(variant, name, value)
    return variant


def _run_online(model, arrays, until):
    """Feed rows 0 .. until-1 to an OnlineForecaster, return it."""
    load, solar, exogenous = arrays
    online = OnlineForecaster(model)
    for step in range(until):
        online.observe(step, load[step], solar[step], exogenous[step])
    return online


# ------------------------------------------------------------------ causality
@settings(max_examples=25, deadline=None)
@given(
    origin=st.integers(WINDOW, TEST_ROWS - 1),
    field=st.sampled_from(["load", "solar", "weather", "calendar"]),
    delay=st.integers(0, 30),
    seed=st.integers(0, 2**16),
)
def test_data_at_or_after_origin_never_changes_the_forecast(
    model, test_data, origin, field, delay, seed
):
    rng = np.random.default_rng(seed)
    perturbed = [a.copy() for a in test_data]
    start = min(origin + delay, TEST_ROWS - 1)
    if field == "load":
        perturbed[0][start:] += rng.normal(0, 5, perturbed[0][start:].shape)
    elif field == "solar":
        perturbed[1][start:] = rng.uniform(0, 5, perturbed[1][start:].shape)
    elif field == "weather":  # includes the 6/12/24 h prediction columns
        perturbed[2][start:, :16] += rng.normal(0, 100, perturbed[2][start:, :16].shape)
    else:
        perturbed[2][start:, 16:] = rng.integers(1, 13, perturbed[2][start:, 16:].shape)

    assert model.adapt_step > 0 and model.ar_lags > 0  # both online terms are covered
    vectorised = model.predict_origins(*test_data, [origin])
    assert np.array_equal(model.predict_origins(*perturbed, [origin]), vectorised)
    ar_only = _variant(model, adapt_step=0.0, ar_lags=2)  # the recent-residual term on its own
    assert np.array_equal(
        ar_only.predict_origins(*perturbed, [origin]),
        ar_only.predict_origins(*test_data, [origin]),
    )
    builder = FeatureBuilder(EXOGENOUS_COLUMNS)
    assert np.array_equal(
        builder.build(*perturbed, [origin], [1, 2, 3, 24]),
        builder.build(*test_data, [origin], [1, 2, 3, 24]),
    )
    online = _run_online(model, perturbed, origin).forecast(origin, N_LEADS)
    np.testing.assert_allclose(online, vectorised[0], rtol=0, atol=1e-12)


def test_a_future_offset_is_refused():
    from ems_forecaster.features import _rows

    with pytest.raises(ValueError, match="offsets"):
        _rows(np.array([200]), [0])


# ------------------------------------------------------ online == vectorised
def test_online_features_and_predictions_equal_the_vectorised_ones(model, test_data):
    origins = np.arange(WINDOW, TEST_ROWS, 17)
    vectorised = model.predict_origins(*test_data, origins)  # [O, B, L]
    builder = FeatureBuilder(EXOGENOUS_COLUMNS)
    full_features = builder.build(*test_data, origins, np.arange(1, N_LEADS + 1))
    load, solar, exogenous = test_data
    online = OnlineForecaster(model)
    checked = 0
    for step in range(origins[-1]):
        online.observe(step, load[step], solar[step], exogenous[step])
        if step + 1 in origins:
            i = int(np.flatnonzero(origins == step + 1)[0])
            window = online.history.padded(WINDOW)
            features = builder.build(
                window.load, window.solar, window.exogenous, [WINDOW], np.arange(1, N_LEADS + 1)
            )
            np.testing.assert_allclose(features[:, 0], full_features[:, i], rtol=0, atol=1e-12)
            np.testing.assert_allclose(
                online.forecast(step + 1, N_LEADS), vectorised[i], rtol=0, atol=1e-12
            )
            checked += 1
    assert checked == origins.size


def test_online_adaptation_is_learned_causally_and_deterministically(model, test_data):
    """The residual correction: on by default, it changes forecasts, two runs agree exactly, and
    forecasts at origin k do not depend on rows >= k (the hypothesis test above covers it too)."""
    origins = np.arange(WINDOW, TEST_ROWS, 7)
    plain = model.predict_origins(*test_data, origins, adapt=False)
    adapted = model.predict_origins(*test_data, origins)
    assert model.adapt_step > 0
    np.testing.assert_array_equal(
        adapted[origins <= WINDOW + N_LEADS], plain[origins <= WINDOW + N_LEADS]
    )
    assert np.abs(adapted - plain)[-5:].max() > 0
    origin = 400
    first = _run_online(model, test_data, origin).forecast(origin, N_LEADS)
    perturbed = [a.copy() for a in test_data]
    perturbed[0][origin:] *= 3.0
    perturbed[1][origin:] = 0.0
    again = _run_online(model, perturbed, origin).forecast(origin, N_LEADS)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_allclose(
        first,
        adapted[origins == origin][0]
        if origin in origins
        else model.predict_origins(*test_data, [origin])[0],
        rtol=0,
        atol=1e-12,
    )


@pytest.mark.parametrize("adapt_step, ar_lags", [(0.0, 1), (0.0, 3), (0.02, 2)])
def test_recent_residual_term_is_causal_and_agrees_online_and_vectorised(
    model, test_data, adapt_step, ar_lags
):
    """The correction by recent residuals: it changes forecasts, online == vectorised, and the
    forecast at origin k ignores rows >= k even with the last row perturbed hugely."""
    variant = _variant(model, adapt_step=adapt_step, ar_lags=ar_lags)
    without = _variant(model, adapt_step=adapt_step, ar_lags=0)
    origins = np.arange(WINDOW, 430)
    with_term = variant.predict_origins(*test_data, origins)
    assert np.abs(with_term - without.predict_origins(*test_data, origins))[-20:].max() > 0
    online = OnlineForecaster(variant)
    load, solar, exogenous = test_data
    for step in range(429):
        online.observe(step, load[step], solar[step], exogenous[step])
        if step + 1 >= WINDOW:
            np.testing.assert_allclose(
                online.forecast(step + 1, N_LEADS),
                with_term[step + 1 - WINDOW],
                rtol=0,
                atol=1e-12,
            )
    perturbed = [a.copy() for a in test_data]
    perturbed[0][420:] += 50.0
    np.testing.assert_array_equal(
        variant.predict_origins(*perturbed, [420]), variant.predict_origins(*test_data, [420])
    )


@pytest.mark.parametrize("kind", ["mean", "median"])
def test_both_correction_kinds_agree_online_and_vectorised(model, test_data, kind):
    import copy

    from ems_forecaster.model import ResidualCorrector

    variant = copy.copy(model)
    variant.adapt_kind, variant.adapt_step = kind, 0.1
    online = _run_online(variant, test_data, 420)
    np.testing.assert_allclose(
        online.forecast(420, N_LEADS),
        variant.predict_origins(*test_data, [420])[0],
        rtol=0,
        atol=1e-12,
    )
    with pytest.raises(ValueError, match="kind"):
        ResidualCorrector(2, 3, 0.1, "mode")


def test_forecasts_do_not_depend_on_which_origins_are_requested(model, test_data):
    """The corrector learns from the blend of every hour,
    so skipping forecasts (v_F > 1) changes nothing."""
    load, solar, exogenous = test_data
    every, sparse = OnlineForecaster(model), OnlineForecaster(model)
    for step in range(450):
        every.observe(step, load[step], solar[step], exogenous[step])
        sparse.observe(step, load[step], solar[step], exogenous[step])
        a = every.forecast(step + 1, N_LEADS)
        if step % 5 == 0:
            np.testing.assert_array_equal(sparse.forecast(step + 1, N_LEADS), a)


def test_shorter_requests_are_served_and_longer_refused(model, test_data):
    online = _run_online(model, test_data, 300)
    full = online.forecast(300, N_LEADS)
    np.testing.assert_array_equal(online.forecast(300, 1), full[:, :1])
    with pytest.raises(ValueError, match="n_leads"):
        online.forecast(300, N_LEADS + 1)


def test_forecast_origin_must_follow_the_last_observation(model, test_data):
    online = _run_online(model, test_data, 200)
    with pytest.raises(ValueError, match="origin"):
        online.forecast(201, N_LEADS)
    with pytest.raises(ValueError, match="origin"):
        OnlineForecaster(model).forecast(0, N_LEADS)


def test_a_gap_in_the_hours_starts_afresh_and_a_repeat_is_refused(model, test_data):
    """A gateway restarted on wall-clock time skips hours: the forecaster starts a cold history at
    the next hour (as a fresh forecaster would), instead of refusing every later observation."""
    load, solar, exog = test_data
    gapped, fresh = OnlineForecaster(model), OnlineForecaster(model)
    for k in (10, 11, 12, 20, 21):
        gapped.observe(k, load[k], solar[k], exog[k])
    for k in (20, 21):
        fresh.observe(k, load[k], solar[k], exog[k])
    np.testing.assert_array_equal(gapped.forecast(22, N_LEADS), fresh.forecast(22, N_LEADS))
    with pytest.raises(ValueError, match="consecutive"):
        gapped.observe(21, load[21], solar[21], exog[21])


def test_cold_start_forecasts_from_the_first_observation(model, test_data):
    for hours in (1, 5, 30, WINDOW - 1):
        forecast = _run_online(model, test_data, hours).forecast(hours, N_LEADS)
        assert forecast.shape == (3, N_LEADS) and np.all(np.isfinite(forecast))


# ------------------------------------------------------ persistence, determinism
def test_save_load_round_trip_is_exact(model, test_data, tmp_path):
    store.save(model, tmp_path / "model.model.zip")
    loaded = store.load(tmp_path / "model.model.zip")
    origins = np.arange(WINDOW, TEST_ROWS, 5)
    np.testing.assert_array_equal(
        loaded.predict_origins(*test_data, origins), model.predict_origins(*test_data, origins)
    )
    assert (loaded.adapt_step, loaded.adapt_kind) == (model.adapt_step, model.adapt_kind)
    assert (loaded.ar_lags, loaded.ar_forget) == (model.ar_lags, model.ar_forget)


def test_same_seed_gives_identical_predictions(model, test_data):
    again = _fit(load_phase("1", ["1", "2"]), seed=0)
    origins = np.arange(WINDOW, TEST_ROWS, 5)
    np.testing.assert_array_equal(
        again.predict_origins(*test_data, origins), model.predict_origins(*test_data, origins)
    )


def test_a_model_cut_to_fewer_leads_is_the_model_trained_for_them(model, test_data):
    data = load_phase("1", ["1", "2"])
    two = NetLoadForecaster(2, seed=0, **SMALL).fit(
        data.non_shiftable_load_kwh[:TRAIN_ROWS],
        data.solar_generation_kwh[:TRAIN_ROWS],
        data.exogenous[:TRAIN_ROWS],
        EXOGENOUS_COLUMNS,
        progress=False,
    )
    cut = store.truncated(model, 2)
    assert cut.settings() == two.settings() and model.n_leads == N_LEADS
    origins = np.arange(WINDOW, TEST_ROWS, 7)
    np.testing.assert_array_equal(
        cut.predict_origins(*test_data, origins), two.predict_origins(*test_data, origins)
    )
    online_cut, online_two = _run_online(cut, test_data, 300), _run_online(two, test_data, 300)
    np.testing.assert_array_equal(online_cut.forecast(300, 2), online_two.forecast(300, 2))
    for bad in (0, N_LEADS + 1):
        with pytest.raises(ValueError, match="n_leads"):
            store.truncated(model, bad)


def test_leads_fitted_apart_and_joined_are_the_model_fitted_whole(model):
    """fit_leads (what the residual library's workers run) gives fit's boosters, bit for bit."""
    data = load_phase("1", ["1", "2"])
    rows = (
        data.non_shiftable_load_kwh[:TRAIN_ROWS],
        data.solar_generation_kwh[:TRAIN_ROWS],
        data.exogenous[:TRAIN_ROWS],
        EXOGENOUS_COLUMNS,
    )
    fresh = NetLoadForecaster.from_settings(model.settings())
    parts = [fresh.fit_leads(*rows, [lead])[0] for lead in (3, 1, 2)]  # in any order
    assert fresh.boosters == []  # nothing kept
    joined = NetLoadForecaster.from_parts(
        model.settings(),
        EXOGENOUS_COLUMNS,
        [parts[1][0], parts[2][0], parts[0][0]],
        [parts[1][1], parts[2][1], parts[0][1]],
    )
    for a, b in zip(joined.boosters, model.boosters):
        assert a.model_to_string() == b.model_to_string()
    origins = np.arange(WINDOW, TEST_ROWS, 11)
    args = (data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous, origins)
    np.testing.assert_array_equal(joined.predict_origins(*args), model.predict_origins(*args))


def test_recent_residual_term_equals_its_lead_by_lead_definition():
    """The vectorised update of the recent-residual regression: the per-lead loop, bit for bit."""
    from ems_forecaster.model import RecentResidualTerm

    rng = np.random.default_rng(5)
    b, leads, lags, forget, ridge = 3, 5, 2, 0.99, 2.0
    term = RecentResidualTerm(b, leads, lags, forget, ridge)
    sxx, sxe = np.zeros((b, leads, lags, lags)), np.zeros((b, leads, lags))
    recent, phi, past = np.zeros((b, lags)), np.zeros((b, leads, lags)), {}
    for origin in [*range(10, 30), *range(40, 50)]:  # a gap: pairs missing for a while
        base, net_prev = rng.normal(size=(b, leads)), rng.normal(size=b)
        got = term.step(origin, base, net_prev)
        if origin - 1 in past:
            recent = np.column_stack([net_prev - past[origin - 1][0][:, 0], recent[:, :-1]])
        updated = False
        for h in range(1, leads + 1):
            if origin - h not in past:
                continue
            x, e = past[origin - h][1], net_prev - past[origin - h][0][:, h - 1]
            sxx[:, h - 1] = forget * sxx[:, h - 1] + x[:, :, None] * x[:, None, :]
            sxe[:, h - 1] = forget * sxe[:, h - 1] + x * e[:, None]
            updated = True
        past.pop(origin - leads, None)
        if updated:
            phi = np.linalg.solve(sxx + ridge * np.eye(lags), sxe[..., None])[..., 0]
        past[origin] = (base.copy(), recent.copy())
        np.testing.assert_array_equal(got, np.einsum("bk,blk->bl", recent, phi))
    assert np.any(phi != 0)


def test_train_and_evaluate_on_phases(tmp_path):
    path = tmp_path / "m.model.zip"
    model = train_from_phase("1", ["1"], n_leads=1, seed=0, path=path, progress=False, **SMALL)
    report = evaluate(store.load(path), "3", ["11", "12"])
    assert model.n_leads == 1 and len(report["mae_by_lead"]) == 1
    assert 0 < report["mae"] < 1.0 and report["n_origins"] == 8760 - WINDOW


def test_a_stale_cached_model_is_retrained_and_a_given_one_is_kept(tmp_path, monkeypatch):
    monkeypatch.setenv("EMS_MODEL_DIR", str(tmp_path))
    monkeypatch.setattr(store, "TRAINING_BUILDINGS", ("1",))  # the cache's data: one building
    cached = store.default_path(1, 0)
    stale = train_from_phase("1", ["1"], n_leads=1, seed=0, path=cached, progress=False, **SMALL)
    assert stale.settings() != NetLoadForecaster(1, seed=0).settings()
    kept = store.load_or_train(1, 0, cached, progress=False)  # given explicitly: used as it is
    assert kept.n_estimators == SMALL["n_estimators"]
    fresh = store.load_or_train(1, 0, progress=False)  # the cache: not the defaults, trained again
    assert fresh.settings() == NetLoadForecaster(1, seed=0).settings()
    assert store.load(cached).settings() == fresh.settings()
    stamp = cached.stat().st_mtime_ns
    assert store.load_or_train(1, 0, progress=False).settings() == fresh.settings()
    assert cached.stat().st_mtime_ns == stamp


def test_a_missing_cached_model_is_cut_from_one_with_more_leads(tmp_path, monkeypatch, test_data):
    from ems_forecaster import training

    monkeypatch.setenv("EMS_MODEL_DIR", str(tmp_path))
    monkeypatch.setattr(store, "TRAINING_BUILDINGS", ("1",))  # the cache's data: one building
    train_from_phase(
        "1", ["1"], n_leads=3, seed=0, path=store.default_path(3, 0), progress=False, **SMALL
    )
    larger = train_from_phase(
        "1",
        ["1"],
        n_leads=5,
        seed=0,
        path=store.default_path(5, 0),
        progress=False,
        n_estimators=600,
    )  # the default settings
    monkeypatch.setattr(
        training, "train_from_phase", lambda *a, **k: pytest.fail("trained instead of cut")
    )
    cut = store.load_or_train(2, 0, progress=False)  # leads 3: stale, skipped; 5: current, cut
    assert cut.n_leads == 2 and cut.settings() == NetLoadForecaster(2, seed=0).settings()
    saved = store.load(store.default_path(2, 0))
    origins = np.arange(WINDOW, TEST_ROWS, 9)
    np.testing.assert_array_equal(
        saved.predict_origins(*test_data, origins, adapt=False),
        larger.predict_origins(*test_data, origins, 2, adapt=False),
    )


# ------------------------------------------------------------------- history
def test_history_errors_name_the_field():
    history = History(2, EXOGENOUS_COLUMNS, window=4)
    row = np.ones(len(EXOGENOUS_COLUMNS))
    with pytest.raises(ValueError, match="load_b"):
        history.append(0, [1.0, np.nan], [0.0, 0.0], row)
    with pytest.raises(ValueError, match="solar_b"):
        history.append(0, [1.0, 1.0], [0.0], row)
    with pytest.raises(ValueError, match="exogenous_row"):
        history.append(0, [1.0, 1.0], [0.0, 0.0], np.append(row[:-1], np.inf))
    with pytest.raises(ValueError, match="exogenous_row"):
        history.append(0, [1.0, 1.0], [0.0, 0.0], row[:-1])
    history.append(7, [1.0, 1.0], [0.0, 0.0], row)
    with pytest.raises(ValueError, match="step"):
        history.append(9, [1.0, 1.0], [0.0, 0.0], row)
    assert history.n_rows == 1 and history.last_step == 7


def test_history_is_bounded_and_pads_by_whole_days():
    history = History(1, ["x"], window=30)
    for step in range(40):
        history.append(step, [step], [0.0], [step % 24])
    assert history.n_rows == 30
    np.testing.assert_array_equal(history.arrays().load[:, 0], np.arange(10, 40))

    short = History(1, ["hour"], window=100)
    for step in range(50):
        short.append(step, [step], [0.0], [step % 24])
    padded = short.padded(100)
    np.testing.assert_array_equal(padded.load[-50:, 0], np.arange(50))
    # Hour of day continues backwards through the padding.
    np.testing.assert_array_equal(padded.exogenous[:, 0], np.mod(np.arange(-50, 50), 24))


# ------------------------------------------------------------------- perfect
def test_perfect_forecaster_returns_the_real_future_and_wraps():
    net = load_phase("3").uncontrollable_net_load_kwh
    perfect = PerfectForecaster(net)
    np.testing.assert_array_equal(perfect.forecast(100, 24), net[100:124].T)
    np.testing.assert_array_equal(
        perfect.forecast(8750, 24), np.concatenate([net[8750:], net[:14]]).T
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--trees", "0", "--model"], "--trees: must be >= 1"),
        (["--trees", "5"], "--trees needs --model"),
    ],
)
def test_ems_train_refuses_a_bad_tree_count_before_training(tmp_path, args, message):
    from conftest import ems

    model = tmp_path / "m.model.zip"
    proc = ems(
        "train", *args, *([str(model)] if args[-1] == "--model" else []), check=False, timeout=120
    )
    assert proc.returncode == 2 and message in proc.stderr and not model.exists()
