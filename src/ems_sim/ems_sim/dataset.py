"""The CityLearn 2022 challenge data, read from the ``citylearn`` 1.8.0 wheel.

This is the only module of the project that reads CityLearn files (docs/design.md section 2). It
turns a phase folder into plain arrays: per-building loads and PV generation in kWh, the tariff,
carbon intensity, weather (with its 6/12/24 h "predictions") and calendar columns, and the battery
attributes of each building's schema entry.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import pathlib
from typing import Sequence

import numpy as np
import pandas as pd

PHASES = ("1", "2", "3", "all")
CALENDAR_COLUMNS = ("month", "hour", "day_type", "daylight_savings_status")
WEATHER_COLUMNS = (
    "outdoor_dry_bulb_temperature",
    "outdoor_relative_humidity",
    "diffuse_solar_irradiance",
    "direct_solar_irradiance",
    "outdoor_dry_bulb_temperature_predicted_6h",
    "outdoor_dry_bulb_temperature_predicted_12h",
    "outdoor_dry_bulb_temperature_predicted_24h",
    "outdoor_relative_humidity_predicted_6h",
    "outdoor_relative_humidity_predicted_12h",
    "outdoor_relative_humidity_predicted_24h",
    "diffuse_solar_irradiance_predicted_6h",
    "diffuse_solar_irradiance_predicted_12h",
    "diffuse_solar_irradiance_predicted_24h",
    "direct_solar_irradiance_predicted_6h",
    "direct_solar_irradiance_predicted_12h",
    "direct_solar_irradiance_predicted_24h",
)
EXOGENOUS_COLUMNS = WEATHER_COLUMNS + CALENDAR_COLUMNS


class DatasetError(ValueError):
    """A phase, building or data file that cannot be used; the message names it."""


@dataclasses.dataclass(frozen=True)
class BatterySpec:
    """One building's battery attributes, as its schema entry gives them."""

    capacity_kwh: float
    nominal_power_kw: float
    efficiency: float
    capacity_loss_coefficient: float
    loss_coefficient: float


@dataclasses.dataclass(frozen=True)
class CommunityData:
    """One phase's hourly data. Arrays are [hour] or [hour, building]."""

    phase: str
    building_ids: tuple[str, ...]
    non_shiftable_load_kwh: np.ndarray  # [T, B]
    solar_generation_kwh: np.ndarray  # [T, B], >= 0
    price_per_kwh: np.ndarray  # [T]
    carbon_kg_per_kwh: np.ndarray  # [T]
    exogenous: np.ndarray  # [T, len(EXOGENOUS_COLUMNS)]
    batteries: tuple[BatterySpec, ...]

    @property
    def n_hours(self) -> int:
        """The number of hours of data."""
        return self.price_per_kwh.shape[0]

    @property
    def uncontrollable_net_load_kwh(self) -> np.ndarray:
        """What the forecaster predicts: non-shiftable load minus solar, [T, B]."""
        return self.non_shiftable_load_kwh - self.solar_generation_kwh

    def select(self, building_ids: Sequence[str]) -> "CommunityData":
        """The same data for only ``building_ids``, in that order."""
        idx = [self.building_ids.index(b) for b in building_ids]
        return dataclasses.replace(
            self,
            building_ids=tuple(building_ids),
            non_shiftable_load_kwh=self.non_shiftable_load_kwh[:, idx],
            solar_generation_kwh=self.solar_generation_kwh[:, idx],
            batteries=tuple(self.batteries[i] for i in idx),
        )


def building_name(building: str | int) -> str:
    """'11', 11 or 'Building_11' -> 'Building_11'."""
    text = str(building).strip()
    return text if text.startswith("Building_") else f"Building_{text}"


def _phase_folder(phase: str, root=None):
    phase = str(phase).strip()
    if phase not in PHASES:
        raise DatasetError(
            f"phase: unknown CityLearn 2022 phase {phase!r}; choose one of {', '.join(PHASES)}"
        )
    if root is not None:
        return pathlib.Path(root) / f"citylearn_challenge_2022_phase_{phase}"
    try:
        root = importlib.resources.files("citylearn") / "data"
    except ModuleNotFoundError as exc:  # pragma: no cover - set-up error
        raise DatasetError(
            "citylearn 1.8.0 is not installed (scripts/setup.sh installs it)"
        ) from exc
    return root / f"citylearn_challenge_2022_phase_{phase}"


def _read_schema(folder) -> dict:
    try:
        schema = json.loads((folder / "schema.json").read_text())
    except FileNotFoundError:
        raise DatasetError(f"schema.json: no such file in {folder}") from None
    except (
        OSError,
        UnicodeDecodeError,
        ValueError,
    ) as exc:  # json.JSONDecodeError is a ValueError
        raise DatasetError(f"schema.json: cannot read it as JSON ({exc})") from None
    if not isinstance(schema, dict) or not isinstance(schema.get("buildings"), dict):
        raise DatasetError("schema.json: needs a 'buildings' mapping")
    return schema


