"""CityLearn dataset folders (schema.json + building, weather, pricing and carbon CSVs) as sites.

The one module that reads CityLearn's files (docs/design.md section 2). ``read_dataset`` turns a
folder into a site in memory, its ``site.yaml`` and its series frames; ``load_phase`` assembles
a 2022 challenge phase through the site loader, the same path a site folder takes; ``write_site``
is ``ems site import-citylearn``. What CityLearn files leave unsaid has a documented default
(docs/site-format.md): the start time is inferred from the Month, Hour and Day Type columns, the
time zone is UTC (the files' clock has no daylight-saving jumps), and a dataset without a
pricing file needs ``price_per_kwh``.
"""

from __future__ import annotations

import calendar as _calendar
import dataclasses
import datetime
import importlib.resources
import json
import pathlib
from typing import Sequence

import numpy as np
import pandas as pd

from . import format as site_format
from .data import WEATHER_VARIABLES, CommunityData, SiteError
from .loader import WEATHER_FILE_COLUMNS, assemble

PHASES = ("1", "2", "3", "all")


def building_name(building: str | int) -> str:
    """'11', 11 or 'Building_11' -> 'Building_11'."""
    text = str(building).strip()
    return text if text.startswith("Building_") else f"Building_{text}"


def _phase_folder(phase: str, root=None):
    phase = str(phase).strip()
    if phase not in PHASES:
        raise SiteError(
            f"phase: unknown CityLearn 2022 phase {phase!r}; choose one of {', '.join(PHASES)}"
        )
    if root is not None:
        return pathlib.Path(root) / f"citylearn_challenge_2022_phase_{phase}"
    try:
        root = importlib.resources.files("citylearn") / "data"
    except ModuleNotFoundError as exc:  # pragma: no cover - set-up error
        raise SiteError("citylearn 1.8.0 is not installed (scripts/setup.sh installs it)") from exc
    return root / f"citylearn_challenge_2022_phase_{phase}"


def _read_schema(folder) -> dict:
    try:
        schema = json.loads((folder / "schema.json").read_text())
    except FileNotFoundError:
        raise SiteError(f"schema.json: no such file in {folder}") from None
    except (
        OSError,
        UnicodeDecodeError,
        ValueError,
    ) as exc:  # json.JSONDecodeError is a ValueError
        raise SiteError(f"schema.json: cannot read it as JSON ({exc})") from None
    if not isinstance(schema, dict) or not isinstance(schema.get("buildings"), dict):
        raise SiteError("schema.json: needs a 'buildings' mapping")
    return schema


def _read_csv(folder, file) -> pd.DataFrame:
    if not isinstance(file, str) or not file:
        raise SiteError(f"schema.json: a building's data file name is {file!r}")
    try:
        frame = pd.read_csv(folder / file)
    except FileNotFoundError:
        raise SiteError(f"{file}: no such file in {folder}") from None
    except (
        OSError,
        UnicodeDecodeError,
        ValueError,
    ) as exc:  # pandas' parser and empty-data errors are ValueErrors
        raise SiteError(f"{file}: cannot read it as CSV ({exc})") from None
    if frame.empty:
        raise SiteError(f"{file}: no rows")
    return frame


def _column(
    frame: pd.DataFrame, file: str, column: str, minimum: float | None = None
) -> np.ndarray:
    """One numeric column, every value checked."""
    if column not in frame.columns:
        raise SiteError(f"{file}: column {column!r} is missing")
    values = pd.to_numeric(frame[column], errors="coerce").to_numpy(float)
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise SiteError(
            f"{file}: column {column!r}, row {row + 1}: {frame[column].iloc[row]!r} "
            "is not a finite number"
        )
    if minimum is not None and np.any(values < minimum):
        row = int(np.flatnonzero(values < minimum)[0])
        raise SiteError(
            f"{file}: column {column!r}, row {row + 1}: {values[row]!r} is below {minimum:g} "
            f"(wrong units or sign?)"
        )
    return values


