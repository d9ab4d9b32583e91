"""The one store of trained forecaster models: where they are cached, their file format, whether a
stored model serves a request, cutting one to fewer leads, and training when none fits.

Format (``format_version`` 1): a model is one zip archive (``*.model.zip``; members deflated and
dated 1980-01-01, so equal models give equal bytes), written beside its path and renamed into
place (readers never see half a model). Its members:

- ``manifest.json``: ``format``, ``format_version``, ``settings`` (``n_leads``, ``seed``, the
  LightGBM ``params``, ``n_estimators``, the online corrections and, for a model of finer control
  steps than 60 min, ``steps_per_hour``: absent, as in every file before it existed, it is 1),
  ``exogenous_names``,
  ``features`` (the feature columns, in order), ``training`` (phase, buildings, hours),
  ``lightgbm`` (the version that wrote it, for information) and ``files``: the sha256 of every
  other member;
- ``booster_01.txt`` .. ``booster_<n_leads>.txt``: each lead's LightGBM model text
  (``Booster.model_to_string``), read back with ``lgb.Booster(model_str=...)``;
- ``linear.npz``: every lead's least squares, ``mean``, ``scale``, ``coef`` [n_leads, features] and
  ``intercept`` [n_leads], read with ``allow_pickle=False``.

Nothing is ever unpickled. Loading checks the format version, every member's sha256, the manifest
against the boosters' own text (feature names, parameters, trees) and the request; a mismatch
raises :class:`ModelFileError` naming the file and the field. A cached model that fails is trained
again (an old ``.pkl`` has another name and is never opened); a given ``model_path`` that fails is
a config error.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import pathlib
import re
import uuid
import zipfile
import zlib

import lightgbm as lgb
import numpy as np

from .features import FeatureBuilder
from .model import LinearModel, NetLoadForecaster

FORMAT = "ems_forecaster.NetLoadForecaster"
FORMAT_VERSION = 1
SUFFIX = ".model.zip"
MANIFEST = "manifest.json"
LINEAR = "linear.npz"
LINEAR_ARRAYS = ("mean", "scale", "coef", "intercept")
TRAINING_PHASE = "1"
TRAINING_BUILDINGS = None  # every building of TRAINING_PHASE
_DATE = (1980, 1, 1, 0, 0, 0)  # every member's date: the bytes depend on the model only


class ModelFileError(ValueError):
    """A model file that cannot serve a request; the message names the file and the field."""


# ------------------------------------------------------------------ where
def cache_dir() -> pathlib.Path:
    """The folder of cached models: ``EMS_MODEL_DIR``, else ~/.cache/ems/models."""
    default = pathlib.Path.home() / ".cache" / "ems" / "models"
    return pathlib.Path(os.environ.get("EMS_MODEL_DIR", default))


def default_path(n_leads: int, seed: int) -> pathlib.Path:
    """The cached model file for ``n_leads`` leads and ``seed``."""
    return cache_dir() / f"forecaster_leads{int(n_leads)}_seed{int(seed)}{SUFFIX}"


def site_model_path(data, n_leads: int, seed: int) -> pathlib.Path:
    """The cached model of a site trained on its own history (``ems train --site``): keyed by
    the site's name and a digest of its data, so new history means a new model.
    """
    digest = hashlib.sha256()
    for a in (data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous):
        digest.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(data.phase)).strip("_") or "site"
    name = f"forecaster_leads{int(n_leads)}_seed{int(seed)}_step{data.step_minutes}{SUFFIX}"
    return cache_dir() / "sites" / f"{slug}-{digest.hexdigest()[:12]}" / name


def model_path(n_leads: int, seed: int, path: str | os.PathLike | None = None) -> pathlib.Path:
    """``path`` if given, else the cached default model's path."""
    return pathlib.Path(path) if path else default_path(n_leads, seed)


# ------------------------------------------------------ what is current
def recipe(model: NetLoadForecaster) -> dict:
    """The settings but the lead count: models of one recipe are cuts of each other
    (:func:`truncated`).
    """
    return {k: v for k, v in model.settings().items() if k != "n_leads"}


def current_recipe(seed: int) -> dict:
    """The recipe a cached default model must have: today's defaults (so after an upgrade a
    stale cached model is trained again, never planned with).
    """
    return recipe(NetLoadForecaster(1, seed=int(seed)))


def default_training() -> dict:
    """The training data a cached default model must have been fitted on."""
    buildings = None if TRAINING_BUILDINGS is None else tuple(TRAINING_BUILDINGS)
    return dict(_described(TRAINING_PHASE, buildings))


@functools.lru_cache(maxsize=8)
def _described(phase: str, buildings: tuple | None) -> dict:
    from ems_sim.dataset import load_phase

    from .training import describe

    return describe(load_phase(phase, buildings))