def _read_csv(folder, file) -> pd.DataFrame:
    if not isinstance(file, str) or not file:
        raise DatasetError(f"schema.json: a building's data file name is {file!r}")
    try:
        frame = pd.read_csv(folder / file)
    except FileNotFoundError:
        raise DatasetError(f"{file}: no such file in {folder}") from None
    except (
        OSError,
        UnicodeDecodeError,
        ValueError,
    ) as exc:  # pandas' parser and empty-data errors are ValueErrors
        raise DatasetError(f"{file}: cannot read it as CSV ({exc})") from None
    if frame.empty:
        raise DatasetError(f"{file}: no rows")
    return frame


def _column(
    frame: pd.DataFrame, file: str, column: str, minimum: float | None = None
) -> np.ndarray:
    """One numeric column, every value checked."""
    if column not in frame.columns:
        raise DatasetError(f"{file}: column {column!r} is missing")
    values = pd.to_numeric(frame[column], errors="coerce").to_numpy(float)
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise DatasetError(
            f"{file}: column {column!r}, row {row + 1}: {frame[column].iloc[row]!r} "
            "is not a finite number"
        )
    if minimum is not None and np.any(values < minimum):
        row = int(np.flatnonzero(values < minimum)[0])
        raise DatasetError(
            f"{file}: column {column!r}, row {row + 1}: {values[row]!r} is below {minimum:g} "
            f"(wrong units or sign?)"
        )
    return values


def _battery(name: str, entry: dict) -> BatterySpec:
    where = f"schema.json: {name}.electrical_storage.attributes"
    storage = entry.get("electrical_storage")
    attrs = storage.get("attributes") if isinstance(storage, dict) else None
    if not isinstance(attrs, dict):
        raise DatasetError(f"{where}: missing (every building needs its battery)")
    values = {}
    # attribute, default (None: required), and whether the value must be > 0 (else >= 0);
    # efficiency <= 1 too
    for key, default, positive in (
        ("capacity", None, True),
        ("nominal_power", None, True),
        ("efficiency", 0.9, True),
        ("capacity_loss_coefficient", 1e-5, False),
        ("loss_coefficient", 0.0, False),
    ):
        if key not in attrs and default is None:
            raise DatasetError(f"{where}.{key}: missing")
        raw = attrs.get(key, default)
        try:
            value = float(raw)
        except (TypeError, ValueError):
            raise DatasetError(f"{where}.{key}: {raw!r} is not a number") from None
        if (
            not np.isfinite(value)
            or (value <= 0 if positive else value < 0)
            or (key == "efficiency" and value > 1)
        ):
            bound = "in (0, 1]" if key == "efficiency" else "> 0" if positive else ">= 0"
            raise DatasetError(f"{where}.{key}: {raw!r} must be finite and {bound}")
        values[key] = value
    return BatterySpec(
        capacity_kwh=values["capacity"],
        nominal_power_kw=values["nominal_power"],
        efficiency=values["efficiency"],
        capacity_loss_coefficient=values["capacity_loss_coefficient"],
        loss_coefficient=values["loss_coefficient"],
    )


LOAD_COLUMN, SOLAR_COLUMN = "Equipment Electric Power [kWh]", "Solar Generation [W/kW]"
PRICE_COLUMN, CARBON_COLUMN = "Electricity Pricing [$]", "kg_CO2/kWh"
# weather.csv's columns, read by name in this order (WEATHER_COLUMNS are their names here)
CSV_WEATHER_COLUMNS = (
    "Outdoor Drybulb Temperature [C]",
    "Relative Humidity [%]",
    "Diffuse Solar Radiation [W/m2]",
    "Direct Solar Radiation [W/m2]",
    "6h Prediction Outdoor Drybulb Temperature [C]",
    "12h Prediction Outdoor Drybulb Temperature [C]",
    "24h Prediction Outdoor Drybulb Temperature [C]",
    "6h Prediction Relative Humidity [%]",
    "12h Prediction Relative Humidity [%]",
    "24h Prediction Relative Humidity [%]",
    "6h Prediction Diffuse Solar Radiation [W/m2]",
    "12h Prediction Diffuse Solar Radiation [W/m2]",
    "24h Prediction Diffuse Solar Radiation [W/m2]",
    "6h Prediction Direct Solar Radiation [W/m2]",
    "12h Prediction Direct Solar Radiation [W/m2]",
    "24h Prediction Direct Solar Radiation [W/m2]",
)
SIM_CALENDAR_COLUMNS = ("Month", "Hour", "Day Type", "Daylight Savings Status")


