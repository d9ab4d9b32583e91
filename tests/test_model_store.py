"""The model store: exact round trips without pickle, refused tampering, the cache's rules."""

import json
import pickle
import zipfile

import numpy as np
import pytest

from ems_forecaster import store, training
from ems_forecaster.features import WINDOW
from ems_forecaster.model import NetLoadForecaster
from ems_forecaster.online import OnlineForecaster
from ems_forecaster.scenarios import load_or_fit_library, residual_library_path
from ems_forecaster.training import train_from_phase
from ems_sim.dataset import load_phase

SMALL = dict(n_estimators=12, num_leaves=15, min_data_in_leaf=20, num_threads=1)
N_LEADS = 3
TEST_ROWS = 480


@pytest.fixture(scope="module")
def model():
    return train_from_phase("1", ["1", "2"], n_leads=N_LEADS, seed=0, progress=False, **SMALL)


@pytest.fixture(scope="module")
def test_data():
    data = load_phase("3", ["11", "12", "15"])
    arrays = data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous
    return tuple(a[:TEST_ROWS].copy() for a in arrays)


@pytest.fixture()
def saved(model, tmp_path):
    path = tmp_path / f"m{store.SUFFIX}"
    store.save(model, path)
    return path


def _online(model, data, hours, n_leads):
    """Forecasts of an online forecaster fed hours 0..hours-1, one per origin from WINDOW on."""
    online, out = OnlineForecaster(model), []
    for k in range(hours):
        online.observe(k, data[0][k], data[1][k], data[2][k])
        if k + 1 >= WINDOW - 24:  # cold-start origins (padded history) too
            out.append(online.forecast(k + 1, n_leads))
    return np.stack(out)


def _rewrite(path, edit):
    """The archive at ``path`` rewritten with ``edit(members)`` applied (a consistent zip)."""
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    edit(members)
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def _edit_manifest(path, change):
    def edit(members):
        manifest = json.loads(members[store.MANIFEST])
        change(manifest)
        members[store.MANIFEST] = json.dumps(manifest).encode()

    _rewrite(path, edit)


# ---------------------------------------------------------- exact round trip
def test_a_round_trip_predicts_bit_for_bit(model, saved, test_data):
    loaded = store.load(saved)
    origins = np.arange(WINDOW, TEST_ROWS - N_LEADS, 3)
    for adapt in (True, False):
        assert np.array_equal(
            loaded.predict_origins(*test_data, origins, adapt=adapt),
            model.predict_origins(*test_data, origins, adapt=adapt),
        )
    assert np.array_equal(
        _online(loaded, test_data, 300, N_LEADS), _online(model, test_data, 300, N_LEADS)
    )
    assert loaded.settings() == model.settings() and loaded.training == model.training
    again = saved.with_name(f"again{store.SUFFIX}")
    store.save(loaded, again)
    assert again.read_bytes() == saved.read_bytes()  # equal models, equal bytes (library digest)


def test_a_cut_model_round_trips_bit_for_bit(model, tmp_path, test_data):
    cut = store.truncated(model, 2)
    path = tmp_path / f"cut{store.SUFFIX}"
    store.save(cut, path)
    loaded = store.load(path)
    assert loaded.n_leads == 2
    origins = np.arange(WINDOW, TEST_ROWS - 2, 4)
    assert np.array_equal(
        loaded.predict_origins(*test_data, origins), cut.predict_origins(*test_data, origins)
    )
    assert np.array_equal(
        loaded.predict_origins(*test_data, origins, adapt=False),
        model.predict_origins(*test_data, origins, 2, adapt=False),
    )
    assert np.array_equal(_online(loaded, test_data, 260, 2), _online(cut, test_data, 260, 2))


