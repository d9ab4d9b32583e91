"""A 15-minute site end to end (issue: any control step), in process and as a ROS 2 graph.

The site: four buildings of CityLearn's 2020 climate-zone-1 dataset (not the 2022 challenge's),
16 days at a 15-minute step (``ems site import-citylearn --step-minutes 15``). The references:
energy conservation per step, CityLearn's own Battery fed the step's rating and standby loss
(what it means by a time step), the graph equal to the in-process run frame for frame.
"""

import importlib.resources
import json

import numpy as np
import pandas as pd
import pytest
from citylearn.energy_model import Battery as CityLearnBattery

from conftest import ems

DATASET = (
    importlib.resources.files("citylearn") / "data" / "citylearn_challenge_2020_climate_zone_1"
)
STEP_H = 0.25
RUN = ["--set", "start_step=192h", "--set", "hours=48h", "--set", "horizon=4h"]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site15") / "cz1_15min"
    ems(
        "site",
        "import-citylearn",
        str(DATASET),
        "--out",
        str(out),
        "--buildings",
        "1,2,3,4",
        "--price-per-kwh",
        "0.25",
        "--step-minutes",
        "15",
        "--days",
        "150,12",
    )
    return out


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return tmp_path_factory.mktemp("models")


def run(site, out, mode, models, *sets):
    import os

    os.environ["EMS_MODEL_DIR"] = str(models)
    proc = ems(
        "run",
        "--quiet",
        "--mode",
        mode,
        "--site",
        str(site),
        "--out",
        str(out),
        *RUN,
        *sets,
        timeout=900,
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def check_physics(out, site):
    import yaml

    spec = yaml.safe_load((site / "site.yaml").read_text())
    ts = pd.read_csv(out / "timeseries.csv")
    assert len(ts) == 4 * 48 * 4  # 48 h of 15-minute steps, 4 buildings
    # conservation: net = load - PV + battery, every step and building
    np.testing.assert_allclose(
        ts.net_consumption_kwh,
        ts.non_shiftable_load_kwh - ts.solar_generation_kwh + ts.battery_energy_kwh,
        atol=1e-9,
    )
    for b in spec["buildings"]:
        rows = ts[ts.building_id == b["id"]]
        bat = b["battery"]
        assert rows.battery_energy_kwh.abs().max() <= bat["nominal_power_kw"] * STEP_H + 1e-9
        assert rows.battery_energy_kwh.abs().max() > 0.05 * bat["nominal_power_kw"] * STEP_H
        # CityLearn's Battery at this step: per-step rating and per-step standby loss
        ref = CityLearnBattery(
            capacity=bat["capacity_kwh"],
            nominal_power=bat["nominal_power_kw"] * STEP_H,
            efficiency=bat["efficiency"],
            capacity_loss_coefficient=bat["capacity_loss_coefficient"],
            loss_coefficient=1 - (1 - bat["loss_coefficient"]) ** STEP_H,
        )
        soc = []
        for e in rows.requested_energy_kwh.to_numpy()[1:]:  # the first step applies nothing
            ref.charge(e)
            ref.next_time_step()
            soc.append(ref.soc[-1])
        np.testing.assert_allclose(rows.soc_kwh.to_numpy()[1:], soc, rtol=1e-9, atol=1e-9)
    return ts


@pytest.mark.graph
def test_a_15_minute_site_runs_end_to_end_perfect_forecasts(site, models, tmp_path):
    inproc = run(site, tmp_path / "inproc", "inproc", models, "--set", "forecast=perfect")
    graph = run(site, tmp_path / "graph", "graph", models, "--set", "forecast=perfect")
    a = check_physics(tmp_path / "inproc", site)
    b = check_physics(tmp_path / "graph", site)
    pd.testing.assert_frame_equal(a, b)
    assert inproc["score"] == graph["score"] and inproc["score"] < 1.0


@pytest.mark.graph
def test_a_15_minute_site_forecasts_with_its_own_model(site, models, tmp_path):
    trained = json.loads(
        ems(
            "train",
            "--site",
            str(site),
            "--leads",
            "16",
            "--trees",
            "5",
            "--model",
            str(tmp_path / "site.model.zip"),
        )
        .stdout.strip()
        .splitlines()[-1]
    )
    assert trained["step_minutes"] == 15 and trained["leads"] == 16
    assert trained["validation_mae"] < trained["validation_mae_same_time_yesterday"]
    model = ["--set", f"model_path={tmp_path / 'site.model.zip'}"]
    inproc = run(site, tmp_path / "inproc", "inproc", models, *model)
    graph = run(site, tmp_path / "graph", "graph", models, *model)
    pd.testing.assert_frame_equal(
        check_physics(tmp_path / "inproc", site), check_physics(tmp_path / "graph", site)
    )
    assert inproc["score"] == graph["score"] and 0 < inproc["mae"] < 5
    kpis = json.loads((tmp_path / "graph" / "kpis.json").read_text())
    assert kpis["fallback_hours"] == 0


def test_an_hourly_model_is_refused_at_15_minutes(site, models, tmp_path, small_model):
    proc = ems(
        "run",
        "--quiet",
        "--mode",
        "inproc",
        "--site",
        str(site),
        "--out",
        str(tmp_path / "x"),
        *RUN,
        "--set",
        f"model_path={small_model}",
        check=False,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "steps per hour" in proc.stderr


def test_an_hourly_site_blends_in_its_own_model_once_it_has_a_week(tmp_path, monkeypatch):
    import yaml

    from ems_forecaster.blend import blend_weight
    from ems_forecaster.factory import blended_site_model

    monkeypatch.setenv("EMS_MODEL_DIR", str(tmp_path / "models"))
    for days in (6, 12):
        site = tmp_path / f"cz1_{days}d"
        ems(
            "site",
            "import-citylearn",
            str(DATASET),
            "--out",
            str(site),
            "--buildings",
            "1,2",
            "--price-per-kwh",
            "0.25",
            "--days",
            f"150,{days}",
        )
        doc = yaml.safe_load((site / "site.yaml").read_text())
        assert doc["forecaster"] == "global"  # CityLearn's buildings: the global model's kind
        doc["forecaster"] = "blend"
        (site / "site.yaml").write_text(yaml.safe_dump(doc))
        params = {"site": str(site), "horizon": 24, "v_f": 1, "forecast": "point"}
        model = blended_site_model(params, 24, 0, progress=False)
        if days == 6:  # less than a week and the horizon: the global model serves alone
            assert model is None
        else:
            assert model.steps_per_hour == 1 and model.n_leads == 24
            assert 0.2 < blend_weight(days) < 0.3
