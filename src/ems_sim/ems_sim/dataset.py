"""The CityLearn 2022 challenge data, read from the ``citylearn`` 1.8.0 wheel.

This is the only module of the project that reads CityLearn files (DESIGN.md section 2). It turns a
phase folder into plain arrays: per-building loads and PV generation in kWh, the tariff, carbon
intensity, weather (with its 6/12/24 h "predictions") and calendar columns, and the battery
attributes of each building's schema entry.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import json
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
        return self.price_per_kwh.shape[0]

    @property
    def uncontrollable_net_load_kwh(self) -> np.ndarray:
        """What the forecaster predicts: non-shiftable load minus solar, [T, B]."""
        return self.non_shiftable_load_kwh - self.solar_generation_kwh

    def select(self, building_ids: Sequence[str]) -> "CommunityData":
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


def _phase_folder(phase: str):
    phase = str(phase).strip()
    if phase not in PHASES:
        raise DatasetError(f"phase: unknown CityLearn 2022 phase {phase!r}; choose one of {', '.join(PHASES)}")
    try:
        root = importlib.resources.files("citylearn") / "data"
    except ModuleNotFoundError as exc:  # pragma: no cover - set-up error
        raise DatasetError("citylearn 1.8.0 is not installed (scripts/setup.sh installs it)") from exc
    return root / f"citylearn_challenge_2022_phase_{phase}"


def load_phase(phase: str | int = "3", buildings: Sequence[str | int] | None = None) -> CommunityData:
    """Load a CityLearn 2022 phase; ``buildings`` selects ids of that phase (default: all included)."""
    phase = str(phase)
    folder = _phase_folder(phase)
    schema = json.loads((folder / "schema.json").read_text())
    entries = {name: b for name, b in schema["buildings"].items() if b.get("include", True)}
    names = list(entries) if buildings is None else [building_name(b) for b in buildings]
    unknown = [n for n in names if n not in entries]
    if unknown:
        raise DatasetError(
            f"buildings: {', '.join(unknown)} not in phase {phase} (it has {', '.join(entries)})"
        )
    if not names:
        raise DatasetError("buildings: empty selection")

    first = entries[names[0]]
    weather = pd.read_csv(folder / first["weather"])
    pricing = pd.read_csv(folder / first["pricing"])
    carbon = pd.read_csv(folder / first["carbon_intensity"])
    weather.columns = list(WEATHER_COLUMNS)

    loads, solar, batteries, calendar = [], [], [], None
    for name in names:
        entry = entries[name]
        sim = pd.read_csv(folder / entry["energy_simulation"])
        loads.append(sim["Equipment Electric Power [kWh]"].to_numpy(float))
        pv_kw = float(entry["pv"]["attributes"]["nominal_power"]) if entry.get("pv") else 0.0
        # CityLearn's PV.get_generation: nominal power [kW] * inverter AC power per kW [W/kW] / 1000.
        solar.append(pv_kw * sim["Solar Generation [W/kW]"].to_numpy(float) / 1000.0)
        attrs = entry["electrical_storage"]["attributes"]
        batteries.append(
            BatterySpec(
                capacity_kwh=float(attrs["capacity"]),
                nominal_power_kw=float(attrs["nominal_power"]),
                efficiency=float(attrs.get("efficiency", 0.9)),
                capacity_loss_coefficient=float(attrs.get("capacity_loss_coefficient", 1e-5)),
                loss_coefficient=float(attrs.get("loss_coefficient", 0.0)),
            )
        )
        if calendar is None:
            calendar = sim[["Month", "Hour", "Day Type", "Daylight Savings Status"]].to_numpy(float)

    exogenous = np.column_stack([weather.to_numpy(float), calendar])
    data = CommunityData(
        phase=phase,
        building_ids=tuple(names),
        non_shiftable_load_kwh=np.column_stack(loads),
        solar_generation_kwh=np.column_stack(solar),
        price_per_kwh=pricing.iloc[:, 0].to_numpy(float),
        carbon_kg_per_kwh=carbon.iloc[:, 0].to_numpy(float),
        exogenous=exogenous,
        batteries=tuple(batteries),
    )
    for field in ("non_shiftable_load_kwh", "solar_generation_kwh", "price_per_kwh", "carbon_kg_per_kwh", "exogenous"):
        if not np.all(np.isfinite(getattr(data, field))):
            raise DatasetError(f"{field}: phase {phase} data has non-finite values")
    return data
