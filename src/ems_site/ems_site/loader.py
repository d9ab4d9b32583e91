"""A site folder -> :class:`~ems_site.data.CommunityData` on the site's grid of steps.

Each series file is read and checked the same way (``read_series``): a ``timestamp`` column of
ISO 8601 times with their UTC offset (a time without one is read in the site's zone, and one
that DST repeats or skips there is an error), strictly increasing, on the declared step, numeric
known columns. Gaps (missing rows, empty cells) of up to ``max_gap_steps`` are filled by linear
interpolation and flagged; a longer gap is an error naming the file and rows. The span is the
steps every series covers.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re
from typing import Callable

import numpy as np
import pandas as pd

from . import format as site_format
from .data import (
    CALENDAR_COLUMNS,
    EXOGENOUS_COLUMNS,
    PREDICTION_HOURS,
    WEATHER_VARIABLES,
    BatterySpec,
    CommunityData,
    SiteError,
    calendar,
)
from .tariff import prices

WEATHER_FILE_COLUMNS = {  # the site file's column -> the exogenous variable
    "temperature_c": "outdoor_dry_bulb_temperature",
    "relative_humidity_pct": "outdoor_relative_humidity",
    "diffuse_irradiance_w_m2": "diffuse_solar_irradiance",
    "direct_irradiance_w_m2": "direct_solar_irradiance",
}
HISTORY_COLUMNS = (
    "load_kwh",
    "pv_kwh",
    "net_kwh",
    "import_kwh",
    "export_kwh",
    "battery_kwh",
    "soc",
)
NON_NEGATIVE = {"load_kwh", "pv_kwh", "import_kwh", "export_kwh", "kg_per_kwh"}
_OFFSET = re.compile(r"(?:Z|[+-]\d\d(?::?\d\d)?)$")


@dataclasses.dataclass
class Notes:
    """What the loader filled, fell back on or noticed: ``ems site check`` prints it."""

    filled: list[str] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class Series:
    """One series file on the site's grid: values [T, columns] and the filled mask."""

    file: str
    index: pd.DatetimeIndex  # UTC interval starts
    values: pd.DataFrame
    filled: np.ndarray  # [T] bool


def read_frame(folder: pathlib.Path, name: str) -> pd.DataFrame:
    """A CSV or Parquet file of the site folder, as a frame."""
    path = folder / name
    try:
        if path.suffix.lower() == ".parquet":
            frame = pd.read_parquet(path)
        else:
            frame = pd.read_csv(path)
    except FileNotFoundError:
        raise SiteError(f"{name}: no such file in {folder}") from None
    except ImportError as exc:  # pragma: no cover - set-up error
        raise SiteError(f"{name}: cannot read Parquet ({exc})") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise SiteError(f"{name}: cannot read it as CSV/Parquet ({exc})") from None
    if frame.empty:
        raise SiteError(f"{name}: no rows")
    return frame


def parse_times(frame: pd.DataFrame, file: str, column: str, time_zone: str) -> pd.DatetimeIndex:
    """A column of times as UTC; the message names the file, row and column of a bad one."""
    if column not in frame.columns:
        raise SiteError(f"{file}: column {column!r} is missing")
    raw = frame[column]
    if isinstance(raw.dtype, pd.DatetimeTZDtype):
        return pd.DatetimeIndex(raw).tz_convert("UTC")
    if pd.api.types.is_datetime64_dtype(raw.dtype):
        naive = pd.DatetimeIndex(raw)
    else:
        text = raw.astype(str).str.strip()
        has_offset = text.str.contains(_OFFSET)
        try:
            if has_offset.all():
                return pd.DatetimeIndex(pd.to_datetime(text, format="ISO8601", utc=True))
            if has_offset.any():
                row = int(np.flatnonzero(~has_offset.to_numpy())[0])
                pd.to_datetime(text.iloc[[row]], format="ISO8601")  # not a time at all?
                raise SiteError(
                    f"{file}: row {row + 2}, column {column!r}: {text.iloc[row]!r} has no UTC "
                    "offset while other rows have one"
                )
            naive = pd.DatetimeIndex(pd.to_datetime(text, format="ISO8601"))
        except (ValueError, TypeError) as exc:
            if isinstance(exc, SiteError):
                raise
            bad = pd.to_datetime(text, format="ISO8601", errors="coerce", utc=True).isna()
            row = int(np.flatnonzero(bad.to_numpy())[0]) if bad.any() else 0
            raise SiteError(
                f"{file}: row {row + 2}, column {column!r}: {text.iloc[row]!r} is not an "
                "ISO 8601 time"
            ) from None
    try:
        return naive.tz_localize(time_zone, ambiguous="raise", nonexistent="raise").tz_convert(
            "UTC"
        )
    except Exception:  # pytz/zoneinfo raise their own AmbiguousTimeError/NonExistentTimeError
        local = naive.tz_localize(time_zone, ambiguous="NaT", nonexistent="NaT")
        row = int(np.flatnonzero(local.isna())[0])
        raise SiteError(
            f"{file}: row {row + 2}, column {column!r}: {naive[row]} is repeated or skipped by "
            f"the daylight-saving change in {time_zone}; write its UTC offset"
        ) from None


