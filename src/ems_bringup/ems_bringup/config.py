"""Run configuration: the params YAML plus ``--set key=value`` overrides, validated up front.

Every error names the key that is wrong, so a broken config stops before any node starts.
"""
from __future__ import annotations

import math
import pathlib

import yaml
from ems_forecaster.factory import FORECAST_MODES
from ems_forecaster.scenarios import GENERATORS

# key -> type of its value (DESIGN.md section 6).
KEYS = {
    "phase": str, "buildings": str, "start_step": int, "hours": int, "v_f": int, "v_o": int,
    "horizon": int, "forecast": str, "generator": str, "n_scenarios": int, "switching_costs": bool,
    "solver": str, "seed": int, "plan_timeout_s": float, "model_efficiency": float, "model_path": str,
    "revision_blend": float, "plant_iterations": int, "bag_split_mb": float, "replay_bag": str, "solve_budget_s": float,
    "adaptive_revision_kwh": float, "adaptive_max_v": int,
}
SOLVERS = ("ipopt", "piqp")


class ConfigError(ValueError):
    pass


def default_params_file() -> pathlib.Path:
    try:
        from ament_index_python.packages import get_package_share_directory

        return pathlib.Path(get_package_share_directory("ems_bringup")) / "config" / "params.yaml"
    except Exception:  # not installed: the source tree
        return pathlib.Path(__file__).resolve().parents[1] / "config" / "params.yaml"


def _coerce(key: str, value):
    kind = KEYS[key]
    try:
        if value is None or isinstance(value, dict) or (kind is not bool and isinstance(value, bool)):
            raise ValueError  # an empty YAML value, a mapping, or true/false for a number
        if kind is bool:
            if isinstance(value, bool):
                return value
            text = str(value).strip().lower()
            if text in ("true", "1", "yes"):
                return True
            if text in ("false", "0", "no"):
                return False
            raise ValueError
        if kind is int and isinstance(value, float) and not value.is_integer():
            raise ValueError
        if kind is str and isinstance(value, (list, tuple)):
            if not all(isinstance(v, (str, int)) and not isinstance(v, bool) for v in value):
                raise ValueError
            return ",".join(str(v) for v in value)
        if kind is not str and isinstance(value, (list, tuple)):
            raise ValueError
        out = kind(value)
        if kind is float and not math.isfinite(out):
            raise ValueError
        return out
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{key}: expected {kind.__name__}, got {value!r}") from None


def load_config(path: str | pathlib.Path | None = None, overrides: list[str] | dict | None = None) -> dict:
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
    items = overrides.items() if isinstance(overrides, dict) else [split_setting(o) for o in overrides or []]
    raw.update(items)
    unknown = sorted((str(k) for k in set(raw) - set(KEYS)), key=str)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key (known: {', '.join(KEYS)})")
    missing = sorted(set(KEYS) - set(raw))
    if missing:
        raise ConfigError(f"{missing[0]}: missing from {path}")
    cfg = {k: _coerce(k, raw[k]) for k in KEYS}
    validate(cfg)
    return cfg


def split_setting(item: str) -> tuple[str, str]:
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set: expected key=value, got {item!r}")
    return key.strip(), value.strip()


def validate(cfg: dict) -> None:
    from ems_sim.dataset import DatasetError, load_phase

    for key in ("v_f", "v_o", "horizon", "hours", "n_scenarios"):
        if cfg[key] < 1:
            raise ConfigError(f"{key}: must be >= 1, got {cfg[key]}")
    if not 0.0 <= cfg["revision_blend"] < 1.0:
        raise ConfigError(f"revision_blend: expected a weight in [0, 1), got {cfg['revision_blend']}")
    if cfg["forecast"] == "replay" and not (pathlib.Path(cfg["replay_bag"]) / "metadata.yaml").exists():
        raise ConfigError(f"replay_bag: {cfg['replay_bag']!r} is not a bag (forecast=replay needs one)")
    if cfg["adaptive_revision_kwh"] < 0 or (cfg["adaptive_revision_kwh"] > 0 and cfg["v_o"] != 1):
        raise ConfigError(f"adaptive_revision_kwh: expected 0 (off) or > 0 with v_o = 1, got "
                          f"{cfg['adaptive_revision_kwh']} with v_o = {cfg['v_o']}")
    if cfg["adaptive_revision_kwh"] and not 1 <= cfg["adaptive_max_v"] <= cfg["horizon"]:
        raise ConfigError(f"adaptive_max_v: expected 1 .. horizon ({cfg['horizon']}), got {cfg['adaptive_max_v']}")
    if cfg["solve_budget_s"] < 0:
        raise ConfigError(f"solve_budget_s: must be >= 0 (0 = no budget), got {cfg['solve_budget_s']}")
    if cfg["bag_split_mb"] < 0:
        raise ConfigError(f"bag_split_mb: must be >= 0 (0 = one file), got {cfg['bag_split_mb']}")
    if cfg["plant_iterations"] < 0:
        raise ConfigError(f"plant_iterations: must be >= 0, got {cfg['plant_iterations']}")
    if cfg["seed"] < 0:
        raise ConfigError(f"seed: must be >= 0, got {cfg['seed']}")
    if cfg["v_o"] > cfg["v_f"]:
        raise ConfigError(f"v_o: {cfg['v_o']} must be <= v_f ({cfg['v_f']})")
    if cfg["v_o"] > cfg["horizon"]:  # a plan commits to v_o of its H hours
        raise ConfigError(f"v_o: {cfg['v_o']} must be <= horizon ({cfg['horizon']})")
    if not 0.0 <= cfg["model_efficiency"] <= 1.0:
        raise ConfigError(f"model_efficiency: expected 0 (from the community) or a value in (0, 1], got {cfg['model_efficiency']}")
    if cfg["forecast"] not in FORECAST_MODES:
        raise ConfigError(f"forecast: {cfg['forecast']!r} is not one of {', '.join(FORECAST_MODES)}")
    if cfg["generator"] not in GENERATORS:
        raise ConfigError(f"generator: {cfg['generator']!r} is not one of {', '.join(GENERATORS)}")
    if cfg["solver"] not in SOLVERS:
        raise ConfigError(f"solver: {cfg['solver']!r} is not one of {', '.join(SOLVERS)}")
    if cfg["plan_timeout_s"] <= 0:
        raise ConfigError(f"plan_timeout_s: must be > 0, got {cfg['plan_timeout_s']}")
    try:
        data = load_phase(cfg["phase"], buildings_of(cfg))
    except DatasetError as exc:
        raise ConfigError(str(exc)) from None
    if cfg["start_step"] < 0 or cfg["start_step"] + cfg["hours"] > data.n_hours or cfg["hours"] < 2:
        raise ConfigError(
            f"hours: start_step {cfg['start_step']} + hours {cfg['hours']} must lie within the "
            f"{data.n_hours} hours of the data (and hours >= 2)"
        )


def buildings_of(cfg: dict) -> list[str] | None:
    return [b.strip() for b in str(cfg["buildings"]).split(",") if b.strip()] or None

