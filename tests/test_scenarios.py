"""Scenario generators: seeded and reproducible, the study's noise model,
our residual trajectories."""

import numpy as np
import pytest

from ems_forecaster import scenarios, store
from ems_forecaster.factory import make_forecast_service
from ems_forecaster.features import LEVEL_FEATURE, WINDOW
from ems_forecaster.model import NetLoadForecaster
from ems_forecaster.online import OnlineForecaster
from ems_forecaster.scenarios import (
    GaussianProportional,
    PerfectScenarios,
    ResidualLibrary,
    ResidualTrajectories,
    fit_residual_library,
    load_or_fit_library,
    make_generator,
    model_digest,
    residual_library_path,
)
from ems_forecaster.service import ForecastService
from ems_forecaster.training import train_from_phase
from ems_sim.dataset import EXOGENOUS_COLUMNS, load_phase

SMALL = dict(n_estimators=10, num_leaves=7, min_data_in_leaf=50, num_threads=1)


def test_gaussian_proportional_is_the_study_noise_model():
    sigma = GaussianProportional.sigma(24)
    np.testing.assert_allclose(sigma[:4], 1.05 * np.array([0.35, 0.38, 0.40, 0.40]))
    assert np.all(sigma[3:] == sigma[3]) and sigma.shape == (24,)
    point = np.array([[2.0, -1.0, 0.0, 4.0]])
    scen = GaussianProportional(20000, seed=3).draw(5, point)
    assert scen.shape == (20000, 1, 4)
    np.testing.assert_allclose(scen.mean(axis=0)[0], point[0], atol=0.02)
    np.testing.assert_allclose(scen.std(axis=0)[0], sigma[:4] * np.abs(point[0]), rtol=0.02)
    assert np.all(scen[:, 0, 2] == 0.0)  # noise proportional to |y_hat|: none on a zero forecast


def test_draws_depend_on_seed_and_origin_only():
    point = np.random.default_rng(0).normal(size=(3, 6))
    lib = _synthetic_library()
    for gen in (GaussianProportional(7, seed=1), ResidualTrajectories(lib, 7, seed=1)):
        other = (
            type(gen)(7, seed=2)
            if isinstance(gen, GaussianProportional)
            else ResidualTrajectories(lib, 7, 2)
        )
        a = gen.draw(30, point, np.ones(3))
        gen.draw(31, point, np.ones(3))  # an intermediate draw must not shift the next one
        np.testing.assert_array_equal(gen.draw(30, point, np.ones(3)), a)
        assert not np.array_equal(gen.draw(31, point, np.ones(3)), a)
        assert not np.array_equal(other.draw(30, point, np.ones(3)), a)


def test_perfect_scenarios_are_copies():
    point = np.arange(6.0).reshape(2, 3)
    scen = PerfectScenarios(4).draw(0, point)
    assert scen.shape == (4, 2, 3) and np.all(scen == point)


def test_spread_scales_each_scenarios_deviation_from_the_point():
    point = np.random.default_rng(4).normal(2.0, 1.0, size=(3, 5))
    level = np.full(3, 0.7)
    lib = _synthetic_library(leads=5)
    for name, kw in (("gaussian_proportional", {}), ("residual_trajectories", {"library": lib})):
        plain = make_generator(name, 9, seed=2, **kw)
        assert make_generator(name, 9, seed=2, spread=1.0, **kw).__class__ is plain.__class__
        drawn = plain.draw(40, point, level)
        for spread in (0.0, 0.5, 1.7):
            wide = make_generator(name, 9, seed=2, spread=spread, **kw)
            assert (wide.name, wide.n_scenarios) == (name, 9)
            fan = wide.draw(40, point, level)
            assert fan.shape == drawn.shape
            np.testing.assert_allclose(fan - point, spread * (drawn - point), atol=1e-12)
        # by hand: one scenario of one building and lead
        i, b, k = 3, 1, 2
        expected = point[b, k] + 1.7 * (drawn[i, b, k] - point[b, k])
        assert make_generator(name, 9, 2, spread=1.7, **kw).draw(40, point, level)[
            i, b, k
        ] == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("spread", [-0.1, float("nan"), float("inf")])
def test_a_bad_spread_is_refused_by_name(spread):
    with pytest.raises(ValueError, match="scenario_spread"):
        make_generator("gaussian_proportional", 3, spread=spread)


