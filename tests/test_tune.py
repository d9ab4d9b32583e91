"""ems tune: the search runs on a validation phase only, picks the lowest score of every step,
stores every trial, resumes, writes a params file, and runs phase 3 once; the online corrections
it tunes are run settings (no new model)."""

import json

import numpy as np
import pytest
import yaml

from conftest import ems
from ems_bringup.config import ConfigError, load_config
from ems_bringup.inproc import run_inproc
from ems_bringup.outputs import kpis_from_timeseries
from ems_bringup.tune import (
    CHALLENGE_WEIGHTS,
    Search,
    challenge_score,
    read_space,
    trial_id,
)
from ems_core import settings
from ems_forecaster import store
from ems_forecaster.factory import corrections_of, make_forecast_service
from ems_forecaster.model import Corrections
from ems_sim.dataset import load_phase

# perfect forecasts: a trial is a short, cheap closed loop whose score the efficiency moves
SHORT = {"forecast": "perfect", "hours": "30", "start_step": "4000"}


def write_space(path, doc):
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_space_file_errors_name_the_key_and_the_file(tmp_path):
    for doc, needle in [
        ({"colour": [1]}, "colour: unknown key"),
        ({"phase": ["1", "2"]}, "phase: .* cannot tune the data"),
        ({"model_efficiency": []}, "model_efficiency: .* non-empty list"),
        ({"model_efficiency": 0.9}, "model_efficiency: .* non-empty list"),
        ([1, 2], "needs a mapping"),
    ]:
        with pytest.raises(ConfigError, match=needle):
            read_space(write_space(tmp_path / "space.yaml", doc))
    with pytest.raises(ConfigError, match="no such file"):
        read_space(tmp_path / "nope.yaml")
    space = read_space(write_space(tmp_path / "space.yaml", {"model_efficiency": [2.0]}))
    with pytest.raises(ConfigError, match="model_efficiency: must be <= 1"):
        Search(space, tmp_path / "out", sets=SHORT)


def test_phase_3_is_refused_and_the_data_is_the_search_s(tmp_path):
    space = {"model_efficiency": [0.9]}
    with pytest.raises(ConfigError, match="3 is the test set"):
        Search(space, tmp_path, sets=SHORT, phase="3")
    with pytest.raises(ConfigError, match="phase: 'all'"):
        Search(space, tmp_path, sets=SHORT, phase="all")
    with pytest.raises(ConfigError, match="phase: set by the search"):
        Search(space, tmp_path, sets={**SHORT, "phase": "3"})
    r = ems(
        "tune",
        str(write_space(tmp_path / "s.yaml", space)),
        "--phase",
        "3",
        "--out",
        str(tmp_path / "o"),
        check=False,
    )
    assert r.returncode == 2 and "test set" in r.stderr and "Traceback" not in r.stderr


def test_a_site_is_refused_and_the_space_is_not_changed(tmp_path):
    from test_site import make_site

    space = {"model_efficiency": [0.9, "0.95"]}
    search = Search(space, tmp_path / "out", sets=SHORT)
    assert space == {"model_efficiency": [0.9, "0.95"]}  # the caller's, as given
    assert search.space == {"model_efficiency": [0.9, 0.95]}  # the search's, coerced
    site = make_site(tmp_path / "site")
    with pytest.raises(ConfigError, match="site: .* no validation phases"):
        Search(space, tmp_path / "out2", sets={"site": str(site), "hours": 30})


def test_challenge_weighting_by_hand():
    assert CHALLENGE_WEIGHTS == {"1": 0.2, "2": 0.3, "3": 0.5}
    assert challenge_score({"1": 0.8, "2": 0.9, "3": 1.0}) == pytest.approx(
        0.2 * 0.8 + 0.3 * 0.9 + 0.5 * 1.0
    )


