"""The site: its configuration file, its hourly metering, and the site data devices do not give.

Pure core (no ROS). Hourly energies come from the devices' energy counters read at each hour
boundary: hour k-1 = counters at k minus counters at k-1, so nothing is lost between control
ticks. What the meters cannot tell (tariff, carbon intensity for the next Hp hours, weather and
calendar for the forecaster) comes from :class:`SiteData`, here the CityLearn phase data.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import yaml

from ems_sim.dataset import EXOGENOUS_COLUMNS, CommunityData

from .devices import Endpoint
from .registers import RegisterMap, load_register_map


class SiteConfigError(ValueError):
    """A site file that cannot be used; the message names the field."""


@dataclasses.dataclass(frozen=True)
class DeviceConfig:
    """One device of a building: where it answers and its register map."""

    endpoint: Endpoint
    register_map: RegisterMap


@dataclasses.dataclass(frozen=True)
class BuildingConfig:
    """One building of the site file: its meter, its battery and the battery's ratings."""

    building_id: str
    meter: DeviceConfig
    battery: DeviceConfig
    max_charge_kw: float
    max_discharge_kw: float
    efficiency: float  # the battery's nominal round-trip efficiency (reported to the optimiser)


def load_site(path: str | pathlib.Path) -> list[BuildingConfig]:
    """Read and check a site file; SiteConfigError names the field."""
    path = pathlib.Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SiteConfigError(f"{path}: cannot read site file: {exc}") from exc

    def fail(field, why):
        raise SiteConfigError(f"{path}: {field}: {why}")

    if (
        not isinstance(doc, dict)
        or not isinstance(doc.get("buildings"), list)
        or not doc["buildings"]
    ):
        fail("buildings", "expected a non-empty list of buildings")
    out = []
    for i, b in enumerate(doc["buildings"]):
        where = f"buildings[{i}]"
        if not isinstance(b, dict) or not isinstance(b.get("id"), str):
            fail(f"{where}.id", "expected a building id string, e.g. Building_11")
        devices = {}
        for kind in ("meter", "battery"):
            d = b.get(kind)
            field = f"{where}.{kind}"
            if not isinstance(d, dict):
                fail(field, "expected a mapping with host, port, unit_id, register_map")
            if not isinstance(d.get("host"), str):
                fail(f"{field}.host", f"expected a host name or address, got {d.get('host')!r}")
            for key, hi in (("port", 65535), ("unit_id", 255)):
                if not isinstance(d.get(key), int) or not 0 < d[key] <= hi:
                    fail(f"{field}.{key}", f"expected an integer 1..{hi}, got {d.get(key)!r}")
            if not isinstance(d.get("register_map"), str):
                fail(f"{field}.register_map", "expected a file name (relative to the site file)")
            regmap = load_register_map(path.parent / d["register_map"])
            if regmap.model != kind:
                fail(
                    f"{field}.register_map",
                    f"{d['register_map']} is a {regmap.model} map, not a {kind} map",
                )
            devices[kind] = DeviceConfig(Endpoint(d["host"], d["port"], d["unit_id"]), regmap)
        battery = b["battery"]
        numbers = {}
        for key, default, lo, hi in (
            ("max_charge_kw", None, 0, math.inf),
            ("max_discharge_kw", None, 0, math.inf),
            ("efficiency", 0.9, 0, 1),
        ):
            value = battery.get(key, default)
            if (
                not isinstance(value, (int, float))
                or isinstance(value, bool)
                or not lo < value <= hi
            ):
                fail(f"{where}.battery.{key}", f"expected a number in ({lo}, {hi}], got {value!r}")
            numbers[key] = float(value)
        out.append(BuildingConfig(b["id"], devices["meter"], devices["battery"], **numbers))
    ids = [b.building_id for b in out]
    if len(set(ids)) != len(ids):
        fail("buildings", f"duplicate building ids in {ids}")
    return out


@dataclasses.dataclass(frozen=True)
class HourValues:
    """One building's hour k-1 as the observation of hour k reports it (kWh; kW for the rating)."""

    non_shiftable_load_kwh: float
    solar_generation_kwh: float
    battery_energy_kwh: float
    net_consumption_kwh: float
    soc_kwh: float
    capacity_kwh: float
    nominal_power_kw: float


