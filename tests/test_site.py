"""Sites (docs/site-format.md): the CityLearn importer, the loader and its checks, tariffs,
weather forecasts as issued, ``ems site`` and ``ems run --site``.

The references: the 2022 phases' arrays as the CityLearn reader gave them before sites existed
(their sha256, recorded at commit e0ae58d), CityLearn's own calendar columns, and hand-computed
tariffs and forecast picks.
"""

import hashlib
import importlib.resources
import json
import pathlib
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import ems
from ems_site import citylearn, loader
from ems_site import format as site_format
from ems_site.data import EXOGENOUS_COLUMNS, SiteError
from ems_site.tariff import prices

DATA = importlib.resources.files("citylearn") / "data"
FIELDS = (
    "non_shiftable_load_kwh",
    "solar_generation_kwh",
    "price_per_kwh",
    "carbon_kg_per_kwh",
    "exogenous",
)
# sha256 of the five arrays of each phase as ems_sim.dataset read them at e0ae58d (pre-sites)
BEFORE_SITES = {
    "1": "8e157030d653e33f2db83522962a0600c723606f19d022ab8a4689e0de7c03c4",
    "2": "e403a1acf8321131cb691497f6dacb50abbeb556ec9fc7afe1a654b94475f008",
    "3": "dbfd6e21967c10fd9b0d2357b5e039a86f9a6cbf91f352321e4fafe479c4119e",
}


def digest(data) -> str:
    h = hashlib.sha256()
    for f in FIELDS:
        a = np.ascontiguousarray(getattr(data, f), dtype=np.float64)
        h.update(f.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def same(a, b):
    for f in FIELDS:
        assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), f
    assert a.batteries == b.batteries and a.building_ids == b.building_ids
    assert (a.timestamps == b.timestamps).all()


@pytest.fixture(scope="module")
def phase3_site(tmp_path_factory):
    out = tmp_path_factory.mktemp("sites") / "phase3"
    site = citylearn.read_dataset(DATA / "citylearn_challenge_2022_phase_3", name="3")
    return citylearn.write_site(site, out)


@pytest.mark.parametrize("phase", ["1", "2", "3"])
def test_a_phase_through_the_site_path_is_the_pre_site_data_bit_for_bit(phase):
    assert digest(citylearn.load_phase(phase)) == BEFORE_SITES[phase]


def test_an_imported_site_folder_loads_as_the_phase_bit_for_bit(phase3_site):
    on_disk = loader.load_site(phase3_site)
    assert digest(on_disk) == BEFORE_SITES["3"]
    same(on_disk, citylearn.load_phase("3"))
    sub = loader.load_site(phase3_site, ["12", "Building_14"])
    assert sub.building_ids == ("Building_12", "Building_14")
    assert (
        sub.non_shiftable_load_kwh.tobytes()
        == on_disk.select(["Building_12", "Building_14"]).non_shiftable_load_kwh.tobytes()
    )


def test_parquet_series_load_as_the_csv_ones(phase3_site, tmp_path):
    site = tmp_path / "pq"
    shutil.copytree(phase3_site, site)
    doc = yaml.safe_load((site / "site.yaml").read_text())
    for path in sorted(site.rglob("*.csv")):
        frame = pd.read_csv(path)
        for c in ("timestamp", "issue_time", "target_time"):
            if c in frame:
                frame[c] = pd.to_datetime(frame[c], utc=True)
        frame.to_parquet(path.with_suffix(".parquet"))
        path.unlink()
    text = (site / "site.yaml").read_text().replace(".csv", ".parquet")
    (site / "site.yaml").write_text(text)
    assert len(doc["buildings"]) == 7
    same(loader.load_site(site), loader.load_site(phase3_site))


@pytest.mark.parametrize(
    "dataset, start, holidays",
    [
        ("citylearn_challenge_2022_phase_1", "2022-07-31 23:00", 0),
        ("citylearn_challenge_2020_climate_zone_1", "2018-01-01 00:00", 10),
    ],
)
def test_the_calendar_from_timestamps_is_citylearns_own(dataset, start, holidays):
    site = citylearn.read_dataset(DATA / dataset, price_per_kwh=0.25)
    data = site.assemble()
    assert data.timestamps[0] == pd.Timestamp(start, tz="UTC")
    assert len(site.spec.holidays) == holidays
    raw = pd.read_csv(DATA / dataset / "Building_1.csv")
    cal = data.exogenous[:, [EXOGENOUS_COLUMNS.index(c) for c in ("month", "hour", "day_type")]]
    assert np.array_equal(cal, raw[["Month", "Hour", "Day Type"]].to_numpy(float))