# ------------------------------------------------------------------- cut
def truncated(model: NetLoadForecaster, n_leads: int) -> NetLoadForecaster:
    """``model`` for leads 1..n_leads only, identical to one trained for ``n_leads``: each lead's
    booster and least squares are fitted on every origin whose target exists, whatever the lead
    count, and the online corrections are sized by the lead count when a run starts. So one
    training serves every shorter lead count (every v_F of a sweep).
    """
    _require_fitted(model)
    n_leads = int(n_leads)
    if not 1 <= n_leads <= model.n_leads:
        raise ValueError(f"n_leads: {n_leads} outside the model's 1..{model.n_leads}")
    settings = {**model.settings(), "n_leads": n_leads}
    return NetLoadForecaster.from_parts(
        settings,
        model.exogenous_names,
        model.boosters[:n_leads],
        model.linear[:n_leads],
        model.training,
    )


# ------------------------------------------------------------------ save
def save(model: NetLoadForecaster, path) -> None:
    """Write ``model`` to ``path`` atomically (a temporary file beside it, then renamed)."""
    _require_fitted(model)
    path = pathlib.Path(path)
    members = {
        _booster_name(lead): booster.model_to_string().encode("utf-8")
        for lead, booster in enumerate(model.boosters, start=1)
    }
    members[LINEAR] = _npz_bytes(
        {
            "mean": np.stack([m.mean for m in model.linear]),
            "scale": np.stack([m.scale for m in model.linear]),
            "coef": np.stack([m.coef for m in model.linear]),
            "intercept": np.array([m.intercept for m in model.linear], dtype=float),
        }
    )
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "settings": model.settings(),
        "exogenous_names": list(model.exogenous_names),
        "features": list(model.feature_names),
        "training": model.training,
        "lightgbm": lgb.__version__,
        "files": {name: hashlib.sha256(data).hexdigest() for name, data in members.items()},
    }
    text = json.dumps(manifest, indent=1, sort_keys=True).encode("utf-8")
    partial = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial")
    try:
        _write_zip(partial, {MANIFEST: text, **members})
        os.replace(partial, path)  # readers (other sweep workers) never see half a model
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def _booster_name(lead: int) -> str:
    return f"booster_{int(lead):02d}.txt"


def _write_zip(path: pathlib.Path, members: dict[str, bytes]) -> None:
    with open(path, "xb") as handle, zipfile.ZipFile(handle, "w") as archive:  # umask applies
        for name, data in members.items():
            info = zipfile.ZipInfo(name, _DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, data)


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An .npz (what ``np.load`` reads) with fixed member dates: ``np.savez`` dates them now."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, array in arrays.items():
            npy = io.BytesIO()
            np.lib.format.write_array(npy, np.ascontiguousarray(array), allow_pickle=False)
            archive.writestr(zipfile.ZipInfo(f"{name}.npy", _DATE), npy.getvalue())
    return buffer.getvalue()


# ------------------------------------------------------------------ load
def steps_per_hour_of(path) -> int | None:
    """The control step a model file was trained for (steps per hour), from its manifest
    alone; None if the file cannot tell (``load`` then says why).
    """
    try:
        with zipfile.ZipFile(path) as archive:
            manifest = json.loads(archive.read(MANIFEST))
        return int(manifest["settings"].get("steps_per_hour", 1))
    except Exception:  # not a model file: load() names the problem
        return None


def load(
    path, n_leads: int | None = None, recipe: dict | None = None, training: dict | None = None
) -> NetLoadForecaster:
    """The model at ``path``, validated; ``n_leads`` (at least), ``recipe`` and ``training``: what
    the caller needs it to have. Raises :class:`ModelFileError` naming the file and the field.
    """
    path = pathlib.Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(2)
    except OSError as err:
        raise ModelFileError(f"{path}: cannot be read ({err.strerror})") from None
    if head[:1] == b"\x80":
        raise ModelFileError(
            f"{path}: a pickle (the model format before {FORMAT} version "
            f"{FORMAT_VERSION}), never loaded: train it again (ems train)"
        )
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError):
        raise ModelFileError(f"{path}: not a model archive (a zip holding {MANIFEST})") from None
    with archive:
        manifest = _manifest(path, _read(archive, path, MANIFEST))
        settings = manifest["settings"]
        _check_request(path, manifest, n_leads, recipe, training)
        names = [_booster_name(lead) for lead in range(1, settings["n_leads"] + 1)] + [LINEAR]
        if sorted(manifest["files"]) != sorted(names):
            raise ModelFileError(
                f"{path}: {MANIFEST}: files: lists {sorted(manifest['files'])}, expected {names}"
            )
        extra = sorted(set(archive.namelist()) - {MANIFEST, *names})
        if extra:
            raise ModelFileError(f"{path}: {extra[0]}: not listed in {MANIFEST} files")
        data = {}
        for name in names:
            data[name] = _read(archive, path, name)
            digest = hashlib.sha256(data[name]).hexdigest()
            if digest != manifest["files"][name]:
                raise ModelFileError(
                    f"{path}: {name}: sha256 {digest} does not match {MANIFEST} "
                    f"files.{name} ({manifest['files'][name]})"
                )
    boosters = [_booster(path, name, data[name], manifest) for name in names[:-1]]
    linear = _linear(path, data[LINEAR], settings["n_leads"], len(manifest["features"]))
    return NetLoadForecaster.from_parts(
        settings, manifest["exogenous_names"], boosters, linear, manifest["training"]
    )