def test_the_archive_holds_text_numbers_and_a_manifest_only(saved):
    with zipfile.ZipFile(saved) as archive:
        names = archive.namelist()
        manifest = json.loads(archive.read(store.MANIFEST))
        text = archive.read("booster_01.txt").decode()
    boosters = ["booster_01.txt", "booster_02.txt", "booster_03.txt"]
    assert names == [store.MANIFEST, *boosters, store.LINEAR]
    assert manifest["format_version"] == store.FORMAT_VERSION
    assert sorted(manifest["files"]) == names[1:]
    assert manifest["settings"]["n_estimators"] == SMALL["n_estimators"]
    buildings = ["Building_1", "Building_2"]
    assert manifest["training"] == {"phase": "1", "buildings": buildings, "hours": 8760}
    assert text.startswith("tree\n") and "end of parameters" in text


# ------------------------------------------------------------------ refused
def _one_byte_of_a_booster(path):
    def edit(members):  # "Tree=3" -> "Tree=4": one byte of lead 2's model text
        members["booster_02.txt"] = members["booster_02.txt"].replace(b"Tree=3", b"Tree=4", 1)

    _rewrite(path, edit)


def _one_byte_of_the_arrays(path):
    def edit(members):
        data = bytearray(members[store.LINEAR])
        data[len(data) // 2] ^= 0x01
        members[store.LINEAR] = bytes(data)

    _rewrite(path, edit)


def _settings(**change):
    return lambda path: _edit_manifest(path, lambda m: m["settings"].update(change))


TAMPERED = [
    (
        _one_byte_of_a_booster,
        r"booster_02\.txt: sha256 \w+ does not match manifest\.json files\.booster_02\.txt",
    ),
    (_one_byte_of_the_arrays, r"linear\.npz: sha256"),
    (
        lambda p: _edit_manifest(p, lambda m: m.update(format_version=2)),
        r"manifest\.json: format_version: 2 is not known \(this version reads 1\)",
    ),
    (
        _settings(n_estimators=600),
        r"booster_01\.txt: num_iterations: 12, but manifest\.json settings\.n_estimators is 600",
    ),
    (
        lambda p: _edit_manifest(p, lambda m: m["settings"]["params"].update(learning_rate=0.05)),
        r"booster_01\.txt: learning_rate: 0\.1, "
        r"but manifest\.json settings\.params\.learning_rate",
    ),
    (_settings(n_leads=4), r"manifest\.json: files: lists"),
    (_settings(seed="0"), r"manifest\.json: settings\.seed: '0' is not valid"),
    (
        lambda p: _edit_manifest(p, lambda m: m["settings"].pop("ar_lags")),
        r"manifest\.json: settings\.ar_lags: missing",
    ),
    (
        lambda p: _edit_manifest(p, lambda m: m["files"].update({"booster_01.txt": "0" * 64})),
        r"booster_01\.txt: sha256 \w+ does not match",
    ),
    (
        lambda p: _edit_manifest(p, lambda m: m.update(features=m["features"][::-1])),
        r"manifest\.json: features: not the columns",
    ),
    (
        lambda p: _rewrite(p, lambda m: m.pop(store.MANIFEST)),
        r"manifest\.json: missing from the archive",
    ),
    (lambda p: p.write_bytes(p.read_bytes()[:-100]), r"not a model archive"),
]


@pytest.mark.parametrize("tamper, message", TAMPERED)
def test_a_tampered_model_is_refused_naming_the_file_and_field(saved, tamper, message):
    tamper(saved)
    with pytest.raises(store.ModelFileError, match=message) as error:
        store.load(saved)
    assert str(saved) in str(error.value)


def test_a_byte_flipped_in_place_is_refused(saved):
    data = bytearray(saved.read_bytes())
    with zipfile.ZipFile(saved) as archive:
        info = archive.getinfo("booster_02.txt")
    data[info.header_offset + 30 + len(info.filename) + info.compress_size // 2] ^= 0x01
    saved.write_bytes(bytes(data))
    with pytest.raises(store.ModelFileError, match=r"booster_02\.txt: (damaged|sha256)"):
        store.load(saved)


def test_the_request_is_checked(saved, model):
    with pytest.raises(store.ModelFileError, match=r"settings\.n_leads: 3, at least 4 needed"):
        store.load(saved, n_leads=4)
    with pytest.raises(store.ModelFileError, match=r"settings\.adapt_step: 0\.02, 0\.05 needed"):
        store.load(saved, recipe={**store.recipe(model), "adapt_step": 0.05})
    with pytest.raises(store.ModelFileError, match=r"manifest\.json: training"):
        store.load(saved, training={**model.training, "buildings": ["Building_1"]})
    with pytest.raises(store.ModelFileError, match=r"^model_path: .*settings\.n_leads"):
        store.load_or_train(N_LEADS + 1, 0, saved, progress=False)  # given, too few leads
    assert store.load(saved, N_LEADS, store.recipe(model), model.training).n_leads == N_LEADS


class _Marker:
    """A pickle whose loading creates a file (it must never be loaded)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def test_a_pickle_is_never_unpickled(tmp_path, monkeypatch):
    monkeypatch.setenv("EMS_MODEL_DIR", str(tmp_path / "cache"))
    marker = tmp_path / "unpickled"
    payload = pickle.dumps(_Marker(marker), protocol=pickle.HIGHEST_PROTOCOL)
    given = tmp_path / "given.pkl"
    given.write_bytes(payload)
    refused = r"^model_path: .*given\.pkl: a pickle .* never loaded"
    with pytest.raises(store.ModelFileError, match=refused):
        store.load_or_train(1, 0, given, progress=False)
    old = pickle.dumps(_Marker(marker), protocol=0)  # no \x80 header: refused as not an archive
    given.write_bytes(old)
    with pytest.raises(store.ModelFileError, match="not a model archive"):
        store.load(given)

    cached = store.default_path(1, 0)
    cached.parent.mkdir(parents=True)
    cached.write_bytes(payload)  # a pickle in the cache under the new name
    (cached.parent / "forecaster_leads1_seed0.pkl").write_bytes(payload)  # an old cached model
    (cached.parent / f"forecaster_leads2_seed0{store.SUFFIX}").write_bytes(payload)  # "larger"
    trained = []
    monkeypatch.setattr(
        training, "train_from_phase", lambda *a, **k: trained.append(k["path"]) or "new"
    )
    assert store.load_or_train(1, 0, progress=False) == "new"
    assert trained == [cached]  # trained again, where the pickle was
    library = residual_library_path(given)
    library.write_bytes(payload)
    monkeypatch.setattr(
        "ems_forecaster.scenarios.fit_residual_library", lambda *a, **k: _FakeLibrary()
    )
    library = load_or_fit_library(NetLoadForecaster(1), given, progress=False)
    assert isinstance(library, _FakeLibrary)  # fitted again
    assert not marker.exists()


class _FakeLibrary:
    source = ""

    def save(self, path):
        pass


def test_a_stale_cached_model_is_replaced_not_trusted(tmp_path, monkeypatch, model):
    monkeypatch.setenv("EMS_MODEL_DIR", str(tmp_path))
    cached = store.default_path(N_LEADS, 0)
    store.save(model, cached)  # other settings than the defaults
    assert store.find(cached, N_LEADS, store.current_recipe(0), model.training) is None
    assert store.find(cached, 2, store.recipe(model), model.training).n_leads == 2
    _edit_manifest(cached, lambda m: m.update(format_version=0))
    assert store.find(cached, 2, store.recipe(model), model.training) is None
    missing = tmp_path / f"missing{store.SUFFIX}"
    assert store.find(missing, 2, store.recipe(model), model.training) is None


def test_ems_train_writes_a_model_the_store_loads(tmp_path):
    from conftest import ems

    path = tmp_path / f"m{store.SUFFIX}"
    proc = ems("train", "--leads", "1", "--trees", "2", "--model", str(path), timeout=300)
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["model"] == str(path) and 0 < report["phase3"]["mae"]
    loaded = store.load(path, n_leads=1)
    assert loaded.n_estimators == 2 and loaded.training["phase"] == "1"
    assert len(loaded.training["buildings"]) == 5