def test_a_dataset_without_pricing_needs_a_flat_price():
    folder = DATA / "citylearn_challenge_2021"  # no pricing.csv, and DST jumps in its calendar
    with pytest.raises(SiteError, match="pricing"):
        citylearn.read_dataset(folder, start="2018-01-01T00:00")
    site = citylearn.read_dataset(
        folder, buildings=["1"], start="2018-01-01T00:00", price_per_kwh=0.2
    )
    assert site.spec.tariff.kind == "flat" and site.assemble().price_per_kwh[0] == 0.2


# -- a small hand-made site --------------------------------------------------------------------
def make_site(root: pathlib.Path, step=15, n=96 * 3, tz="Europe/Berlin", **over):
    """A 2-building site at ``step`` minutes from 2024-03-01 (local), written as CSV."""
    root.mkdir(parents=True, exist_ok=True)
    times = pd.date_range("2024-03-01", periods=n, freq=f"{step}min", tz=tz)
    iso = times.strftime("%Y-%m-%dT%H:%M:%S%z").str.replace(r"(\d\d)(\d\d)$", r"\1:\2", regex=True)
    step_h = step / 60
    rng = np.random.default_rng(0)
    hour = times.hour + times.minute / 60
    sun = np.clip(np.sin((hour - 6) / 12 * np.pi), 0, None)
    for i, name in enumerate(("a", "b")):
        pd.DataFrame(
            {
                "timestamp": iso,
                "load_kwh": (0.5 + 0.3 * rng.random(n)) * step_h * (1 + i),
                "pv_kwh": 3.0 * sun * step_h,
            }
        ).to_csv(root / f"{name}.csv", index=False)
    pd.DataFrame(
        {
            "timestamp": iso,
            "temperature_c": 5 + 5 * sun,
            "relative_humidity_pct": 70.0,
            "diffuse_irradiance_w_m2": 100 * sun,
            "direct_irradiance_w_m2": 500 * sun,
        }
    ).to_csv(root / "weather.csv", index=False)
    doc = {
        "format": "ems-site/1",
        "name": "test site",
        "time_zone": tz,
        "step_minutes": step,
        "buildings": [
            {
                "id": name,
                "battery": {"capacity_kwh": 10.0, "nominal_power_kw": 5.0},
                "pv": {"nominal_power_kw": 4.0},
                "history": f"{name}.csv",
            }
            for name in ("a", "b")
        ],
        "tariff": {
            "kind": "time_of_use",
            "import_per_kwh": 0.30,
            "export_per_kwh": 0.08,
            "rules": [
                {"days": "weekend", "import_per_kwh": 0.20, "export_per_kwh": 0.05},
                {"hours": "17-20", "import_per_kwh": 0.45, "export_per_kwh": 0.10},
            ],
        },
        "carbon": {"kg_per_kwh": 0.4},
        "weather": {"observations": "weather.csv"},
    }
    doc.update(over)
    (root / "site.yaml").write_text(yaml.safe_dump(doc))
    return root


def test_a_15_minute_site_loads_on_its_grid(tmp_path):
    data = loader.load_site(make_site(tmp_path / "s"))
    assert data.step_minutes == 15 and data.n_steps == 288 and data.steps_per_hour == 4
    local = data.local_times()
    assert str(local[0]) == "2024-03-01 00:00:00+01:00"
    hour = data.exogenous[:, EXOGENOUS_COLUMNS.index("hour")]
    assert hour[:5].tolist() == [1.0, 1.25, 1.5, 1.75, 2.0]
    assert data.export_price_per_kwh is not None and data.filled is None


def test_time_of_use_prices_by_hand(tmp_path):
    spec = site_format.parse(
        yaml.safe_load((make_site(tmp_path / "tou") / "site.yaml").read_text()),
        pathlib.Path("."),
    )
    grid = pd.DatetimeIndex(
        [
            pd.Timestamp("2024-03-01 16:45", tz="Europe/Berlin"),  # Friday, before the peak
            pd.Timestamp("2024-03-01 17:00", tz="Europe/Berlin"),  # Friday peak
            pd.Timestamp("2024-03-01 20:45", tz="Europe/Berlin"),  # still hour 20
            pd.Timestamp("2024-03-01 21:00", tz="Europe/Berlin"),
            pd.Timestamp("2024-03-02 18:00", tz="Europe/Berlin"),  # Saturday: weekend rule first
        ]
    ).tz_convert("UTC")
    imp, exp = prices(spec.tariff, grid, "Europe/Berlin")
    assert imp.tolist() == [0.30, 0.45, 0.45, 0.30, 0.20]
    assert exp.tolist() == [0.08, 0.10, 0.10, 0.08, 0.05]
    flat = site_format.Tariff("flat", -0.02, -0.05)  # negative prices are allowed
    assert prices(flat, grid, "UTC")[0].tolist() == [-0.02] * 5


