"""The site: its configuration file, its hourly metering, and the site data devices do not give.

Pure core (no ROS). Hourly energies come from the devices' energy counters read at each hour
boundary: hour k-1 = counters at k minus counters at k-1, so nothing is lost between control
ticks. What the meters cannot tell (tariff, carbon intensity for the next Hp steps, weather and
calendar for the forecaster) comes from :class:`SiteData`: the site folder's data (or a CityLearn
phase's), and the site's live providers where it has them.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import pandas as pd
import yaml

from ems_site.data import (
    CALENDAR_COLUMNS,
    EXOGENOUS_COLUMNS,
    PREDICTION_HOURS,
    WEATHER_VARIABLES,
    CommunityData,
    calendar,
)
from ems_site.providers import (
    WEATHER_COLUMNS,
    FilePrices,
    ProvidedForecasts,
    ProvidedPrices,
    ProviderError,
)

from .devices import Endpoint, SerialEndpoint, parse_endpoint
from .registers import RegisterMap, load_register_map
from .sunspec import SunSpecConfig, parse_device_config

# a battery's commissioning keys, beside its device keys
RATINGS = ("max_charge_kw", "max_discharge_kw", "efficiency")


def _device_keys(d: dict) -> dict:
    return {k: v for k, v in d.items() if k not in RATINGS}


class SiteConfigError(ValueError):
    """A site file that cannot be used; the message names the field."""


@dataclasses.dataclass(frozen=True)
class DeviceConfig:
    """One device of a building: where it answers, and its register map (a vendor device) or
    its SunSpec options (a SunSpec device: the models are discovered).
    """

    endpoint: Endpoint | SerialEndpoint
    register_map: RegisterMap | None
    sunspec: SunSpecConfig | None = None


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
                fail(field, "expected a mapping with host, port, unit_id[, register_map]")
            if "register_map" not in d:  # a SunSpec device: {host, port, unit_id} or serial
                try:
                    cfg = parse_device_config(_device_keys(d), kind, field)
                except ValueError as exc:
                    raise SiteConfigError(f"{path}: {exc}") from exc
                devices[kind] = DeviceConfig(cfg.endpoint, None, cfg)
                continue
            try:
                endpoint = parse_endpoint(_device_keys(d), field)
            except ValueError as exc:
                raise SiteConfigError(f"{path}: {exc}") from exc
            if not isinstance(d.get("register_map"), str):
                fail(f"{field}.register_map", "expected a file name (relative to the site file)")
            regmap = load_register_map(path.parent / d["register_map"])
            if regmap.model != kind:
                fail(
                    f"{field}.register_map",
                    f"{d['register_map']} is a {regmap.model} map, not a {kind} map",
                )
            devices[kind] = DeviceConfig(endpoint, regmap)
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


WEATHER_OF_PROVIDER = dict(zip(WEATHER_COLUMNS, WEATHER_VARIABLES))  # provider -> exogenous


class SiteData:
    """What the devices cannot tell, by step: tariff, carbon, weather and calendar.

    Step k is row k of the site's data (a site folder, or a CityLearn phase). Past the end of the
    data (a live site running beyond its files) a row repeats the data's last whole week, the
    same local weekday and time, and the calendar columns are computed from the step's own time.
    Live providers (``ems_site.providers`` fallback cores), where the site has them, serve the
    import prices and the weather forecasts instead; what they say about a fallback is kept in
    ``events`` for the node to publish.
    """

    def __init__(
        self,
        data: CommunityData,
        price_horizon: int,
        prices: ProvidedPrices | None = None,
        forecasts: ProvidedForecasts | None = None,
    ):
        if price_horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {price_horizon}")
        self.data = data
        self.price_horizon = price_horizon
        self.exogenous_names = EXOGENOUS_COLUMNS
        self.price_provider, self.forecast_provider = prices, forecasts
        self.events: list[tuple[str, str]] = []  # (kind, text): EventKind values
        self._last_kind: dict[str, str] = {}
        self._served_price: dict[int, float] = {}  # step -> the import price served for it
        n = data.n_steps
        self._week = min(n, round(7 * 24 / data.step_hours))
        self._wrapped_said = False

    # -- where a step is in the data -----------------------------------------------------------
    def row(self, step: int) -> int:
        """The data row serving ``step``: itself, or past the end the last week's same time."""
        n = self.data.n_steps
        if 0 <= step < n:
            return step
        if step >= n and not self._wrapped_said:
            self._wrapped_said = True
            self.events.append(
                (
                    "status",
                    f"step {step} is past the site data's end (step {n - 1}): tariff, carbon and "
                    "weather files repeat their last week from here",
                )
            )
        return n - self._week + (step - n) % self._week if step >= n else step % n

    def _rows(self, step: int, count: int) -> np.ndarray:
        return np.array([self.row(k) for k in range(step, step + count)])

    def step_time(self, step: int) -> pd.Timestamp | None:
        """The UTC start of ``step`` (None when the data have no timestamps)."""
        stamps = self.data.timestamps
        if stamps is None:
            return None
        return stamps[0] + pd.Timedelta(minutes=self.data.step_minutes) * step

    # -- what the observation carries ----------------------------------------------------------
    def prices(self, step: int) -> np.ndarray:
        """The import tariff of the ``price_horizon`` steps from ``step`` on."""
        values = self.data.price_per_kwh[self._rows(step, self.price_horizon)]
        start = self.step_time(step)
        if self.price_provider is not None and start is not None:
            end = start + pd.Timedelta(minutes=self.data.step_minutes) * self.price_horizon
            served = self._ask("prices", lambda: self.price_provider.prices(start, end))
            if served is not None and len(served) == self.price_horizon:
                values = served["import_per_kwh"].to_numpy(float)
        self._served_price[step] = float(values[0])
        self._served_price.pop(step - 2, None)
        return values

    def carbon(self, step: int) -> np.ndarray:
        """The carbon intensity of the ``price_horizon`` steps from ``step`` on."""
        return self.data.carbon_kg_per_kwh[self._rows(step, self.price_horizon)]

    def previous_price(self, step: int) -> float:
        """The import tariff of the step before ``step`` (as served then, where it was)."""
        if step - 1 in self._served_price:
            return self._served_price[step - 1]
        return float(self.data.price_per_kwh[self.row(step - 1)])

    def previous_carbon(self, step: int) -> float:
        """The carbon intensity of the step before ``step``."""
        return float(self.data.carbon_kg_per_kwh[self.row(step - 1)])

    def exogenous(self, step: int) -> np.ndarray:
        """Row step-1: the last row published by the start of ``step``."""
        row = self.data.exogenous[self.row(step - 1)].copy()
        when = self.step_time(step - 1)
        if when is None:
            return row
        names = list(self.exogenous_names)
        if step - 1 >= self.data.n_steps:  # past the data: the calendar of the step's own time
            cal = calendar(pd.DatetimeIndex([when]), self.data.time_zone)[0]
            for j, name in enumerate(CALENDAR_COLUMNS):
                row[names.index(name)] = cal[j]
        if self.forecast_provider is not None:
            forecast = self._ask("weather", lambda: self.forecast_provider.forecast(when))
            if forecast is not None:
                self._apply_forecast(row, names, forecast, when)
        return row

    def _apply_forecast(self, row, names, forecast: pd.DataFrame, when: pd.Timestamp) -> None:
        """The 6/12/24 h columns from a provider's forecast: its latest target at or before
        ``when + h`` (within the hour before), the row's own value where it has none.
        """
        targets = forecast.index.tz_convert("UTC")
        for h in PREDICTION_HOURS:
            wanted = when + pd.Timedelta(hours=h)
            pos = targets.searchsorted(wanted, side="right") - 1
            if pos < 0 or wanted - targets[pos] >= pd.Timedelta(hours=1):
                continue
            for column, variable in WEATHER_OF_PROVIDER.items():
                value = float(forecast[column].iloc[pos])
                if np.isfinite(value):
                    row[names.index(f"{variable}_predicted_{h}h")] = value

    def _ask(self, what: str, call):
        """A provider's values; a fallback or a failure becomes an event (on change of kind)."""
        try:
            values, event = call()
            kind, text = event.kind.value, event.line()
        except ProviderError as exc:  # nothing the provider or its secondary can serve
            values, kind = None, "FAILED"
            text = f"{what}: {exc}; the site's files serve"
        if kind != self._last_kind.get(what):
            if kind != "OK" or what in self._last_kind:
                self.events.append(("provider_fallback" if kind != "OK" else "status", text))
            self._last_kind[what] = kind
        return values

    def take_events(self) -> list[tuple[str, str]]:
        """The (kind, text) notes since the last call."""
        events, self.events = self.events, []
        return events


def file_prices(data: CommunityData) -> FilePrices | None:
    """The site's own tariff as a price provider (the secondary behind a live one)."""
    if data.timestamps is None:
        return None
    export = data.export_price_per_kwh
    frame = pd.DataFrame(
        {
            "import_per_kwh": data.price_per_kwh,
            "export_per_kwh": np.zeros(data.n_steps) if export is None else export,
        },
        index=data.timestamps,
    )
    return FilePrices(frame, data.step_minutes, name="site tariff")
