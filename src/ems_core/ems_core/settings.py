"""The run's settings, typed: one frozen dataclass per section, each field with its type, unit,
range, default and a one-line doc (docs/design.md, "configuration").

This module owns every standard key: the params YAML, ``--set``, the nodes' ROS parameters (with
their ParameterDescriptor), ``ems config`` and the README's key table are all made from it. Field
rules (type, range, choices) are checked here; rules across fields and against the data are the
run's (``ems_bringup.config``).
"""

from __future__ import annotations

import dataclasses
import math

FORECAST_MODES = ("point", "scenarios", "perfect", "replay")
GENERATORS = ("gaussian_proportional", "residual_trajectories", "perfect")
SOLVERS = ("auto", "piqp", "ipopt", "ipm")


def setting(
    default,
    doc: str,
    unit: str = "",
    minimum=None,
    maximum=None,
    choices=(),
    above: bool = False,
    below: bool = False,
):
    """A field's spec: ``minimum``/``maximum`` bound it (``above``/``below``: strictly)."""
    return dataclasses.field(
        default=default,
        metadata=dict(
            doc=doc,
            unit=unit,
            minimum=minimum,
            maximum=maximum,
            choices=tuple(choices),
            above=above,
            below=below,
        ),
    )


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """Which data and which hours a run simulates."""

    site: str = setting("", "site folder (docs/site-format.md); empty: the CityLearn phase")
    phase: str = setting("3", "CityLearn 2022 phase: 1, 2, 3 or all (when site is empty)")
    buildings: str = setting(
        "", "comma-separated building ids, e.g. 11,12; empty: all of the phase"
    )
    district: int = setting(
        0,
        "tile the buildings to this many, each copy perturbed and seeded by seed "
        "(ems_site.district); 0: the buildings as they are",
        "",
        0,
    )
    start_step: int = setting(
        0, "first step of the run (uncontrolled, as in CityLearn); 24h: in hours", "steps", 0
    )
    hours: int = setting(
        8760, "steps simulated (hours at 60-min steps); 168h: in hours", "steps", 2
    )
    seed: int = setting(0, "seed of every random draw (training, scenarios)", "", 0)
    bag_split_mb: float = setting(
        0.0, "start a new bag file past this size; 0: one file", "MB", 0.0
    )
    lookahead: bool = setting(
        True,
        "graph mode: the simulated community announces each step's measured load, solar and "
        "weather a step ahead, so the next forecast is made while the optimiser solves",
    )


@dataclasses.dataclass(frozen=True)
class ForecastSettings:
    """The forecaster: what it issues and how often."""

    v_f: int = setting(1, "forecast revision period", "steps", 1)
    forecast: str = setting("point", "what the forecaster issues", choices=FORECAST_MODES)
    generator: str = setting(
        "gaussian_proportional",
        "scenario generator (forecast=scenarios); gaussian_proportional is the study's",
        choices=GENERATORS,
    )
    n_scenarios: int = setting(
        75, "equiprobable scenarios per forecast (forecast=scenarios)", "", 1
    )
    scenario_spread: float = setting(
        1.0,
        "each scenario's deviation from the point forecast, scaled by this (forecast=scenarios; "
        "1: as the generator draws it)",
        "",
        0.0,
    )
    model_path: str = setting("", "trained forecaster; empty: the cached default")
    revision_blend: float = setting(
        0.0,
        "stability-aware revision: weight of the previous issue at the last lead; 0: off",
        "",
        0.0,
        1.0,
        below=True,
    )
    replay_bag: str = setting("", "forecast=replay: issue the forecasts recorded in this bag")
    residual_rate: float = setting(
        0.01,
        "online correction: weight per day of each building's running residual per lead and "
        "time of day (chosen on phase 2 by ems tune); 0: off",
        "",
        0.0,
        1.0,
    )
    recent_lags: int = setting(
        3, "online correction: latest lead-1 errors each building regresses on; 0: off", "", 0
    )
    recent_forget: float = setting(
        0.999,
        "online correction: forgetting factor per step of that regression",
        "",
        0.0,
        1.0,
        above=True,
    )
    recent_ridge_kwh2: float = setting(
        10.0,
        "online correction: ridge of that regression (chosen on phase 2 by ems tune)",
        "kWh^2",
        0.0,
        above=True,
    )