def _read(archive: zipfile.ZipFile, path: pathlib.Path, name: str) -> bytes:
    try:
        return archive.read(name)
    except KeyError:
        raise ModelFileError(f"{path}: {name}: missing from the archive") from None
    except (zipfile.BadZipFile, zlib.error, EOFError) as err:
        raise ModelFileError(f"{path}: {name}: damaged ({err})") from None


def _manifest(path: pathlib.Path, text: bytes) -> dict:
    """The manifest, its fields present, of the right types and consistent with this version."""
    where = f"{path}: {MANIFEST}"
    try:
        manifest = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{where}: not JSON ({err})") from None
    if not isinstance(manifest, dict):
        raise ModelFileError(f"{where}: not a JSON object")
    if manifest.get("format") != FORMAT:
        raise ModelFileError(f"{where}: format: {manifest.get('format')!r}, expected {FORMAT!r}")
    version = manifest.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:
        raise ModelFileError(
            f"{where}: format_version: {version!r} is not known "
            f"(this version reads {FORMAT_VERSION})"
        )
    for field, kind in (
        ("settings", dict),
        ("exogenous_names", list),
        ("features", list),
        ("training", dict),
        ("files", dict),
    ):
        if not isinstance(manifest.get(field), kind):
            raise ModelFileError(f"{where}: {field}: missing or not a JSON {kind.__name__}")
    settings = _with_step(manifest["settings"])
    expected = _with_step(NetLoadForecaster(1).settings())
    for key in sorted(set(expected) | set(settings)):
        if key not in settings or key not in expected:
            state = "missing" if key not in settings else "not a setting of this version"
            raise ModelFileError(f"{where}: settings.{key}: {state}")
    try:
        rebuilt = _with_step(NetLoadForecaster.from_settings(settings).settings())
    except (TypeError, ValueError) as err:
        raise ModelFileError(f"{where}: settings: {err}") from None
    for key in expected:
        if rebuilt[key] != settings[key] or type(rebuilt[key]) is not type(settings[key]):
            raise ModelFileError(f"{where}: settings.{key}: {settings[key]!r} is not valid")
    names = manifest["exogenous_names"]
    if not all(isinstance(n, str) for n in names):
        raise ModelFileError(f"{where}: exogenous_names: not all strings")
    if manifest["features"] != list(
        FeatureBuilder(tuple(names), steps_per_hour=settings["steps_per_hour"]).names
    ):
        raise ModelFileError(
            f"{where}: features: not the columns this version builds from its "
            f"exogenous_names (a model of another version)"
        )
    return manifest


def _with_step(settings: dict) -> dict:
    """``settings`` with ``steps_per_hour``, 1 where absent (60-min models, older files)."""
    return {"steps_per_hour": 1, **settings}


def _check_request(path, manifest: dict, n_leads, recipe, training) -> None:
    where = f"{path}: {MANIFEST}"
    settings = _with_step(manifest["settings"])
    if n_leads is not None and settings["n_leads"] < int(n_leads):
        raise ModelFileError(
            f"{where}: settings.n_leads: {settings['n_leads']}, at least {int(n_leads)} needed"
        )
    for key, value in (_with_step(recipe) if recipe else {}).items():  # its step, 1 if absent
        if settings.get(key) != value:
            raise ModelFileError(
                f"{where}: settings.{key}: {settings.get(key)!r}, {value!r} needed"
            )
    if training is not None and manifest["training"] != training:
        raise ModelFileError(f"{where}: training: {manifest['training']}, {training} needed")