def read_series(
    frame: pd.DataFrame,
    file: str,
    spec: site_format.SiteSpec,
    known: tuple[str, ...],
    notes: Notes,
) -> Series:
    """Check one series frame and put it on the site's grid (gaps filled, or an error)."""
    index = parse_times(frame, file, "timestamp", spec.time_zone)
    unknown = [c for c in frame.columns if c != "timestamp" and c not in known]
    if unknown:
        raise SiteError(f"{file}: unknown column {unknown[0]!r} (known: {', '.join(known)})")
    columns = [c for c in known if c in frame.columns]
    if not columns:
        raise SiteError(f"{file}: no data column (expected some of {', '.join(known)})")
    step = pd.Timedelta(minutes=spec.step_minutes)
    diffs = index[1:] - index[:-1]
    for bad, what in (
        (diffs == pd.Timedelta(0), "repeats the time of the row before"),
        (diffs < pd.Timedelta(0), "is earlier than the row before"),
    ):
        if bad.any():
            row = int(np.flatnonzero(bad)[0]) + 1
            raise SiteError(
                f"{file}: row {row + 2}, column 'timestamp': {frame['timestamp'].iloc[row]} "
                f"{what} (times must increase strictly)"
            )
    off = (index - index[0]) % step != pd.Timedelta(0)
    if off.any():
        row = int(np.flatnonzero(off)[0])
        raise SiteError(
            f"{file}: row {row + 2}, column 'timestamp': {frame['timestamp'].iloc[row]} is off "
            f"the site's {spec.step_minutes}-minute grid (step_minutes in site.yaml)"
        )
    values = {}
    for c in columns:
        numeric = pd.to_numeric(frame[c], errors="coerce")
        arr = numeric.to_numpy(float)
        rows = np.flatnonzero(np.isnan(arr))
        if rows.size:  # an empty cell is a gap; text is an error
            raw = frame[c].iloc[rows]
            text = raw[raw.notna()].astype(str).str.strip()
            text = text[(text != "") & ~text.str.lower().isin(["nan", "none", "null"])]
            if len(text):
                row = int(frame.index.get_loc(text.index[0]))
                raise SiteError(
                    f"{file}: row {row + 2}, column {c!r}: {text.iloc[0]!r} is not a number"
                )
        if np.isinf(arr).any():
            row = int(np.flatnonzero(np.isinf(arr))[0])
            raise SiteError(f"{file}: row {row + 2}, column {c!r}: infinite")
        if c in NON_NEGATIVE and np.nanmin(arr, initial=0.0) < 0:
            row = int(np.flatnonzero(arr < 0)[0])
            raise SiteError(
                f"{file}: row {row + 2}, column {c!r}: {arr[row]!r} is negative, which this "
                "quantity cannot be (wrong sign convention?)"
            )
        values[c] = arr
    grid = pd.date_range(index[0], index[-1], freq=step)
    table = pd.DataFrame(values, index=index).reindex(grid)
    filled = table.isna().to_numpy().any(axis=1)
    if filled.any():
        _check_gaps(table, file, spec, index)
        table = table.interpolate(method="linear", limit_area="inside")
        n = int(filled.sum())
        notes.filled.append(
            f"{file}: {n} step{'s' * (n != 1)} filled by linear interpolation "
            f"(first at {grid[np.flatnonzero(filled)[0]].tz_convert(spec.time_zone)})"
        )
    if table.isna().to_numpy().any():  # an empty cell in the first or last row
        row = int(np.flatnonzero(table.isna().to_numpy().any(axis=1))[0])
        raise SiteError(f"{file}: the {'first' if row == 0 else 'last'} row has an empty cell")
    return Series(file, grid, table, filled)