def _battery(name: str, entry: dict) -> site_format.Battery:
    where = f"schema.json: {name}.electrical_storage.attributes"
    storage = entry.get("electrical_storage")
    attrs = storage.get("attributes") if isinstance(storage, dict) else None
    if not isinstance(attrs, dict):
        raise SiteError(f"{where}: missing (every building needs its battery)")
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
            raise SiteError(f"{where}.{key}: missing")
        raw = attrs.get(key, default)
        try:
            value = float(raw)
        except (TypeError, ValueError):
            raise SiteError(f"{where}.{key}: {raw!r} is not a number") from None
        if (
            not np.isfinite(value)
            or (value <= 0 if positive else value < 0)
            or (key == "efficiency" and value > 1)
        ):
            bound = "in (0, 1]" if key == "efficiency" else "> 0" if positive else ">= 0"
            raise SiteError(f"{where}.{key}: {raw!r} must be finite and {bound}")
        values[key] = value
    return site_format.Battery(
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


def infer_start(month, hour, day_type, latest_year: int = 2022) -> tuple[pd.Timestamp, list[str]]:
    """The first row's start (naive local time) and the holidays, from CityLearn's calendar
    columns: the latest year <= ``latest_year`` whose dates give the rows' Month, Hour (1..24 for
    the hour starting at 0..23) and Day Type (1 Monday .. 7 Sunday; 8, a holiday, is not
    checked). SiteError if no year from 1970 on fits: pass the start explicitly.
    """
    month, hour, day_type = (np.asarray(a, float) for a in (month, hour, day_type))
    m0, h0 = int(month[0]), int(hour[0])
    if not (1 <= m0 <= 12 and 1 <= h0 <= 24):
        raise SiteError(f"Month/Hour: first row ({m0}, {h0}) is not a calendar time")
    head = min(len(month), 24 * 9)
    for year in range(latest_year, 1969, -1):
        for day in range(1, _calendar.monthrange(year, m0)[1] + 1):
            start = pd.Timestamp(datetime.datetime(year, m0, day, h0 - 1))
            for n in (head, len(month)):
                times = pd.date_range(start, periods=n, freq="h")
                dow = (times.day_of_week + 1).to_numpy(float)
                ok = (
                    np.array_equal(times.month.to_numpy(float), month[:n])
                    and np.array_equal((times.hour + 1).to_numpy(float), hour[:n])
                    and np.array_equal(dow[day_type[:n] != 8], day_type[:n][day_type[:n] != 8])
                )
                if not ok:
                    break
            else:
                holidays = sorted({str(d) for d in times[day_type == 8].date})
                return start, holidays
    raise SiteError(
        "Month/Hour/Day Type: no year from 1970 to "
        f"{latest_year} has these dates (an hourly file with daylight-saving jumps?); "
        "pass --start"
    )


@dataclasses.dataclass(frozen=True)
class ImportedSite:
    """A CityLearn dataset as a site: its spec and its series frames by file name."""

    spec: site_format.SiteSpec
    frames: dict

    def assemble(self, buildings=None) -> CommunityData:
        """The site's CommunityData, through the site loader."""
        return assemble(self.spec, self.frames.__getitem__, buildings)

    def days(self, first: int, n: int) -> "ImportedSite":
        """Only days ``first`` .. ``first + n - 1`` of the site (counted from its first step)."""
        start = None
        frames = {}
        for name, frame in self.frames.items():
            column = "timestamp" if "timestamp" in frame else "issue_time"
            times = pd.DatetimeIndex(frame[column])
            if start is None:
                start = times[0]
            begin = start + pd.Timedelta(days=first)
            keep = (times >= begin) & (times < begin + pd.Timedelta(days=n))
            if not keep.any():
                raise SiteError(f"--days: the site has no day {first} .. {first + n - 1}")
            frames[name] = frame[keep].reset_index(drop=True)
        return ImportedSite(self.spec, frames)

    def at_step(self, minutes: int) -> "ImportedSite":
        """The same site at a finer step: each hour's energy split evenly over its steps (its
        power held), weather observations interpolated in time, prices and carbon held; the
        weather forecasts stay as issued. CityLearn's data is hourly, so this is how it serves
        a 15- or 30-minute site.
        """
        if minutes not in site_format.STEP_MINUTES or 60 % minutes or minutes > 60:
            raise SiteError(f"--step-minutes: {minutes}; choose one of {site_format.STEP_MINUTES}")
        k = 60 // minutes
        if k == 1:
            return self
        frames = {}
        for name, frame in self.frames.items():
            if "timestamp" not in frame:
                frames[name] = frame
                continue
            times = pd.DatetimeIndex(frame["timestamp"])
            fine = pd.date_range(
                times[0], times[-1] + pd.Timedelta(minutes=minutes * (k - 1)), freq=f"{minutes}min"
            )
            hourly = frame.set_index(times).drop(columns=["timestamp"])
            held = hourly.reindex(fine, method="ffill")
            if name == "weather.csv":
                held = hourly.reindex(fine).interpolate(method="time").ffill()
            for c in ("load_kwh", "pv_kwh"):
                if c in held:
                    held[c] = held[c] / k
            frames[name] = held.rename_axis("timestamp").reset_index()
        spec = dataclasses.replace(self.spec, step_minutes=minutes)
        return ImportedSite(spec, frames)


def read_dataset(
    folder,
    name: str | None = None,
    buildings: Sequence[str | int] | None = None,
    start: str | None = None,
    time_zone: str = "UTC",
    price_per_kwh: float | None = None,
    carbon_kg_per_kwh: float | None = None,
) -> ImportedSite:
    """A CityLearn dataset folder as a site in memory.

    ``start``: the first row's start (ISO 8601; default inferred, see ``infer_start``), read in
    ``time_zone``. ``price_per_kwh``/``carbon_kg_per_kwh``: a flat price / carbon intensity
    where the dataset has no pricing / carbon file (or to override it).
    """
    folder = pathlib.Path(str(folder))
    schema = _read_schema(folder)
    entries = {
        n: b
        for n, b in schema["buildings"].items()
        if isinstance(b, dict) and b.get("include", True)
    }
    names = list(entries) if buildings is None else [building_name(b) for b in buildings]
    unknown = [n for n in names if n not in entries]
    if unknown:
        raise SiteError(
            f"buildings: {', '.join(unknown)} not in {name or folder.name} "
            f"(it has {', '.join(entries)})"
        )
    if not names:
        raise SiteError("buildings: empty selection")
    first = entries[names[0]]
    for key in ("weather",):
        if key not in first:
            raise SiteError(f"schema.json: {names[0]}.{key} (its data file) is missing")
    files = {k: first.get(k) for k in ("weather", "pricing", "carbon_intensity")}
    weather = _read_csv(folder, files["weather"])
    # the 2020 and 2021 datasets name humidity "Outdoor Relative Humidity [%]"
    weather = weather.rename(columns=lambda c: c.replace("Outdoor Relative", "Relative"))
    for c in CSV_WEATHER_COLUMNS:
        _column(weather, files["weather"], c)
    weather_values = weather[list(CSV_WEATHER_COLUMNS)].to_numpy(float)
    lengths = {files["weather"]: len(weather_values)}
    price = carbon = None
    if price_per_kwh is None:
        if not files["pricing"]:
            raise SiteError(
                f"schema.json: {names[0]}.pricing: this dataset has no pricing file; "
                "give a flat price (--price-per-kwh)"
            )
        price = _column(
            _read_csv(folder, files["pricing"]), files["pricing"], PRICE_COLUMN, minimum=0.0
        )
        lengths[files["pricing"]] = len(price)
    if carbon_kg_per_kwh is None:
        if not files["carbon_intensity"]:
            raise SiteError(
                f"schema.json: {names[0]}.carbon_intensity: this dataset has no carbon file; "
                "give a flat intensity (--carbon-kg-per-kwh)"
            )
        carbon = _column(
            _read_csv(folder, files["carbon_intensity"]),
            files["carbon_intensity"],
            CARBON_COLUMN,
            minimum=0.0,
        )
        lengths[files["carbon_intensity"]] = len(carbon)

    sims, buildings_out, calendar_cols = {}, [], None
    for bname in names:
        entry = entries[bname]
        file = entry.get("energy_simulation")
        sim = _read_csv(folder, file)
        lengths[file] = len(sim)
        load = _column(sim, file, LOAD_COLUMN, minimum=0.0)
        try:
            pv_kw = float(entry["pv"]["attributes"]["nominal_power"]) if entry.get("pv") else 0.0
        except (KeyError, TypeError, ValueError):
            raise SiteError(
                f"schema.json: {bname}.pv.attributes.nominal_power is missing or not a number"
            ) from None
        if not np.isfinite(pv_kw) or pv_kw < 0:
            raise SiteError(
                f"schema.json: {bname}.pv.attributes.nominal_power: {pv_kw} must be >= 0"
            )
        # CityLearn's PV.get_generation: nominal power [kW] * inverter AC power per kW [W/kW]
        # / 1000.
        pv = pv_kw * _column(sim, file, SOLAR_COLUMN, minimum=0.0) / 1000.0
        battery = _battery(bname, entry)
        if calendar_cols is None:
            calendar_cols = [_column(sim, file, c) for c in SIM_CALENDAR_COLUMNS]
        sims[bname] = (file, load, pv)
        # CityLearn's PV rating stays out of the unit check: its generation per kW is the
        # inverter's, not bounded by the rating the way a site's meter is
        buildings_out.append(
            site_format.Building(bname, battery, pv_kw, f"buildings/{bname}.csv", False)
        )
    if len(set(lengths.values())) > 1:  # a gap: rows missing from one file would shift hours
        expected = max(lengths.values())
        short = ", ".join(f"{f} ({n})" for f, n in lengths.items() if n != expected)
        raise SiteError(
            f"{short}: fewer rows than the other files ({expected}): "
            "every file needs the same hours"
        )
    n = len(weather_values)
    holidays: list[str] = []
    if start is None:
        begin, holidays = infer_start(*calendar_cols[:3])
    else:
        try:
            begin = pd.Timestamp(start)
        except ValueError:
            raise SiteError(f"start: {start!r} is not an ISO 8601 time") from None
        day_type = calendar_cols[2]
        times = pd.date_range(begin, periods=n, freq="h")
        holidays = sorted({str(d) for d in times[day_type == 8].date})
    if begin.tzinfo is None:
        try:
            begin = begin.tz_localize(time_zone)
        except Exception as exc:
            raise SiteError(f"time_zone: {time_zone!r}: {exc}") from None
    times = pd.date_range(begin.tz_convert("UTC"), periods=n, freq="h")
    frames = {}
    for bname, (file, load, pv) in sims.items():
        frames[f"buildings/{bname}.csv"] = pd.DataFrame(
            {"timestamp": times, "load_kwh": load, "pv_kwh": pv}
        )
    observed = {
        "timestamp": times,
        **{
            site: weather_values[:, CSV_WEATHER_COLUMNS.index(_CSV_OF[var])]
            for site, var in WEATHER_FILE_COLUMNS.items()
        },
    }
    frames["weather.csv"] = pd.DataFrame(observed)
    issued = []
    for h in (6, 12, 24):
        issued.append(
            pd.DataFrame(
                {
                    "issue_time": times,
                    "target_time": times + pd.Timedelta(hours=h),
                    **{
                        site: weather_values[:, CSV_WEATHER_COLUMNS.index(_CSV_OF[(var, h)])]
                        for site, var in WEATHER_FILE_COLUMNS.items()
                    },
                }
            )
        )
    frames["weather_forecasts.csv"] = (
        pd.concat(issued).sort_values(["issue_time", "target_time"], kind="stable")
    ).reset_index(drop=True)
    if price is not None:
        frames["tariff.csv"] = pd.DataFrame({"timestamp": times, "import_per_kwh": price})
        tariff = site_format.Tariff("series", file="tariff.csv")
    else:
        tariff = site_format.Tariff("flat", float(price_per_kwh), 0.0)
    if carbon is not None:
        frames["carbon.csv"] = pd.DataFrame({"timestamp": times, "kg_per_kwh": carbon})
    spec = site_format.SiteSpec(
        name=name or folder.name,
        time_zone=time_zone,
        step_minutes=60,
        buildings=tuple(buildings_out),
        tariff=tariff,
        carbon_file="carbon.csv" if carbon is not None else "",
        carbon_kg_per_kwh=None if carbon is not None else float(carbon_kg_per_kwh),
        weather_observations="weather.csv",
        weather_forecasts="weather_forecasts.csv",
        holidays=tuple(holidays),
        max_gap_steps=0,
        currency="USD",
        kpi_windows="blocks",
        forecaster="global",
        folder=folder,
    )
    return ImportedSite(spec, frames)


_CSV_OF = {  # the exogenous variable (and forecast lead) -> CityLearn's weather.csv column
    "outdoor_dry_bulb_temperature": "Outdoor Drybulb Temperature [C]",
    "outdoor_relative_humidity": "Relative Humidity [%]",
    "diffuse_solar_irradiance": "Diffuse Solar Radiation [W/m2]",
    "direct_solar_irradiance": "Direct Solar Radiation [W/m2]",
    **{
        (v, h): f"{h}h Prediction {label}"
        for v, label in (
            ("outdoor_dry_bulb_temperature", "Outdoor Drybulb Temperature [C]"),
            ("outdoor_relative_humidity", "Relative Humidity [%]"),
            ("diffuse_solar_irradiance", "Diffuse Solar Radiation [W/m2]"),
            ("direct_solar_irradiance", "Direct Solar Radiation [W/m2]"),
        )
        for h in (6, 12, 24)
    },
}
assert all(v in WEATHER_VARIABLES for v in WEATHER_FILE_COLUMNS.values())


def load_phase(
    phase: str | int = "3", buildings: Sequence[str | int] | None = None, root=None
) -> CommunityData:
    """A CityLearn 2022 phase, through the site path (``read_dataset`` then the site loader).

    ``buildings`` selects ids of that phase (default: all included); ``root``: a folder holding
    ``citylearn_challenge_2022_phase_{phase}`` (default: the citylearn package's data).
    """
    phase = str(phase).strip()
    folder = _phase_folder(phase, root)
    try:
        site = read_dataset(folder, name=phase, buildings=buildings)
    except SiteError as exc:
        text = str(exc)
        raise SiteError(text.replace(f"not in {phase} (", f"not in phase {phase} (")) from None
    return site.assemble()


def write_site(site: ImportedSite, out) -> pathlib.Path:
    """Write ``site`` as a site folder (site.yaml and its CSVs); returns the folder."""
    out = pathlib.Path(out)
    if out.exists() and any(out.iterdir()):
        raise SiteError(f"--out: {out} exists and is not empty")
    (out / "buildings").mkdir(parents=True, exist_ok=True)
    for name, frame in site.frames.items():
        frame = frame.copy()
        for c in frame.columns:
            if isinstance(frame[c].dtype, pd.DatetimeTZDtype):
                frame[c] = (
                    frame[c]
                    .dt.strftime("%Y-%m-%dT%H:%M:%S%z")
                    .str.replace(r"(\d\d)(\d\d)$", r"\1:\2", regex=True)
                )
        frame.to_csv(out / name, index=False)
    (out / "site.yaml").write_text(site_format.to_yaml(site.spec))
    return out