def _booster(path, name: str, data: bytes, manifest: dict) -> lgb.Booster:
    """One lead's booster, checked against the manifest: its features, parameters and trees."""
    where = f"{path}: {name}"
    try:
        booster = lgb.Booster(model_str=data.decode("utf-8"))
    except (UnicodeDecodeError, lgb.basic.LightGBMError) as err:
        raise ModelFileError(f"{where}: not a LightGBM model ({err})") from None
    if booster.feature_name() != manifest["features"]:
        raise ModelFileError(f"{where}: feature names differ from {MANIFEST} features")
    settings = manifest["settings"]
    recorded = booster.params
    for key, value in {**settings["params"], "num_iterations": settings["n_estimators"]}.items():
        if not _same(recorded.get(key), value):
            field = "n_estimators" if key == "num_iterations" else f"params.{key}"
            raise ModelFileError(
                f"{where}: {key}: {recorded.get(key)!r}, but {MANIFEST} "
                f"settings.{field} is {value!r}"
            )
    return booster


def _same(recorded, value) -> bool:
    """LightGBM writes its parameters as text: floats to its own precision, booleans as 0/1."""
    if isinstance(value, float) and isinstance(recorded, (int, float)):
        return math.isclose(recorded, value, rel_tol=1e-9, abs_tol=1e-12)
    return recorded == value


def _linear(path, data: bytes, n_leads: int, n_features: int) -> list[LinearModel]:
    where = f"{path}: {LINEAR}"
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise ModelFileError(f"{where}: not a numeric .npz ({err})") from None
    if sorted(arrays) != sorted(LINEAR_ARRAYS):
        raise ModelFileError(f"{where}: holds {sorted(arrays)}, expected {sorted(LINEAR_ARRAYS)}")
    for name, array in arrays.items():
        shape = (n_leads,) if name == "intercept" else (n_leads, n_features)
        if array.dtype != np.float64 or array.shape != shape:
            raise ModelFileError(
                f"{where}: {name}: {array.dtype} {array.shape}, expected float64 {shape}"
            )
    mean, scale, coef, intercept = (arrays[name] for name in LINEAR_ARRAYS)
    return [
        LinearModel(mean[i].copy(), scale[i].copy(), coef[i].copy(), float(intercept[i]))
        for i in range(n_leads)
    ]


# ------------------------------------------------------- find or train
def find(path, n_leads: int, recipe: dict, training: dict) -> NetLoadForecaster | None:
    """The model at ``path`` cut to ``n_leads``, if it is there, valid and of this ``recipe`` and
    ``training``; else None (missing, stale, foreign or damaged: the caller replaces it).
    """
    path = pathlib.Path(path)
    if not path.exists():
        return None
    try:
        model = load(path, n_leads, recipe, training)
    except ModelFileError:
        return None
    return model if model.n_leads == int(n_leads) else truncated(model, n_leads)


def load_or_train(
    n_leads: int, seed: int, path: str | os.PathLike | None = None, progress: bool = True
) -> NetLoadForecaster:
    """The model for ``n_leads`` leads: from ``path`` if given (as it is, if valid and with the
    leads; a missing one is trained there), else the cached default model, cut from a current
    cached one with more leads (:func:`truncated`: the same model, not trained again) or trained
    on :data:`TRAINING_PHASE` and saved first when there is none.
    """
    if path is not None:
        path = pathlib.Path(path)
        if not path.exists():
            return _train(n_leads, seed, path, progress)
        try:
            return load(path, n_leads)
        except ModelFileError as err:
            raise ModelFileError(f"model_path: {err}") from None
    path = default_path(n_leads, seed)
    wanted = current_recipe(seed), default_training()
    model = find(path, n_leads, *wanted)
    if model is not None:
        return model
    for larger in _larger_cached(n_leads, seed):
        model = find(larger, n_leads, *wanted)
        if model is not None:
            save(model, path)
            return model
    return _train(n_leads, seed, path, progress)


def _larger_cached(n_leads: int, seed: int) -> list[pathlib.Path]:
    """Cached default models of ``seed`` with more leads than ``n_leads``, the fewest first."""
    pattern = re.compile(rf"forecaster_leads(\d+)_seed{int(seed)}{re.escape(SUFFIX)}")
    found = (pattern.fullmatch(p.name) for p in cache_dir().glob(f"forecaster_leads*{SUFFIX}"))
    leads = sorted(int(m.group(1)) for m in found if m and int(m.group(1)) > int(n_leads))
    return [default_path(n, seed) for n in leads]


def _train(n_leads: int, seed: int, path: pathlib.Path, progress: bool) -> NetLoadForecaster:
    from . import training

    path.parent.mkdir(parents=True, exist_ok=True)
    return training.train_from_phase(
        TRAINING_PHASE,
        TRAINING_BUILDINGS,
        n_leads=n_leads,
        seed=seed,
        path=path,
        progress=progress,
    )


def _require_fitted(model: NetLoadForecaster) -> None:
    if not model.boosters:
        raise RuntimeError("NetLoadForecaster: call fit() or store.load() first")
