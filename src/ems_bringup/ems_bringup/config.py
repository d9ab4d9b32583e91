"""Run configuration: the params YAML plus ``--set key=value`` overrides, validated up front.

Every error names the key that is wrong, so a broken config stops before any node starts.
"""

from __future__ import annotations

import pathlib

import yaml

from ems_core import settings

# key -> type of its value: the standard keys, owned by ems_core.settings.
KEYS = {name: spec.kind for name, spec in settings.SPECS.items()}


class ConfigError(ValueError):
    """A config the run cannot use; the message names the key that is wrong."""


def default_params_file() -> pathlib.Path:
    """The package's params.yaml: the installed share directory's, else the source tree's."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return pathlib.Path(get_package_share_directory("ems_bringup")) / "config" / "params.yaml"
    except Exception:  # not installed: the source tree
        return pathlib.Path(__file__).resolve().parents[1] / "config" / "params.yaml"


def _coerce(key: str, value):
    try:
        return settings.SPECS[key].coerce(value)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def load_config(
    path: str | pathlib.Path | None = None, overrides: list[str] | dict | None = None
) -> dict:
    """The validated config of a params file (default: the package's) with overrides applied."""
    path = pathlib.Path(path) if path else default_params_file()
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config: no such file {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config: cannot read {path} as text ({exc})") from None
    except (yaml.YAMLError, RecursionError) as exc:
        raise ConfigError(f"config: {path} is not valid YAML ({exc})") from None
    try:
        params = doc["/**"]["ros__parameters"]
    except (TypeError, KeyError, IndexError):
        params = None
    if not isinstance(params, dict):
        raise ConfigError(f"config: {path} needs a '/**: ros__parameters:' mapping")
    raw = dict(params)
    items = (
        overrides.items()
        if isinstance(overrides, dict)
        else [split_setting(o) for o in overrides or []]
    )
    raw.update(items)
    unknown = sorted((str(k) for k in set(raw) - set(KEYS)), key=str)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key (known: {', '.join(KEYS)})")
    missing = sorted(set(KEYS) - set(raw))
    if missing:
        raise ConfigError(f"{missing[0]}: missing from {path}")
    if any(isinstance(raw[k], str) and raw[k].strip().endswith("h") for k in settings.STEP_KEYS):
        from ems_site.data import SiteError
        from ems_site.source import step_minutes

        try:
            step = step_minutes({"site": raw["site"]})
            raw.update({k: settings.hours_to_steps(k, raw[k], step) for k in settings.STEP_KEYS})
        except (SiteError, ValueError) as exc:
            raise ConfigError(str(exc)) from None
    cfg = {k: _coerce(k, raw[k]) for k in KEYS}
    validate(cfg)
    return cfg


def split_setting(item: str) -> tuple[str, str]:
    """A ``--set key=value`` item as (key, value), both stripped."""
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set: expected key=value, got {item!r}")
    return key.strip(), value.strip()


def validate(cfg: dict) -> None:
    """Check every key's type and range, then the keys against each other and against the data."""
    from ems_site.data import SiteError
    from ems_site.source import of_params

    try:  # each key's own type and range
        settings.checked(cfg)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if (
        cfg["forecast"] == "replay"
        and not (pathlib.Path(cfg["replay_bag"]) / "metadata.yaml").exists()
    ):
        raise ConfigError(
            f"replay_bag: {cfg['replay_bag']!r} is not a bag (forecast=replay needs one)"
        )
    if cfg["adaptive_revision_kwh"] < 0 or (cfg["adaptive_revision_kwh"] > 0 and cfg["v_o"] != 1):
        raise ConfigError(
            f"adaptive_revision_kwh: expected 0 (off) or > 0 with v_o = 1, got "
            f"{cfg['adaptive_revision_kwh']} with v_o = {cfg['v_o']}"
        )
    if cfg["adaptive_revision_kwh"] and not 1 <= cfg["adaptive_max_v"] <= cfg["horizon"]:
        raise ConfigError(
            f"adaptive_max_v: expected 1 .. horizon ({cfg['horizon']}), got "
            f"{cfg['adaptive_max_v']}"
        )
    if cfg["solver"] == "ipm" and cfg["peak_weight"] > 0:
        raise ConfigError(
            f"peak_weight: {cfg['peak_weight']} needs solver piqp or ipopt (ipm has no peak term)"
        )
    if cfg["v_o"] > cfg["v_f"]:
        raise ConfigError(f"v_o: {cfg['v_o']} must be <= v_f ({cfg['v_f']})")
    if cfg["v_o"] > cfg["horizon"]:  # a plan commits to v_o of its H hours
        raise ConfigError(f"v_o: {cfg['v_o']} must be <= horizon ({cfg['horizon']})")
    try:
        data = of_params(cfg)
    except SiteError as exc:
        raise ConfigError(str(exc)) from None
    from ems_forecaster.factory import uses_model
    from ems_forecaster.store import steps_per_hour_of

    model = cfg["model_path"] and uses_model(cfg) and steps_per_hour_of(cfg["model_path"])
    if model and model != data.steps_per_hour:
        raise ConfigError(
            f"model_path: {cfg['model_path']} was trained at {model} steps per hour "
            f"({60 // model}-minute steps); the data has {data.steps_per_hour} "
            f"({data.step_minutes}-minute steps): train one for it (ems train --site)"
        )
    if (
        cfg["start_step"] < 0
        or cfg["start_step"] + cfg["hours"] > data.n_steps
        or cfg["hours"] < 2
    ):
        raise ConfigError(
            f"hours: start_step {cfg['start_step']} + hours {cfg['hours']} must lie within the "
            f"{data.n_steps} steps of the data (and hours >= 2)"
        )


def buildings_of(cfg: dict) -> list[str] | None:
    """The ``buildings`` setting as a list of building ids, or None for every building."""
    from ems_site.source import building_list

    return building_list(cfg["buildings"])