def test_weather_forecasts_as_issued_pick_the_newest_issue_in_time(tmp_path):
    root = make_site(tmp_path / "s", step=60, n=72, tz="UTC")
    issues = pd.date_range("2024-03-01", periods=12, freq="6h", tz="UTC")
    rows = []
    for k, issue in enumerate(issues):
        for lead in range(0, 36):
            rows.append(
                {
                    "issue_time": issue.isoformat(),
                    "target_time": (issue + pd.Timedelta(hours=lead)).isoformat(),
                    "temperature_c": 100 * k + lead,  # issue k, lead: readable by hand
                    "relative_humidity_pct": 50.0,
                    "diffuse_irradiance_w_m2": 0.0,
                    "direct_irradiance_w_m2": 0.0,
                }
            )
    pd.DataFrame(rows).to_csv(root / "fc.csv", index=False)
    doc = yaml.safe_load((root / "site.yaml").read_text())
    doc["weather"]["forecasts"] = "fc.csv"
    (root / "site.yaml").write_text(yaml.safe_dump(doc))
    notes = loader.Notes()
    data = loader.load_site(root, notes=notes)
    col = EXOGENOUS_COLUMNS.index("outdoor_dry_bulb_temperature_predicted_6h")
    # step 8 (08:00): newest issue is 06:00 (k = 1), target 14:00 is its lead 8
    assert data.exogenous[8, col] == 108
    col24 = EXOGENOUS_COLUMNS.index("outdoor_dry_bulb_temperature_predicted_24h")
    assert data.exogenous[8, col24] == 100 + 26
    # the last issue (66:00) reaches 66 + 35 h; every step here is covered
    assert not notes.warnings


# -- bad input: each error names the file, the row and the column ---------------------------------
def edit_csv(root, name, change):
    frame = pd.read_csv(root / name, dtype=str)
    frame = change(frame)
    frame.to_csv(root / name, index=False)


BAD = [
    (lambda f: f.drop(columns=["load_kwh"]).assign(x="1"), "a.csv: unknown column 'x'"),
    (lambda f: f.drop(columns=["timestamp"]), "a.csv: column 'timestamp' is missing"),
    (
        lambda f: f.assign(load_kwh=f.load_kwh.where(f.index != 10, "12,5")),
        "a.csv: row 12, column 'load_kwh'",
    ),
    (
        lambda f: f.assign(load_kwh=f.load_kwh.where(f.index != 7, "-1")),
        "a.csv: row 9, column 'load_kwh'.*negative",
    ),
    (lambda f: pd.concat([f.iloc[:5], f.iloc[4:]]), "a.csv: row 7, column 'timestamp'.*repeats"),
    (
        lambda f: pd.concat([f.iloc[:5], f.iloc[[3]], f.iloc[5:]]),
        "a.csv: row 7, column 'timestamp'.*earlier",
    ),
    (
        lambda f: f.assign(
            timestamp=f.timestamp.where(f.index != 20, "2024-03-01T05:07:00+01:00")
        ),
        "a.csv: row 22.*off the site's 15-minute grid",
    ),
    (
        lambda f: f.assign(timestamp=f.timestamp.where(f.index != 3, "yesterday")),
        "a.csv: row 5, column 'timestamp'.*ISO 8601",
    ),
    (lambda f: f.drop(index=range(40, 60)), "a.csv: column 'load_kwh': a gap of 20 steps"),
    (lambda f: f.assign(pv_kwh=pd.to_numeric(f.pv_kwh) * 1000), "a.csv: column 'pv_kwh'.*Wh"),
]


@pytest.mark.parametrize("change, needle", BAD)
def test_bad_series_are_named_by_file_row_and_column(tmp_path, change, needle):
    root = make_site(tmp_path / "s")
    edit_csv(root, "a.csv", change)
    with pytest.raises(SiteError, match=needle):
        loader.load_site(root)


def test_short_gaps_are_filled_and_flagged(tmp_path):
    root = make_site(tmp_path / "s")
    edit_csv(
        root,
        "a.csv",
        lambda f: f.drop(index=[50, 51]).assign(
            pv_kwh=lambda g: g.pv_kwh.where(g.index != 70, "")
        ),
    )
    notes = loader.Notes()
    data = loader.load_site(root, notes=notes)
    assert data.n_steps == 288 and data.filled is not None
    assert np.flatnonzero(data.filled[:, 0]).tolist() == [50, 51, 70]
    assert not data.filled[:, 1].any()
    assert "3 steps filled" in notes.filled[0]
    clean = loader.load_site(make_site(tmp_path / "clean"))
    a, b = clean.non_shiftable_load_kwh[:, 0], data.non_shiftable_load_kwh[:, 0]
    assert b[50] == pytest.approx(a[49] + (a[52] - a[49]) / 3)