@dataclasses.dataclass(frozen=True)
class PlanSettings:
    """The optimiser: FHC with a commitment period."""

    v_o: int = setting(1, "re-optimisation (commitment) period, <= v_f and <= horizon", "steps", 1)
    horizon: int = setting(24, "optimiser horizon H; 24h: in hours", "steps", 1)
    switching_costs: bool = setting(True, "ramping term in the objective (lambda 0.5, else 0)")
    solver: str = setting(
        "auto",
        "FHC solver: piqp or ipopt (CasADi), ipm (structured interior point, for scenarios and "
        "large districts; no peak term), or auto (ipm where it is the faster, else piqp)",
        choices=SOLVERS,
    )
    model_efficiency: float = setting(
        0.9110434,
        "one-way efficiency the FHC plans with (sqrt 0.83: "
        "CityLearn's below 30 % of rated power); 0: the square root "
        "of the community's round trip",
        "",
        0.0,
        1.0,
    )
    plan_scenarios: int = setting(
        0,
        "scenarios each solve plans with, selected from the forecast's (fast forward "
        "selection, weights moved to the nearest kept); 0: all",
        "",
        0,
    )
    terminal_value: float = setting(
        0.0,
        "value of the energy left at the horizon's end, as a fraction of an average hour's "
        "(0: a hard cut, stored energy worth nothing)",
        "",
        0.0,
        1.0,
    )
    peak_weight: float = setting(
        0.0,
        "weight of the FHC's peak term (a new load-factor-window peak, relative); 0: off",
        "",
        0.0,
    )
    plant_iterations: int = setting(
        0, "plant-aware FHC: re-solves with the plan's power-dependent efficiency; 0: off", "", 0
    )
    solve_budget_s: float = setting(
        0.0, "a solve slower than this is not applied (the fallback acts); 0: no budget", "s", 0.0
    )
    plan_timeout_s: float = setting(
        30.0, "lock-step wait for a plan before the fallback", "s wall", 0.0, above=True
    )
    adaptive_revision_kwh: float = setting(
        0.0,
        "adaptive commitment (v_o = 1): re-solve only when the forecast moved by more; 0: off",
        "kWh",
        0.0,
    )
    adaptive_max_v: int = setting(
        12, "adaptive commitment: ... or when the plan is this old", "steps", 1
    )


SECTIONS = (RunSettings, ForecastSettings, PlanSettings)
STEP_KEYS = ("start_step", "hours", "v_f", "v_o", "horizon", "adaptive_max_v")
# the keys that name a run's data (ems_site.source.of_params): every node reading it declares them
DATA_KEYS = ("site", "phase", "buildings", "district", "seed")
# the forecast keys of the online corrections (ems_forecaster.factory.corrections_of)
CORRECTION_KEYS = ("residual_rate", "recent_lags", "recent_forget", "recent_ridge_kwh2")
"""Keys counted in control steps; a value such as ``24h`` is hours, in the data's steps."""


def hours_to_steps(key: str, value, step_minutes: int):
    """``value`` of a STEP_KEYS ``key`` in steps: ``"6h"`` is 6 hours at the data's step."""
    if key not in STEP_KEYS or not isinstance(value, str) or not value.strip().endswith("h"):
        return value
    text = value.strip()[:-1]
    try:
        hours = float(text)
    except ValueError:
        raise ValueError(
            f"{key}: {value!r} is not a number of steps or hours (e.g. 24h)"
        ) from None
    steps = hours * 60 / step_minutes
    if not math.isfinite(steps) or steps != round(steps):
        raise ValueError(f"{key}: {value!r} is not a whole number of {step_minutes}-minute steps")
    return int(round(steps))