ENERGY_FIELDS = (
    "non_shiftable_load_kwh",
    "solar_generation_kwh",
    "battery_energy_kwh",
    "net_consumption_kwh",
)
STATE_FIELDS = ("soc_kwh", "capacity_kwh", "nominal_power_kw")
COUNTERS = ("import_energy", "export_energy", "pv_energy", "charge_energy", "discharge_energy")


def battery_state(battery: dict) -> tuple[float, float, float]:
    """(SOC kWh, current capacity kWh, power rating kW) from a decoded battery reading."""
    capacity = battery["capacity"] * battery.get("state_of_health", 100.0) / 100.0
    return battery["soc"] * capacity / 100.0, capacity, battery["max_charge_power"]


class HourMeter:
    """One building's hourly energies from the counters read at each hour boundary.

    ``close_hour(k, meter, battery)`` takes the decoded readings at the start of hour k (None when
    a device could not be read) and returns hour k-1's values, the fields it had to hold from the
    last good hour (stale), and (event kind, text) notes. After an outage the first good difference
    spans several hours and is reported as their mean. A counter that goes backwards (a reset) is
    rejected.
    """

    def __init__(self):
        self.baseline: tuple[int, np.ndarray] | None = None
        self.last: HourValues | None = None

    def close_hour(self, step: int, meter: dict | None, battery: dict | None):
        """Take the readings at the start of hour ``step``: (hour values, stale fields, notes)."""
        notes: list[tuple[str, str]] = []
        counters = None
        if meter is not None and battery is not None:
            counters = np.array([meter[c] if c in meter else battery[c] for c in COUNTERS])
        energies = None
        if counters is not None and self.baseline is not None:
            hours = step - self.baseline[0]
            delta = counters - self.baseline[1]
            if np.any(delta < 0):
                bad = [c for c, d in zip(COUNTERS, delta) if d < 0]
                notes.append(
                    (
                        "register_rejected",
                        f"counter {', '.join(bad)} went backwards (device reset?): "
                        "hour not measured",
                    )
                )
            else:
                imp, exp, pv, ch, dis = delta / hours
                net, battery_kwh = imp - exp, ch - dis
                energies = {
                    "non_shiftable_load_kwh": net - battery_kwh + pv,
                    "solar_generation_kwh": pv,
                    "battery_energy_kwh": battery_kwh,
                    "net_consumption_kwh": net,
                }
                if hours > 1:
                    notes.append(
                        (
                            "status",
                            f"energies are the mean of the {hours} hours "
                            "since the last good reading",
                        )
                    )
        if counters is not None:
            self.baseline = (step, counters)
        state = None if battery is None else dict(zip(STATE_FIELDS, battery_state(battery)))
        stale = []
        if energies is None:
            if self.last is None:
                return None, [], notes
            energies = {f: getattr(self.last, f) for f in ENERGY_FIELDS}
            stale += ENERGY_FIELDS
        if state is None:
            if self.last is None:
                return None, [], notes
            state = {f: getattr(self.last, f) for f in STATE_FIELDS}
            stale += STATE_FIELDS
        self.last = HourValues(**energies, **state)
        return self.last, stale, notes


class SiteData:
    """Tariff, carbon intensity, weather and calendar by hour of the data (hour of year = step,
    wrapping).
    """

    def __init__(self, data: CommunityData, price_horizon: int):
        if price_horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {price_horizon}")
        self.data = data
        self.price_horizon = price_horizon
        self.exogenous_names = EXOGENOUS_COLUMNS

    def _hours(self, step: int, n: int) -> np.ndarray:
        return np.arange(step, step + n) % self.data.n_hours

    def prices(self, step: int) -> np.ndarray:
        """The tariff of the ``price_horizon`` hours from ``step`` on."""
        return self.data.price_per_kwh[self._hours(step, self.price_horizon)]

    def carbon(self, step: int) -> np.ndarray:
        """The carbon intensity of the ``price_horizon`` hours from ``step`` on."""
        return self.data.carbon_kg_per_kwh[self._hours(step, self.price_horizon)]

    def previous_price(self, step: int) -> float:
        """The tariff of the hour before ``step``."""
        return float(self.data.price_per_kwh[(step - 1) % self.data.n_hours])

    def previous_carbon(self, step: int) -> float:
        """The carbon intensity of the hour before ``step``."""
        return float(self.data.carbon_kg_per_kwh[(step - 1) % self.data.n_hours])

    def exogenous(self, step: int) -> np.ndarray:
        """Row step-1: the last row published by the start of hour ``step``."""
        return self.data.exogenous[(step - 1) % self.data.n_hours].copy()