def load_phase(
    phase: str | int = "3", buildings: Sequence[str | int] | None = None, root=None
) -> CommunityData:
    """Load a CityLearn 2022 phase.

    ``buildings`` selects ids of that phase (default: all included). ``root``: a folder holding
    ``citylearn_challenge_2022_phase_{phase}`` (default: the citylearn package's data). A file,
    column or value that cannot be used raises DatasetError naming it: missing files or columns,
    non-numeric or empty cells, negative loads, PV generation, tariff or carbon intensity, files of
    different lengths (a gap), or a missing battery attribute.
    """
    phase = str(phase)
    folder = _phase_folder(phase, root)
    schema = _read_schema(folder)
    entries = {
        name: b
        for name, b in schema["buildings"].items()
        if isinstance(b, dict) and b.get("include", True)
    }
    names = list(entries) if buildings is None else [building_name(b) for b in buildings]
    unknown = [n for n in names if n not in entries]
    if unknown:
        raise DatasetError(
            f"buildings: {', '.join(unknown)} not in phase {phase} (it has {', '.join(entries)})"
        )
    if not names:
        raise DatasetError("buildings: empty selection")

    first = entries[names[0]]
    files = {}
    for key in ("weather", "pricing", "carbon_intensity"):
        if key not in first:
            raise DatasetError(f"schema.json: {names[0]}.{key} (its data file) is missing")
        files[key] = first[key]
    weather = _read_csv(folder, files["weather"])
    for c in CSV_WEATHER_COLUMNS:
        _column(weather, files["weather"], c)
    weather_values = weather[list(CSV_WEATHER_COLUMNS)].to_numpy(
        float
    )  # (the frame's memory layout, as always)
    price = _column(
        _read_csv(folder, files["pricing"]), files["pricing"], PRICE_COLUMN, minimum=0.0
    )
    carbon = _column(
        _read_csv(folder, files["carbon_intensity"]),
        files["carbon_intensity"],
        CARBON_COLUMN,
        minimum=0.0,
    )

    loads, solar, batteries, calendar = [], [], [], None
    lengths = {
        files["weather"]: len(weather_values),
        files["pricing"]: len(price),
        files["carbon_intensity"]: len(carbon),
    }
    for name in names:
        entry = entries[name]
        file = entry.get("energy_simulation")
        sim = _read_csv(folder, file)
        lengths[file] = len(sim)
        loads.append(_column(sim, file, LOAD_COLUMN, minimum=0.0))
        try:
            pv_kw = float(entry["pv"]["attributes"]["nominal_power"]) if entry.get("pv") else 0.0
        except (KeyError, TypeError, ValueError):
            raise DatasetError(
                f"schema.json: {name}.pv.attributes.nominal_power is missing or not a number"
            ) from None
        if not np.isfinite(pv_kw) or pv_kw < 0:
            raise DatasetError(
                f"schema.json: {name}.pv.attributes.nominal_power: {pv_kw} must be >= 0"
            )
        # CityLearn's PV.get_generation: nominal power [kW] * inverter AC power per kW [W/kW]
        # / 1000.
        solar.append(pv_kw * _column(sim, file, SOLAR_COLUMN, minimum=0.0) / 1000.0)
        batteries.append(_battery(name, entry))
        if calendar is None:
            for c in SIM_CALENDAR_COLUMNS:
                _column(sim, file, c)
            calendar = sim[list(SIM_CALENDAR_COLUMNS)].to_numpy(float)
    if (
        len(set(lengths.values())) > 1
    ):  # a gap: rows missing from one file would shift every later hour
        expected = max(lengths.values())
        short = ", ".join(f"{f} ({n})" for f, n in lengths.items() if n != expected)
        raise DatasetError(
            f"{short}: fewer rows than the other files ({expected}): "
            "every file needs the same hours"
        )

    exogenous = np.column_stack([weather_values, calendar])
    data = CommunityData(
        phase=phase,
        building_ids=tuple(names),
        non_shiftable_load_kwh=np.column_stack(loads),
        solar_generation_kwh=np.column_stack(solar),
        price_per_kwh=price,
        carbon_kg_per_kwh=carbon,
        exogenous=exogenous,
        batteries=tuple(batteries),
    )
    for field in (
        "non_shiftable_load_kwh",
        "solar_generation_kwh",
        "price_per_kwh",
        "carbon_kg_per_kwh",
        "exogenous",
    ):
        if not np.all(np.isfinite(getattr(data, field))):
            raise DatasetError(f"{field}: phase {phase} data has non-finite values")
    return data