def _check_gaps(table, file, spec, index) -> None:
    """SiteError for the first gap longer than ``max_gap_steps``, naming its span and file row."""
    for column in table.columns:
        gap = table[column].isna().to_numpy()
        edges = np.flatnonzero(np.diff(np.r_[0, gap.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a > spec.max_gap_steps:
                start = table.index[a].tz_convert(spec.time_zone)
                end = table.index[b - 1].tz_convert(spec.time_zone)
                before = int(index.searchsorted(table.index[a])) + 1  # the file's row after it
                raise SiteError(
                    f"{file}: column {column!r}: a gap of {b - a} steps from {start} to {end} "
                    f"(before file row {before + 1}) is longer than max_gap_steps "
                    f"({spec.max_gap_steps}); fill it or shorten the site's span"
                )


def _weather_predictions(obs: Series, forecasts: pd.DataFrame | None, spec, grid, notes):
    """The ``*_predicted_{6,12,24}h`` columns at each step: the value for ``start + h`` of the
    newest forecast issued at or before the step's start, its latest target at or before that
    time; the observation itself (persistence) where no forecast reaches.
    """
    out = {}
    observed = obs.values.reindex(grid)
    if forecasts is None:
        for v in WEATHER_VARIABLES:
            for h in PREDICTION_HOURS:
                out[f"{v}_predicted_{h}h"] = observed[v].to_numpy(float)
        notes.warnings.append(
            "weather: no forecasts file: the forecaster reads persistence (the latest "
            "observation) as the 6/12/24 h weather forecast"
        )
        return out
    # times in whole seconds: (issue rank, target) packs into one sortable int64 key
    issue = forecasts["issue"].to_numpy("datetime64[s]").astype(np.int64)
    target = forecasts["target"].to_numpy("datetime64[s]").astype(np.int64)
    order = np.lexsort((target, issue))
    issue, target = issue[order], target[order]
    vals = forecasts[list(WEATHER_VARIABLES)].to_numpy(float)[order]
    issues = np.unique(issue)
    rank = np.searchsorted(issues, issue)
    base = target.min()
    span = int(target.max() - base) + 1
    key = rank.astype(np.int64) * span + (target - base)
    starts = grid.to_numpy("datetime64[s]").astype(np.int64)
    latest = np.searchsorted(issues, starts, side="right") - 1  # newest issue <= start
    fallback = 0
    for h in PREDICTION_HOURS:
        wanted = starts + h * 3600
        ok = (latest >= 0) & (wanted >= base) & (wanted - base < span)
        want_key = np.where(ok, latest, 0).astype(np.int64) * span + np.clip(
            wanted - base, 0, span - 1
        )
        pos = np.searchsorted(key, want_key, side="right") - 1
        valid = ok & (pos >= 0)
        pos = np.clip(pos, 0, None)
        valid &= rank[pos] == latest  # a target of the same issue
        valid &= wanted - target[pos] < 3600  # within the hour before it
        fallback += int((~valid).sum())
        for j, v in enumerate(WEATHER_VARIABLES):
            out[f"{v}_predicted_{h}h"] = np.where(valid, vals[pos, j], observed[v].to_numpy(float))
    if fallback:
        notes.warnings.append(
            f"{spec.weather_forecasts}: {fallback} of {3 * len(grid)} step-leads had no "
            "forecast issued in time; the observation serves (persistence)"
        )
    return out


def _history(series: Series, building: site_format.Building, spec, notes):
    """A building's (load, pv) kWh per step from whichever meter columns it has."""
    t = series.values
    file = series.file
    if "load_kwh" in t:
        load = t["load_kwh"].to_numpy(float)
        pv = t["pv_kwh"].to_numpy(float) if "pv_kwh" in t else np.zeros(len(t))
        if "net_kwh" in t or "import_kwh" in t:
            raise SiteError(f"{file}: give load_kwh (with pv_kwh) or net/import meter columns")
    else:
        if "net_kwh" in t:
            net = t["net_kwh"].to_numpy(float)
        elif "import_kwh" in t and "export_kwh" in t:
            net = t["import_kwh"].to_numpy(float) - t["export_kwh"].to_numpy(float)
        else:
            raise SiteError(
                f"{file}: needs load_kwh, net_kwh, or import_kwh and export_kwh columns"
            )
        if "battery_kwh" in t:  # the battery that ran while this was metered: take it out
            net = net - t["battery_kwh"].to_numpy(float)
        pv = t["pv_kwh"].to_numpy(float) if "pv_kwh" in t else np.zeros(len(t))
        load = net + pv
    if building.check_units:
        _check_units(file, building, spec, load, pv)
    return load, pv


def _check_units(file, building, spec, load, pv):
    """Catch W/Wh written where kWh per step belongs, from the building's ratings."""
    step_h = spec.step_hours
    if building.pv_kw > 0 and pv.size and pv.max() > 1.5 * building.pv_kw * step_h:
        per = "per step " if step_h != 1 else ""
        hint = (
            "in Wh rather than kWh"
            if pv.max() / 1000 <= 1.5 * building.pv_kw * step_h
            else "more than the PV rating allows"
        )
        raise SiteError(
            f"{file}: column 'pv_kwh': max {pv.max():g} kWh {per}is {hint} "
            f"(pv.nominal_power_kw {building.pv_kw:g} x {step_h:g} h); set check_units: false "
            "for this building if the data is right"
        )
    rating = max(building.battery.nominal_power_kw, building.pv_kw)
    level = float(np.median(np.abs(load))) / step_h if load.size else 0.0
    if level > 200 * rating:
        raise SiteError(
            f"{file}: the median load is {level:g} kW, over 200 x the building's largest "
            f"rating ({rating:g} kW): is it in W or Wh rather than kWh? (set check_units: false "
            "for this building if the data is right)"
        )


def assemble(
    spec: site_format.SiteSpec,
    frame_of: Callable[[str], pd.DataFrame],
    buildings=None,
    notes: Notes | None = None,
) -> CommunityData:
    """The site's CommunityData; ``frame_of(name)`` gives each series file's frame."""
    notes = notes if notes is not None else Notes()
    chosen = list(spec.buildings)
    if buildings is not None:
        ids = [b.id for b in spec.buildings]
        names = [_match(str(b), ids) for b in buildings]
        missing = [str(b) for b, n in zip(buildings, names) if n is None]
        if missing:
            raise SiteError(
                f"buildings: {', '.join(missing)} not in site {spec.name!r} (it has "
                f"{', '.join(ids)})"
            )
        if not names:
            raise SiteError("buildings: empty selection")
        chosen = [spec.buildings[ids.index(n)] for n in names]
    histories = [
        read_series(frame_of(b.history), b.history, spec, HISTORY_COLUMNS, notes) for b in chosen
    ]
    weather = read_series(
        frame_of(spec.weather_observations).rename(columns=WEATHER_FILE_COLUMNS),
        spec.weather_observations,
        spec,
        WEATHER_VARIABLES,
        notes,
    )
    missing = [v for v in WEATHER_VARIABLES if v not in weather.values]
    if missing:
        inverse = {v: k for k, v in WEATHER_FILE_COLUMNS.items()}
        raise SiteError(f"{spec.weather_observations}: column {inverse[missing[0]]!r} is missing")
    carbon = None
    if spec.carbon_file:
        carbon = read_series(
            frame_of(spec.carbon_file), spec.carbon_file, spec, ("kg_per_kwh",), notes
        )
    tariff = None
    if spec.tariff.kind == "series":
        tariff = read_series(
            frame_of(spec.tariff.file),
            spec.tariff.file,
            spec,
            ("import_per_kwh", "export_per_kwh"),
            notes,
        )
        if "import_per_kwh" not in tariff.values:
            raise SiteError(f"{spec.tariff.file}: column 'import_per_kwh' is missing")
    spans = [s for s in (*histories, weather, carbon, tariff) if s is not None]
    start = max(s.index[0] for s in spans)
    end = min(s.index[-1] for s in spans)
    if end <= start:
        raise SiteError(
            "site: the series share no common time span: "
            + ", ".join(f"{s.file} {s.index[0]} .. {s.index[-1]}" for s in spans)
        )
    grid = pd.date_range(start, end, freq=pd.Timedelta(minutes=spec.step_minutes))
    for s in spans:
        if len(s.index) != len(grid):
            notes.warnings.append(
                f"{s.file}: {len(s.index) - len(grid)} step(s) outside the span every series "
                "covers are not used"
            )
    loads, pvs, filled = [], [], []
    for b, s in zip(chosen, histories):
        load, pv = _history(_on(s, grid), b, spec, notes)
        loads.append(load)
        pvs.append(pv)
        filled.append(pd.Series(s.filled, index=s.index).reindex(grid).to_numpy(bool))
    forecasts = None
    if spec.weather_forecasts:
        forecasts = _read_forecasts(frame_of(spec.weather_forecasts), spec)
    predicted = _weather_predictions(weather, forecasts, spec, grid, notes)
    observed = _on(weather, grid).values
    columns = {v: observed[v].to_numpy(float) for v in WEATHER_VARIABLES} | predicted
    cal = calendar(grid, spec.time_zone, spec.holidays)
    exogenous = np.column_stack(
        [columns[c] for c in EXOGENOUS_COLUMNS[: -len(CALENDAR_COLUMNS)]] + [cal]
    )
    if tariff is not None:
        t = _on(tariff, grid).values
        price = t["import_per_kwh"].to_numpy(float)
        export = t["export_per_kwh"].to_numpy(float) if "export_per_kwh" in t else None
    else:
        price, export = prices(spec.tariff, grid, spec.time_zone, spec.holidays)
    if carbon is not None:
        carbon_kg = _on(carbon, grid).values["kg_per_kwh"].to_numpy(float)
    else:
        carbon_kg = np.full(len(grid), float(spec.carbon_kg_per_kwh))
    filled_mask = np.column_stack(filled)
    return CommunityData(
        phase=spec.name,
        building_ids=tuple(b.id for b in chosen),
        non_shiftable_load_kwh=np.column_stack(loads),
        solar_generation_kwh=np.column_stack(pvs),
        price_per_kwh=price,
        carbon_kg_per_kwh=carbon_kg,
        exogenous=exogenous,
        batteries=tuple(BatterySpec(**dataclasses.asdict(b.battery)) for b in chosen),
        step_minutes=spec.step_minutes,
        time_zone=spec.time_zone,
        timestamps=grid,
        export_price_per_kwh=export,
        filled=filled_mask if filled_mask.any() else None,
        kpi_windows=spec.kpi_windows,
    )


def _match(name: str, ids: list[str]) -> str | None:
    """A building named by its id, or by CityLearn's number ('11' for 'Building_11')."""
    if name in ids:
        return name
    alias = f"Building_{name}"
    return alias if alias in ids else None


def _on(series: Series, grid: pd.DatetimeIndex) -> Series:
    if len(series.index) == len(grid) and series.index[0] == grid[0]:
        return series
    mask = (series.index >= grid[0]) & (series.index <= grid[-1])
    return Series(series.file, grid, series.values.loc[mask], series.filled[mask])


def _read_forecasts(frame: pd.DataFrame, spec) -> pd.DataFrame:
    file = spec.weather_forecasts
    frame = frame.rename(columns=WEATHER_FILE_COLUMNS)
    known = ("issue_time", "target_time", *WEATHER_VARIABLES)
    unknown = [c for c in frame.columns if c not in known]
    if unknown:
        inverse = {v: k for k, v in WEATHER_FILE_COLUMNS.items()}
        names = ["issue_time", "target_time", *(inverse[v] for v in WEATHER_VARIABLES)]
        raise SiteError(f"{file}: unknown column {unknown[0]!r} (known: {', '.join(names)})")
    out = pd.DataFrame(
        {
            "issue": parse_times(frame, file, "issue_time", spec.time_zone),
            "target": parse_times(frame, file, "target_time", spec.time_zone),
        }
    )
    for v in WEATHER_VARIABLES:
        if v not in frame.columns:
            inverse = {w: k for k, w in WEATHER_FILE_COLUMNS.items()}
            raise SiteError(f"{file}: column {inverse[v]!r} is missing")
        values = pd.to_numeric(frame[v], errors="coerce").to_numpy(float)
        if not np.isfinite(values).all():
            row = int(np.flatnonzero(~np.isfinite(values))[0])
            raise SiteError(
                f"{file}: row {row + 2}, column {v!r}: {frame[v].iloc[row]!r} is not a finite "
                "number"
            )
        out[v] = values
    early = (out["target"] < out["issue"]).to_numpy()
    if early.any():
        row = int(np.flatnonzero(early)[0])
        raise SiteError(f"{file}: row {row + 2}: target_time is before issue_time")
    return out


def load_site(folder, buildings=None, notes: Notes | None = None) -> CommunityData:
    """Read, check and assemble a site folder."""
    spec = site_format.read(folder)
    return assemble(spec, lambda name: read_frame(spec.folder, name), buildings, notes)