@dataclasses.dataclass(frozen=True)
class Spec:
    """One key as the tools see it."""

    name: str
    kind: type
    default: object
    doc: str
    unit: str
    minimum: float | None
    maximum: float | None
    choices: tuple
    above: bool
    below: bool
    section: str

    def check(self, value) -> None:
        """ValueError naming the key when ``value`` (already of ``kind``) is out of range."""
        if self.choices and value not in self.choices:
            raise ValueError(f"{self.name}: {value!r} is not one of {', '.join(self.choices)}")
        if self.minimum is not None and (
            value <= self.minimum if self.above else value < self.minimum
        ):
            raise ValueError(
                f"{self.name}: must be {'>' if self.above else '>='} {self.minimum:g}, got {value}"
            )
        if self.maximum is not None and (
            value >= self.maximum if self.below else value > self.maximum
        ):
            raise ValueError(
                f"{self.name}: must be {'<' if self.below else '<='} {self.maximum:g}, got {value}"
            )

    def coerce(self, value):
        """``value`` (YAML, ``--set`` text or a ROS parameter) as ``kind``, else ValueError."""
        kind = self.kind
        bad = ValueError(f"{self.name}: expected {kind.__name__}, got {value!r}")
        if (
            value is None
            or isinstance(value, dict)
            or (kind is not bool and isinstance(value, bool))
        ):
            raise bad  # an empty YAML value, a mapping, or true/false for a number
        if kind is bool:
            if isinstance(value, bool):
                return value
            text = str(value).strip().lower()
            if text in ("true", "1", "yes"):
                return True
            if text in ("false", "0", "no"):
                return False
            raise bad
        if isinstance(value, (list, tuple)):
            if kind is not str or not all(
                isinstance(v, (str, int)) and not isinstance(v, bool) for v in value
            ):
                raise bad
            return ",".join(str(v) for v in value)
        if kind is int and isinstance(value, float) and not value.is_integer():
            raise bad
        try:
            out = kind(value)
        except (TypeError, ValueError, OverflowError):
            raise bad from None
        if kind is float and not math.isfinite(out):
            raise bad
        return out

    def describe(self) -> str:
        """The doc with its unit and range, as ``--help``, ``ems config`` and ROS show it."""
        bounds = []
        if self.choices:
            bounds.append("one of " + ", ".join(self.choices))
        if self.minimum is not None:
            bounds.append(f"{'>' if self.above else '>='} {self.minimum:g}")
        if self.maximum is not None:
            bounds.append(f"{'<' if self.below else '<='} {self.maximum:g}")
        unit = f" [{self.unit}]" if self.unit else ""
        return f"{self.doc}{unit}" + (f" ({'; '.join(bounds)})" if bounds else "")


SPECS: dict[str, Spec] = {
    f.name: Spec(
        f.name,
        {"str": str, "int": int, "float": float, "bool": bool}[f.type],
        f.default,
        section=cls.__name__,
        **f.metadata,
    )
    for cls in SECTIONS
    for f in dataclasses.fields(cls)
}


def defaults() -> dict:
    """Every key at its default."""
    return {name: spec.default for name, spec in SPECS.items()}


def checked(values: dict) -> dict:
    """Every key of ``values`` coerced to its type and checked against its range (ValueError)."""
    out = {}
    for name, value in values.items():
        spec = SPECS[name]
        out[name] = spec.coerce(value)
        spec.check(out[name])
    return out


def sections(values: dict) -> tuple:
    """The typed section objects of a full, checked mapping."""
    return tuple(
        cls(**{f.name: values[f.name] for f in dataclasses.fields(cls)}) for cls in SECTIONS
    )


def table() -> str:
    """The keys as a Markdown table (``ems config``; the README's table is tested against it)."""
    rows = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for spec in SPECS.values():
        default = (
            f"{spec.default:.7g}"
            if spec.kind is float
            else str(spec.default).lower()
            if spec.kind is bool
            else (spec.default if spec.default != "" else '""')
        )
        rows.append(f"| `{spec.name}` | {spec.kind.__name__} | {default} | {spec.describe()} |")
    return "\n".join(rows)


def params_yaml() -> str:
    """The params file with every key at its default, each with its description (the shipped
    ``ems_bringup/config/params.yaml`` is this text; a test keeps them equal).
    """
    import json

    lines = [
        "# Every standard key at its default, as ems_core/settings.py's params_yaml() writes it.",
        "# The same file serves `ems run --config` and every node's --params-file.",
        "/**:",
        "  ros__parameters:",
    ]
    for spec in SPECS.values():
        value = (
            json.dumps(spec.default)
            if isinstance(spec.default, (str, bool))
            else repr(spec.default)
        )
        lines += [f"    # {spec.describe()}", f"    {spec.name}: {value}"]
    return "\n".join(lines) + "\n"


def declare(node, names) -> dict:
    """Declare ROS parameters ``names`` on ``node`` with their type, default, description and
    range; returns their values, coerced and checked (ValueError naming the key).
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    declared = []
    for name in names:
        spec = SPECS[name]
        descriptor = ParameterDescriptor(name=name, description=spec.describe())
        lo, hi = spec.minimum, spec.maximum
        if spec.kind is int and lo is not None:
            descriptor.integer_range = [IntegerRange(from_value=int(lo), to_value=2**62, step=0)]
        elif spec.kind is float and lo is not None and not (spec.above or spec.below):
            top = float(hi) if hi is not None else 1e300
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(lo), to_value=top, step=0.0)
            ]
        declared.append((name, spec.default, descriptor))
    params = node.declare_parameters("", declared)
    return checked({p.name: p.value for p in params})