@pytest.mark.slow
def test_search_picks_each_step_s_lowest_score_stores_resumes_and_runs_phase_3_once(tmp_path):
    space_file = write_space(
        tmp_path / "space.yaml", {"model_efficiency": [0.8, 0.9110434, 1.0], "horizon": [12, 24]}
    )
    out = tmp_path / "search"
    start = {**SHORT, "model_efficiency": "1.0"}  # not the best: the search has to move
    search = Search(read_space(space_file), out, sets=start, phase="2", passes=2)
    chosen = search.run(workers=2, progress=False)

    # every stored trial is the in-process loop of its config on phase 2, number for number
    trials = json.loads((out / "search.json").read_text())
    table = search.trials()
    assert trials["trials"] == len(table) and trials["phase"] == "2"
    scores = {}
    for _, row in table.iterrows():
        values = {"model_efficiency": row["model_efficiency"], "horizon": int(row["horizon"])}
        cfg = load_config(None, {**start, **values, "phase": "2"})
        score = kpis_from_timeseries(run_inproc(cfg, progress=False)["timeseries"])["score"]
        assert row["study_score"] == pytest.approx(score, abs=1e-12)
        scores[(values["model_efficiency"], values["horizon"])] = score
    # coordinate descent by hand from the start (1.0, 24), ties to the incumbent
    point = (1.0, 24)
    for _ in range(2):
        moved = False
        for axis, values in ((0, [0.8, 0.9110434, 1.0]), (1, [12, 24])):
            best = point
            for value in values:
                cand = tuple(value if i == axis else point[i] for i in range(2))
                if scores[cand] < scores[best] - 1e-12:
                    best = cand
            moved, point = moved or best != point, best
        if not moved:
            break
    assert (chosen["model_efficiency"], chosen["horizon"]) == point != (1.0, 24)
    assert trials["start_score"] == scores[(1.0, 24)] > trials["score"]
    assert trials["score"] == scores[point] and trials["chosen_id"] == trial_id(chosen)

    # the params file is the config with the chosen values, and says where they came from
    text = (out / "params.yaml").read_text()
    assert text.startswith("# chosen by `ems tune` on phase 2")
    params = load_config(out / "params.yaml")
    assert params["model_efficiency"] == chosen["model_efficiency"]
    assert params["horizon"] == chosen["horizon"] and params["phase"] == "3"
    assert (out / "trials.csv").read_text().count("\n") == len(table) + 1
    assert (out / "search.png").stat().st_size > 10_000
    md = (out / "search.md").read_text().splitlines()
    assert len(md) == len(table) + 2 and sum("**" in line for line in md) == 1

    # run again: nothing is rerun
    kept = {p: p.stat().st_mtime_ns for p in (out / "trials").glob("*.json")}
    again = Search(read_space(space_file), out, sets=start, phase="2", passes=2)
    assert again.run(workers=1, progress=False) == chosen
    assert {p: p.stat().st_mtime_ns for p in (out / "trials").glob("*.json")} == kept

    # phase 3 once: a second call reads the stored run
    final = again.final(chosen, ["1", "3"], workers=2, progress=False)
    cfg3 = load_config(None, {**start, **chosen, "phase": "3"})
    s3 = kpis_from_timeseries(run_inproc(cfg3, progress=False)["timeseries"])["score"]
    assert final["scores"]["3"] == pytest.approx(s3, abs=1e-12)
    assert final["scores"]["2"] == trials["score"]
    assert final["challenge_score"] == pytest.approx(challenge_score(final["scores"]))
    mtime = (out / "final" / "phase_3.json").stat().st_mtime_ns
    assert (
        again.final(chosen, ["3"], workers=1, progress=False)["scores"]["3"]
        == final["scores"]["3"]
    )
    assert (out / "final" / "phase_3.json").stat().st_mtime_ns == mtime
    assert set(json.loads((out / "final.json").read_text())["scores"]) == {"1", "2", "3"}


# ---------------------------------------------------------------- the corrections are run keys
def test_a_run_s_corrections_are_its_keys_and_checked():
    spec = settings.SPECS
    run_default = Corrections(
        spec["residual_rate"].default,
        spec["recent_lags"].default,
        spec["recent_forget"].default,
        spec["recent_ridge_kwh2"].default,
    )
    assert corrections_of({}) == run_default
    assert corrections_of({"residual_rate": "0", "recent_lags": 1}) == Corrections(
        0.0, 1, run_default.forget, run_default.ridge
    )
    for bad in ({"residual_rate": 1.5}, {"recent_forget": 0.0}, {"recent_lags": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            corrections_of(bad)
    assert set(settings.CORRECTION_KEYS) <= set(settings.SPECS)
    # the run's defaults were chosen on phase 2; a model file still records its own
    assert run_default == Corrections(0.01, 3, 0.999, 10.0) != Corrections()


def _forecasts(params, steps):
    data = load_phase("2")
    service = make_forecast_service(params, progress=False)
    out = []
    for step in range(1, steps):
        fc = service.on_observation(
            step,
            data.non_shiftable_load_kwh[step],
            data.solar_generation_kwh[step],
            data.exogenous[step],
        )
        if fc is not None:
            out.append(fc.point)
    return np.array(out)


def test_a_run_s_corrections_change_the_forecast_not_the_model(small_model):
    params = {"forecast": "point", "v_f": 1, "horizon": 24, "model_path": str(small_model)}
    model = store.load(small_model, 24)
    assert model.corrections == Corrections()
    same = model.with_corrections(Corrections())
    off = model.with_corrections(Corrections(rate=0.0, lags=0))
    assert off.boosters is model.boosters and model.corrections == Corrections()
    data = load_phase("2")
    args = (
        data.non_shiftable_load_kwh[:600],
        data.solar_generation_kwh[:600],
        data.exogenous[:600],
        np.arange(400, 420),
    )
    base = model.predict_origins(*args)
    assert np.array_equal(same.predict_origins(*args), base)
    assert not np.allclose(off.predict_origins(*args), base)
    assert np.array_equal(off.predict_origins(*args), model.predict_origins(*args, adapt=False))
    # the service applies the run's keys
    a = _forecasts(params, 400)
    b = _forecasts({**params, "residual_rate": 0.0, "recent_lags": 0}, 400)
    keys = settings.CORRECTION_KEYS
    c = _forecasts({**params, **dict(zip(keys, (0.01, 3, 0.999, 10.0)))}, 400)
    d = _forecasts({**params, **dict(zip(keys, (0.02, 3, 0.999, 100.0)))}, 400)
    assert np.array_equal(a, c) and a.shape == b.shape and not np.allclose(a, b)
    assert not np.allclose(a, d)  # the model's own corrections forecast otherwise