def _synthetic_library(days=30, donors=3, leads=6):
    """Each trajectory is constant across leads,
    equal to 100 * hour-of-day + donor + day / 1000."""
    origins = np.arange(200, 200 + 24 * days)
    base = (100.0 * (origins % 24))[:, None] + np.arange(donors)[None, :]
    base = base + (np.arange(origins.size) // 24 / 1000.0)[:, None]
    return ResidualLibrary(origins, np.repeat(base[:, :, None], leads, axis=2))


def test_residual_trajectories_keep_hour_of_day_level_and_lead_correlation():
    lib = _synthetic_library()
    point = np.zeros((4, 5))
    level = np.array([1.0, 2.0, 0.5, 3.0])
    scen = ResidualTrajectories(lib, 20, seed=0).draw(24 * 100 + 7, point, level)  # hour of day 7
    assert scen.shape == (20, 4, 5)
    errors = scen / level[None, :, None]
    assert np.all(np.floor(errors / 100.0) == 7)  # only trajectories of origins at hour 7
    np.testing.assert_allclose(errors, errors[..., :1].repeat(5, axis=2))  # whole trajectories
    days = np.round((errors[:, :, 0] % 1) * 1000)
    assert np.all(days == days[:, :1])  # one day per scenario, shared by all buildings
    assert len(np.unique(days[:, 0])) == 20  # distinct days while the library has enough


def test_residual_trajectories_never_use_trajectories_overlapping_the_targets():
    lib = _synthetic_library(days=30, leads=6)  # origins 200 .. 919
    origin = 205 + 24 * 10  # the hour of day of rows 205 + 24 d: day d = 10 of the library
    rows = lib.candidates(origin, 6)
    assert np.all(lib.origins[rows] % 24 == origin % 24)
    assert np.all(np.abs(lib.origins[rows] - origin) >= 6)
    assert (
        lib.candidates(origin, 30).size == rows.size - 2
    )  # the days before and after drop out too
    scen = ResidualTrajectories(lib, 200, seed=0).draw(origin, np.zeros((2, 6)), np.ones(2))
    days = np.round((scen[:, 0, 0] % 1) * 1000)
    assert (
        10 not in days and len(np.unique(days)) == 29
    )  # never the origin's own day, all others used


def test_residual_trajectories_reject_bad_input():
    gen = ResidualTrajectories(_synthetic_library(leads=6), 5)
    with pytest.raises(ValueError, match="level"):
        gen.draw(0, np.zeros((2, 4)), None)
    with pytest.raises(ValueError, match="n_leads"):
        gen.draw(0, np.zeros((2, 7)), np.ones(2))
    with pytest.raises(ValueError, match="point: non-finite"):
        gen.draw(0, np.full((2, 4), np.nan), np.ones(2))
    with pytest.raises(ValueError, match="generator: unknown"):
        make_generator("bootstrap", 5)
    with pytest.raises(ValueError, match="residual library"):
        make_generator("residual_trajectories", 5)
    with pytest.raises(ValueError, match="residuals: non-finite"):
        ResidualLibrary(np.arange(2), np.full((2, 1, 3), np.nan))
    with pytest.raises(ValueError, match="no trajectory for hour"):
        ResidualTrajectories(ResidualLibrary(np.array([5]), np.zeros((1, 1, 3))), 2).draw(
            5, np.zeros((1, 3)), np.ones(1)
        )


@pytest.fixture(scope="module")
def two_lead_library():
    return fit_residual_library(
        NetLoadForecaster(2, seed=0, **SMALL), phase="1", progress=False, workers=2
    )


def test_library_is_cross_fitted_one_building_out(tmp_path, two_lead_library):
    """Building k's trajectories come from a model trained on the other
    in-sample buildings only."""
    lib = two_lead_library
    data = load_phase("1")
    assert lib.residuals.shape == (data.n_steps - 168 - 1, 5, 2)
    others = [b for b in data.building_ids if b != "Building_3"]
    fold = train_from_phase("1", others, n_leads=2, seed=0, progress=False, **SMALL)
    k = data.building_ids.index("Building_3")
    forecast = fold.predict_origins(
        data.non_shiftable_load_kwh[:, [k]],
        data.solar_generation_kwh[:, [k]],
        data.exogenous,
        lib.origins,
        2,
    )[:, 0]
    net = data.uncontrollable_net_load_kwh[:, k]
    actual = net[lib.origins[:, None] + np.arange(2)]
    load = data.non_shiftable_load_kwh[:, k]
    level = np.maximum([load[o - 168 : o].mean() for o in lib.origins], 0.05)
    np.testing.assert_allclose(
        lib.residuals[:, k], (actual - forecast) / level[:, None], rtol=1e-9, atol=1e-9
    )
    path = tmp_path / "lib.npz"
    lib.source = "abc"
    lib.save(path)
    back = ResidualLibrary.load(path)
    np.testing.assert_array_equal(back.residuals, lib.residuals)
    assert back.source == "abc"


def test_a_shorter_library_is_cut_from_stored_folds_and_equals_a_fresh_fit(
    tmp_path, two_lead_library
):
    folds = tmp_path / "folds"
    # trained one by one; the fixture's folds were trained in worker processes
    three = fit_residual_library(
        NetLoadForecaster(3, seed=0, **SMALL), phase="1", progress=False, folds=folds, workers=1
    )
    stored = sorted(folds.iterdir())
    assert [p.name for p in stored] == [f"without_Building_{k}.model.zip" for k in range(1, 6)]
    stamps = [p.stat().st_mtime_ns for p in stored]
    cut = fit_residual_library(
        NetLoadForecaster(2, seed=0, **SMALL), phase="1", progress=False, folds=folds
    )
    assert [p.stat().st_mtime_ns for p in stored] == stamps  # nothing trained again
    np.testing.assert_array_equal(cut.origins, two_lead_library.origins)
    # bit for bit: cut or not, in processes or not
    np.testing.assert_array_equal(cut.residuals, two_lead_library.residuals)
    assert three.residuals.shape[2] == 3
    without_1 = {"phase": "1", "buildings": [f"Building_{k}" for k in range(2, 6)], "hours": 8760}
    recipe = store.recipe(NetLoadForecaster(2, seed=0, **SMALL))
    assert store.find(stored[0], 2, recipe, without_1).n_leads == 2  # cut from the 3-lead fold
    assert store.find(stored[0], 2, {**recipe, "seed": 1}, without_1) is None  # other settings
    assert store.find(stored[0], 4, recipe, without_1) is None  # too few leads
    other_data = {**without_1, "buildings": ["Building_2"]}
    assert store.find(stored[0], 2, recipe, other_data) is None


def test_library_is_refitted_for_a_changed_model(tmp_path, monkeypatch):
    model_file = tmp_path / "m.model.zip"
    model_file.write_bytes(b"model one")
    fits = []
    monkeypatch.setattr(
        scenarios,
        "fit_residual_library",
        lambda model, progress=True, folds=None: fits.append(1) or _synthetic_library(leads=4),
    )
    model = NetLoadForecaster(4)
    first = load_or_fit_library(model, model_file, progress=False)
    assert len(fits) == 1 and first.source.startswith(model_digest(model_file) + "/phase1_")
    load_or_fit_library(model, model_file, progress=False)
    assert len(fits) == 1  # cached
    model_file.write_bytes(b"model two")  # retrained
    second = load_or_fit_library(model, model_file, progress=False)
    assert second.source.startswith(model_digest(model_file)) and len(fits) == 2
    monkeypatch.setattr(scenarios, "FOLD_TREES", 50)  # other fold settings: another library
    third = load_or_fit_library(model, model_file, progress=False)
    assert len(fits) == 3 and third.source != second.source
    assert third.source == scenarios.library_source(model, model_file)


def test_service_issues_equiprobable_scenarios():
    class Constant:
        def observe(self, *args):
            pass

        def forecast(self, origin, n):
            return np.ones((2, n))

    service = ForecastService(
        Constant(),
        v_f=2,
        horizon=3,
        first_step=1,
        method="x",
        generator=GaussianProportional(6, seed=0),
    )
    fc = service.on_observation(1, [1, 1], [0, 0], np.zeros(len(EXOGENOUS_COLUMNS)))
    assert fc.scenarios.shape == (6, 2, 4) and fc.point.shape == (2, 4)
    np.testing.assert_allclose(fc.weights, np.full(6, 1 / 6))
    assert service.on_observation(2, [1, 1], [0, 0], np.zeros(len(EXOGENOUS_COLUMNS))) is None


def test_service_issues_the_fan_at_the_contract_precision_and_the_point_whole():
    """The service rounds a fan once, where it issues it; a point, and a fan that is the point
    repeated, keep every bit."""
    from ems_core.contract import fan_precision

    class Precise:
        def observe(self, *args):
            pass

        def forecast(self, origin, n):
            return np.full((2, n), np.pi)

    def service(generator):
        return ForecastService(Precise(), 1, 3, 1, "x", generator=generator)

    exo = np.zeros(len(EXOGENOUS_COLUMNS))
    fc = service(GaussianProportional(5, seed=0)).on_observation(1, [1, 1], [0, 0], exo)
    drawn = GaussianProportional(5, seed=0).draw(1, np.full((2, 3), np.pi))
    assert np.array_equal(fc.scenarios, fan_precision(drawn))
    assert not np.array_equal(fc.scenarios, drawn)  # it did round
    assert np.all(fc.point == np.pi)
    repeated = service(PerfectScenarios(4)).on_observation(1, [1, 1], [0, 0], exo)
    assert np.all(repeated.scenarios == np.pi)


def _third_forecast(service, data):
    """The forecast a service issues after the data's first three hours."""
    for step in range(1, 4):
        fc = service.on_observation(
            step,
            data.non_shiftable_load_kwh[step - 1],
            data.solar_generation_kwh[step - 1],
            data.exogenous[step - 1],
        )
    return fc


def test_factory_perfect_generator_and_residual_library_beside_the_model(tmp_path):
    params = dict(phase="3", buildings="", start_step=0, v_f=1, horizon=4, seed=0, n_scenarios=3)
    perfect = make_forecast_service({**params, "forecast": "scenarios", "generator": "perfect"})
    data = load_phase("3")
    fc = _third_forecast(perfect, data)
    truth = data.uncontrollable_net_load_kwh[3:7].T
    np.testing.assert_allclose(fc.point, truth)
    assert fc.scenarios.shape == (3, 7, 4) and np.all(fc.scenarios == truth)

    model = train_from_phase("1", n_leads=4, seed=0, progress=False, **SMALL)
    model_file = tmp_path / "m.model.zip"
    store.save(model, model_file)
    beside = _synthetic_library(leads=4)
    beside.source = scenarios.library_source(model, model_file)
    beside.save(residual_library_path(model_file))  # found beside the model

    def third_forecast(**more):  # the residual-trajectories service beside the model
        service = make_forecast_service(
            {
                **params,
                "forecast": "scenarios",
                "generator": "residual_trajectories",
                "model_path": str(model_file),
                **more,
            },
            progress=False,
        )
        return service, _third_forecast(service, data)

    service, fc = third_forecast()
    assert fc.method == "lgbm+linear/residual_trajectories"
    errors = (fc.scenarios - fc.point) / service.level()[None, :, None]
    # origin 3: the library's hour-3 trajectories (round: the fan travels at 13 significant bits)
    assert np.all(np.round(errors / 100.0) == 3)

    # the run's scenario_spread reaches the generator: the same draws, twice as far out
    fc_wide = third_forecast(scenario_spread=2.0)[1]
    np.testing.assert_array_equal(fc_wide.point, fc.point)
    rounding = 3 * 2.0**-13 * np.abs(fc_wide.scenarios).max()  # both fans travel at 13 bits
    np.testing.assert_allclose(
        fc_wide.scenarios - fc.point, 2.0 * (fc.scenarios - fc.point), rtol=0, atol=rounding
    )

    # the level it scales by is the model's own normalising feature, also on a padded cold start
    online = OnlineForecaster(model)
    for step in range(30):
        online.observe(
            step,
            data.non_shiftable_load_kwh[step],
            data.solar_generation_kwh[step],
            data.exogenous[step],
        )
    padded = online.history.padded(WINDOW)
    feature = model._builder.build(padded.load, padded.solar, padded.exogenous, [WINDOW], [1])
    expected = np.maximum(feature[0, 0, :, model._builder.names.index(LEVEL_FEATURE)], 0.05)
    np.testing.assert_allclose(online.level(), expected, rtol=1e-12)


def test_fold_models_have_at_most_fold_trees():
    """A library's folds are the model's recipe with at most FOLD_TREES trees per lead."""
    big = scenarios.fold_settings(NetLoadForecaster(2, n_estimators=600))
    assert big["n_estimators"] == scenarios.FOLD_TREES == 100
    assert {k: v for k, v in big.items() if k != "n_estimators"} == {
        k: v for k, v in NetLoadForecaster(2).settings().items() if k != "n_estimators"
    }
    assert scenarios.fold_settings(NetLoadForecaster(2, **SMALL))["n_estimators"] == 10