@pytest.mark.parametrize(
    "local, needle",
    [("2024-03-31T02:30:00", "skipped"), ("2024-10-27T02:30:00", "repeated")],
)
def test_times_without_offset_in_a_dst_change_are_errors(tmp_path, local, needle):
    root = make_site(tmp_path / "s", step=60, n=24)
    edit_csv(
        root,
        "b.csv",
        lambda f: f.assign(
            timestamp=pd.date_range(local[:10], periods=len(f), freq="h").strftime(
                "%Y-%m-%dT%H:%M:%S"
            )
        ),
    )
    with pytest.raises(SiteError, match=f"b.csv: row 4, column 'timestamp'.*{needle}"):
        loader.load_site(root)


def test_times_without_offset_elsewhere_read_in_the_site_zone(tmp_path):
    root = make_site(tmp_path / "s", step=60, n=48)
    for name in ("a.csv", "b.csv", "weather.csv"):
        edit_csv(root, name, lambda f: f.assign(timestamp=f.timestamp.str[:19]))
    assert str(loader.load_site(root).local_times()[0]) == "2024-03-01 00:00:00+01:00"


@pytest.mark.parametrize(
    "key, value, needle",
    [
        ("format", "ems-site/9", "format"),
        ("time_zone", "Mars/Olympus", "time_zone"),
        ("step_minutes", 7, "step_minutes"),
        ("colour", "red", "colour: unknown key"),
        ("carbon", {}, "carbon: give exactly one"),
        ("tariff", {"kind": "auction"}, "tariff.kind"),
        (
            "tariff",
            {"kind": "time_of_use", "import_per_kwh": 0.3, "rules": [{"hours": "25"}]},
            r"tariff.rules\[0\].hours",
        ),
        (
            "buildings",
            [
                {
                    "id": "a",
                    "history": "a.csv",
                    "battery": {"capacity_kwh": 1, "nominal_power_kw": 1, "efficiency": 1.5},
                }
            ],
            r"buildings\[0\].battery.efficiency",
        ),
        (
            "buildings",
            [
                {
                    "id": "a",
                    "history": "nope.csv",
                    "battery": {"capacity_kwh": 1, "nominal_power_kw": 1},
                }
            ],
            "nope.csv: no such file",
        ),
    ],
)
def test_bad_site_yaml_fields_are_named(tmp_path, key, value, needle):
    root = make_site(tmp_path / "s", **{key: value})
    with pytest.raises(SiteError, match=needle):
        loader.load_site(root)


# -- the commands --------------------------------------------------------------------------------
def test_ems_site_import_and_check(tmp_path):
    out = tmp_path / "cz1"
    ems(
        "site",
        "import-citylearn",
        str(DATA / "citylearn_challenge_2020_climate_zone_1"),
        "--out",
        str(out),
        "--buildings",
        "1,2,3,4",
        "--price-per-kwh",
        "0.25",
    )
    summary = json.loads(ems("site", "check", str(out), "--json").stdout)
    assert summary["steps"] == 8760 and len(summary["buildings"]) == 4
    assert summary["start"].startswith("2018-01-01 00:00:00")
    again = ems(
        "site",
        "import-citylearn",
        str(DATA / "citylearn_challenge_2020_climate_zone_1"),
        "--out",
        str(out),
        check=False,
    )
    assert again.returncode == 2 and "not empty" in again.stderr
    edit_csv(out, "buildings/Building_2.csv", lambda f: f.drop(columns=["pv_kwh"]).assign(pv="0"))
    bad = ems("site", "check", str(out), check=False)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "buildings/Building_2.csv: unknown column 'pv'" in bad.stderr


def test_ems_run_site_equals_the_phase_run(phase3_site, small_model):
    from ems_bringup.config import load_config
    from ems_bringup.inproc import run_inproc

    sets = {"start_step": 5000, "hours": 48, "model_path": str(small_model)}
    a = run_inproc(load_config(None, sets), progress=False)
    b = run_inproc(load_config(None, {**sets, "site": str(phase3_site)}), progress=False)
    assert json.dumps(a["metrics"]) == json.dumps(b["metrics"])
    assert len(a["plans"]) == len(b["plans"]) > 40
    for x, y in zip(a["plans"], b["plans"]):
        assert np.asarray(x.energy_kwh).tobytes() == np.asarray(y.energy_kwh).tobytes()
    for x, y in zip(a["timeseries"], b["timeseries"]):
        assert x == y
