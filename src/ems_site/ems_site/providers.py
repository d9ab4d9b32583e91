"""Site prices and weather forecasts: file providers, live providers and a fallback core.

Every series is a pandas DataFrame indexed by a tz-aware DatetimeIndex of interval starts.

* `PriceProvider.prices(start, end)`: columns `import_per_kwh`, `export_per_kwh` (currency per
  kWh, negative allowed), one row per site step covering [start, end).
* `WeatherForecastProvider.forecast(issue_time)`: indexed by target time, columns
  `temperature_c`, `relative_humidity_pct`, `diffuse_irradiance_w_m2`,
  `direct_irradiance_w_m2`: the latest forecast available at `issue_time`.

`FilePrices` / `FileWeatherForecasts` serve already-loaded frames (the default);
`EntsoePrices` (entsoe-py) and `OpenMeteoForecasts` (requests) ask live services.
`ProvidedPrices` / `ProvidedForecasts` ask a primary provider, check its answer, and serve
the last good values or a secondary (file) provider when it fails; each answer comes with a
`ProviderEvent` for the gateway's event topic. No ROS in here.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import threading
from typing import Any, Callable, Mapping, NamedTuple, Protocol, runtime_checkable
from xml.etree import ElementTree

import numpy as np
import pandas as pd
import requests

from .data import PREDICTION_HOURS

PRICE_COLUMNS = ("import_per_kwh", "export_per_kwh")
WEATHER_COLUMNS = (
    "temperature_c",
    "relative_humidity_pct",
    "diffuse_irradiance_w_m2",
    "direct_irradiance_w_m2",
)
# Plausible ranges (inclusive); a value outside is garbage, not a price or a weather.
PRICE_LIMITS = {"import_per_kwh": (-10.0, 10.0), "export_per_kwh": (-10.0, 10.0)}
WEATHER_LIMITS = {
    "temperature_c": (-90.0, 60.0),
    "relative_humidity_pct": (0.0, 100.0),
    "diffuse_irradiance_w_m2": (0.0, 1500.0),
    "direct_irradiance_w_m2": (0.0, 1500.0),
}
OPEN_METEO_URL = "https://api.open-meteo.com/v1/forecast"
# Open-Meteo variable -> our column; the radiation variables are preceding-hour means.
OPEN_METEO_VARIABLES = {
    "temperature_2m": "temperature_c",
    "relative_humidity_2m": "relative_humidity_pct",
    "diffuse_radiation": "diffuse_irradiance_w_m2",
    "direct_radiation": "direct_irradiance_w_m2",
}
_OPEN_METEO_UNITS = {
    "temperature_2m": ("°C",),
    "relative_humidity_2m": ("%",),
    "diffuse_radiation": ("W/m²", "W/m2"),
    "direct_radiation": ("W/m²", "W/m2"),
}
_RADIATION = ("diffuse_radiation", "direct_radiation")
# ENTSO-E's day-ahead resolutions are 15, 30 or 60 minutes: a price holds until the next one,
# for at most this long (a longer silence is a gap, not a price).
_ENTSOE_MAX_HOLD = pd.Timedelta(minutes=60)
_NS_PER_MINUTE = 60 * 10**9


class ProviderError(ValueError):
    """A provider or fallback misconfiguration, or a provider answer that cannot be used."""


@runtime_checkable
class PriceProvider(Protocol):
    """Import and export prices per kWh at the site step."""

    def prices(self, start: pd.Timestamp, end: pd.Timestamp) -> pd.DataFrame:
        """Rows `import_per_kwh`, `export_per_kwh` at each interval start covering [start, end)."""
        ...


@runtime_checkable
class WeatherForecastProvider(Protocol):
    """Weather forecasts by issue time."""

    def forecast(self, issue_time: pd.Timestamp) -> pd.DataFrame:
        """The latest forecast available at `issue_time`, indexed by target time."""
        ...


# --- time helpers ---------------------------------------------------------------------------


def _aware(stamp: Any, what: str) -> pd.Timestamp:
    try:
        ts = pd.Timestamp(stamp)
    except (TypeError, ValueError) as exc:
        raise ProviderError(f"{what} {stamp!r} is not a timestamp") from exc
    if ts is pd.NaT or ts.tzinfo is None:
        raise ProviderError(f"{what} {stamp!r} must be a tz-aware timestamp")
    return ts.as_unit("ns")


def _step(step_minutes: Any) -> pd.Timedelta:
    try:
        minutes = int(step_minutes)
    except (TypeError, ValueError) as exc:
        raise ProviderError(f"step_minutes {step_minutes!r} is not a whole number") from exc
    if minutes != step_minutes or minutes <= 0:
        raise ProviderError(f"step_minutes {step_minutes!r} must be a positive whole number")
    return pd.Timedelta(minutes=minutes)


def step_grid(start: Any, end: Any, step_minutes: int) -> pd.DatetimeIndex:
    """The interval starts at the site step covering [start, end), in start's time zone.

    The first start is `start` floored to the step on the local wall clock (at start's UTC
    offset), so a 60-minute step in UTC+05:30 starts on local whole hours.
    """
    start = _aware(start, "start")
    end = _aware(end, "end").tz_convert(start.tz)
    step = _step(step_minutes)
    if end <= start:
        raise ProviderError(f"window end {end} is not after its start {start}")
    offset_ns = int(start.utcoffset().total_seconds()) * 10**9
    first = start - pd.Timedelta((start.value + offset_ns) % step.value, "ns")
    return pd.date_range(first, end, freq=step, inclusive="left", unit="ns")


def _utc_ns(index: pd.DatetimeIndex) -> np.ndarray:
    return index.tz_convert("UTC").as_unit("ns").asi8


def _hold_to_grid(frame: pd.DataFrame, grid: pd.DatetimeIndex, max_hold: pd.Timedelta):
    """Values on the step grid: each row holds until the next one (at most `max_hold`).

    A finer source (15-minute prices at a 60-minute step) is averaged over the step (time
    weighted); a coarser one (60-minute prices at a 15-minute step) is repeated. Steps the
    source does not fully cover are left out; a NaN inside a step makes that step NaN.
    """
    columns = list(frame.columns)
    empty = pd.DataFrame({c: pd.Series(dtype=float) for c in columns}, index=grid[:0])
    if frame.empty or len(grid) == 0:
        return empty
    step_ns = int(pd.Timedelta(grid.freq).value)
    hold_ns = int(max_hold.value)
    g0 = int(grid[0].value)
    g_end = g0 + step_ns * len(grid)
    frame = frame.sort_index()
    frame = frame[~frame.index.duplicated(keep="last")]
    t = _utc_ns(frame.index)
    dur = np.empty_like(t)
    dur[:-1] = t[1:] - t[:-1]
    dur[-1] = dur[-2] if len(t) > 1 else min(step_ns, hold_ns)
    dur = np.minimum(dur, hold_ns)
    keep = (t + dur > g0) & (t < g_end)
    frame, t, dur = frame[keep], t[keep], dur[keep]
    if len(t) == 0:
        return empty
    fine = int(np.gcd.reduce(np.concatenate([dur, [step_ns], np.abs(t - g0)])))
    if fine < _NS_PER_MINUTE:
        raise ProviderError("timestamps are not on whole minutes; cannot put them on the step")
    reps = dur // fine
    total = int(reps.sum())
    first_of_row = np.repeat(np.cumsum(reps) - reps, reps)
    starts = np.repeat(t, reps) + (np.arange(total) - first_of_row) * fine
    bins = (starts - g0) // step_ns
    inside = (bins >= 0) & (bins < len(grid))
    bins = bins[inside]
    counts = np.bincount(bins, minlength=len(grid))
    full = counts == step_ns // fine
    values = {}
    for column in columns:
        weights = np.repeat(frame[column].to_numpy(dtype=float), reps)[inside]
        sums = np.bincount(bins, weights=weights, minlength=len(grid))
        values[column] = sums / np.maximum(counts, 1)
    return pd.DataFrame(values, index=grid)[full]


def _infer_hold(index: pd.DatetimeIndex, fallback: pd.Timedelta) -> pd.Timedelta:
    if len(index) < 2:
        return fallback
    gaps = np.diff(np.sort(_utc_ns(index)))
    gaps = gaps[gaps > 0]
    return pd.Timedelta(int(np.median(gaps)), "ns") if len(gaps) else fallback


def _numeric_columns(frame: pd.DataFrame, columns, what: str) -> pd.DataFrame:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ProviderError(f"{what} is missing column(s) {', '.join(missing)}")
    out = {}
    for column in columns:
        try:
            out[column] = pd.to_numeric(frame[column], errors="raise").astype(float)
        except (TypeError, ValueError) as exc:
            raise ProviderError(f"{what} column {column} is not numeric ({exc})") from exc
    return pd.DataFrame(out, index=frame.index)


def _time_index(index: Any, what: str) -> pd.DatetimeIndex:
    if not isinstance(index, pd.DatetimeIndex) or index.tz is None:
        raise ProviderError(f"{what} must be a tz-aware DatetimeIndex")
    return index.as_unit("ns")


# --- file providers -------------------------------------------------------------------------


class FilePrices:
    """Prices from an already-loaded frame (index: interval starts; the two price columns).

    With `step_minutes`, the frame is put on that step (finer rows averaged, coarser ones
    repeated; a row holds until the next one, at most the frame's own median spacing);
    without, its rows in [start, end) are returned as they are.
    """

    def __init__(self, frame: pd.DataFrame, step_minutes: int | None = None, *, name="file"):
        if not isinstance(frame, pd.DataFrame):
            raise ProviderError(f"prices must be a DataFrame, not {type(frame).__name__}")
        index = _time_index(frame.index, "the price frame's index")
        if index.has_duplicates:
            raise ProviderError(
                f"the price frame repeats timestamp {index[index.duplicated()][0]}"
            )
        self._frame = _numeric_columns(frame, PRICE_COLUMNS, "the price frame")
        self._frame.index = index
        self._frame = self._frame.sort_index()
        self._step = None if step_minutes is None else _step(step_minutes)
        self._hold = _infer_hold(index, self._step or pd.Timedelta(minutes=60))
        self.name = name

    def prices(self, start: pd.Timestamp, end: pd.Timestamp) -> pd.DataFrame:
        """The frame's prices covering [start, end) (on the step, when one was given)."""
        start = _aware(start, "start")
        end = _aware(end, "end")
        if self._step is None:
            rows = self._frame[(self._frame.index >= start) & (self._frame.index < end)]
            return rows.tz_convert(start.tz)
        grid = step_grid(start, end, int(self._step / pd.Timedelta(minutes=1)))
        return _hold_to_grid(self._frame, grid, self._hold)


class FileWeatherForecasts:
    """Forecasts from an already-loaded long frame: `issue_time`, `target_time` + the columns."""

    def __init__(self, frame: pd.DataFrame, *, name="file"):
        if not isinstance(frame, pd.DataFrame):
            raise ProviderError(f"forecasts must be a DataFrame, not {type(frame).__name__}")
        for column in ("issue_time", "target_time"):
            if column not in frame.columns:
                raise ProviderError(f"the forecast frame is missing column {column}")
        values = _numeric_columns(frame, WEATHER_COLUMNS, "the forecast frame")
        for column in ("issue_time", "target_time"):
            try:
                stamps = pd.DatetimeIndex(pd.to_datetime(frame[column]))
            except (TypeError, ValueError) as exc:
                raise ProviderError(f"forecast column {column} is not timestamps") from exc
            values[column] = _time_index(stamps, f"forecast column {column}").tz_convert("UTC")
        if values.duplicated(["issue_time", "target_time"]).any():
            raise ProviderError("the forecast frame repeats an (issue_time, target_time) pair")
        self._frame = values.sort_values(["issue_time", "target_time"]).reset_index(drop=True)
        self._issues = pd.DatetimeIndex(self._frame["issue_time"].unique())
        self.name = name

    def forecast(self, issue_time: pd.Timestamp) -> pd.DataFrame:
        """The targets of the latest issue at or before `issue_time`."""
        issue_time = _aware(issue_time, "issue_time")
        issued = self._issues[self._issues <= issue_time]
        if len(issued) == 0:
            raise ProviderError(f"no forecast was issued at or before {issue_time.isoformat()}")
        rows = self._frame[self._frame["issue_time"] == issued[-1]]
        out = rows.set_index("target_time")[list(WEATHER_COLUMNS)]
        out.index = pd.DatetimeIndex(out.index, name=None).tz_convert(issue_time.tz)
        return out


# --- live providers -------------------------------------------------------------------------


class OpenMeteoForecasts:
    """Open-Meteo's forecast API (https://open-meteo.com/en/docs), hourly, asked in UTC.

    Mapping (Open-Meteo hourly variable -> column, target = interval start):
    `temperature_2m` (°C, instant at the hour) -> `temperature_c` at that hour;
    `relative_humidity_2m` (%, instant) -> `relative_humidity_pct` at that hour;
    `diffuse_radiation` / `direct_radiation` (W/m², diffuse and beam irradiance on the
    HORIZONTAL plane, each the mean of the PRECEDING hour) -> `diffuse_irradiance_w_m2` /
    `direct_irradiance_w_m2` at the START of that hour: the value labelled 12:00 is the
    11:00-12:00 mean, served at target 11:00.
    (A model wanting direct NORMAL irradiance needs Open-Meteo's `direct_normal_irradiance`.)
    Rows need all four, so the last hour (no next radiation label) is left out.

    The live API serves its latest model run: `issue_time` only sets the time zone of the
    returned index (the fallback core checks that the targets cover its horizon).
    """

    def __init__(
        self,
        latitude: float,
        longitude: float,
        base_url: str = OPEN_METEO_URL,
        timeout_s: float = 10,
        session: requests.Session | None = None,
        *,
        forecast_days: int | None = None,
        name: str = "open-meteo",
    ):
        if not (isinstance(latitude, (int, float)) and -90 <= latitude <= 90):
            raise ProviderError(f"latitude {latitude!r} is not in -90..90")
        if not (isinstance(longitude, (int, float)) and -180 <= longitude <= 180):
            raise ProviderError(f"longitude {longitude!r} is not in -180..180")
        if not (isinstance(timeout_s, (int, float)) and timeout_s > 0):
            raise ProviderError(f"timeout_s {timeout_s!r} must be a positive number of seconds")
        self.latitude = float(latitude)
        self.longitude = float(longitude)
        self.base_url = base_url
        self.timeout_s = float(timeout_s)
        self.forecast_days = forecast_days
        self.session = session if session is not None else requests.Session()
        self.name = name

    def params(self) -> dict:
        """The query parameters of a forecast request."""
        params = {
            "latitude": self.latitude,
            "longitude": self.longitude,
            "hourly": ",".join(OPEN_METEO_VARIABLES),
            "timezone": "UTC",
        }
        if self.forecast_days is not None:
            params["forecast_days"] = int(self.forecast_days)
        return params

    def forecast(self, issue_time: pd.Timestamp) -> pd.DataFrame:
        """Ask Open-Meteo now; the frame is indexed by target time in issue_time's zone."""
        issue_time = _aware(issue_time, "issue_time")
        response = self.session.get(self.base_url, params=self.params(), timeout=self.timeout_s)
        if response.status_code != 200:
            reason = ""
            try:
                reason = f": {response.json().get('reason', '')}"
            except (ValueError, AttributeError):
                pass
            raise ProviderError(f"Open-Meteo answered HTTP {response.status_code}{reason}")
        if not response.content.strip():
            raise ProviderError("Open-Meteo answered an empty body")
        try:
            body = response.json()
        except ValueError as exc:
            raise ProviderError(f"Open-Meteo's body is not JSON ({exc})") from exc
        return parse_open_meteo(body).tz_convert(issue_time.tz)


def parse_open_meteo(body: Mapping) -> pd.DataFrame:
    """The forecast frame (UTC target times) of an Open-Meteo forecast JSON body."""
    if not isinstance(body, Mapping):
        raise ProviderError(f"Open-Meteo's body is a JSON {type(body).__name__}, not an object")
    if body.get("error"):
        raise ProviderError(f"Open-Meteo reported an error: {body.get('reason', '?')}")
    hourly = body.get("hourly")
    if not isinstance(hourly, Mapping):
        raise ProviderError("Open-Meteo's body has no hourly object")
    units = body.get("hourly_units") or {}
    times = hourly.get("time")
    if not isinstance(times, list) or not times:
        raise ProviderError("Open-Meteo's hourly.time is missing or empty")
    try:
        local = pd.DatetimeIndex(pd.to_datetime(times, format="ISO8601"))
    except (TypeError, ValueError) as exc:
        raise ProviderError(f"Open-Meteo's hourly.time is not ISO 8601 times ({exc})") from exc
    if local.tz is None:
        offset = pd.Timedelta(seconds=float(body.get("utc_offset_seconds") or 0))
        stamps = (local - offset).tz_localize("UTC")
    else:
        stamps = local.tz_convert("UTC")
    stamps = stamps.as_unit("ns")
    columns = {}
    for variable, column in OPEN_METEO_VARIABLES.items():
        values = hourly.get(variable)
        if not isinstance(values, list):
            raise ProviderError(f"Open-Meteo's hourly.{variable} is missing")
        if len(values) != len(stamps):
            raise ProviderError(
                f"Open-Meteo's hourly.{variable} has {len(values)} values for {len(stamps)} times"
            )
        unit = units.get(variable)
        if unit is not None and unit not in _OPEN_METEO_UNITS[variable]:
            raise ProviderError(f"Open-Meteo's hourly.{variable} is in {unit!r}")
        try:
            series = pd.Series([math.nan if v is None else float(v) for v in values], index=stamps)
        except (TypeError, ValueError) as exc:
            raise ProviderError(f"Open-Meteo's hourly.{variable} is not numbers ({exc})") from exc
        if variable in _RADIATION:
            series.index = series.index - pd.Timedelta(hours=1)
        columns[column] = series
    frame = pd.concat(columns, axis=1, join="inner")
    if frame.index.has_duplicates:
        raise ProviderError("Open-Meteo's hourly.time repeats a time")
    return frame.sort_index()[list(WEATHER_COLUMNS)]


class _EntsoeSession(requests.Session):
    """The requests session EntsoePrices gives entsoe-py: another endpoint, and an XML check.

    entsoe-py calls `session.get(url=entsoe.entsoe.URL, ...)` (the module constant, read from
    ENTSOE_ENDPOINT_URL at import, default https://web-api.tp.entsoe.eu/api): with an
    `endpoint`, this session rewrites that URL, so one client talks to another endpoint
    without touching the module. It also refuses a 200 answer that is not well-formed XML:
    entsoe-py's lenient HTML parser would read a truncated document's points and its A03
    forward fill would stretch them over the whole day.
    """

    def __init__(self, endpoint: str | None = None):
        super().__init__()
        self.endpoint = endpoint

    def request(self, method, url, *args, **kwargs):
        """Send the request (to `endpoint` when it was for entsoe-py's URL); check the XML."""
        from entsoe import entsoe as entsoe_module

        official = entsoe_module.URL
        if self.endpoint is not None and isinstance(url, str) and url.startswith(official):
            url = self.endpoint + url[len(official) :]
        response = super().request(method, url, *args, **kwargs)
        body = response.content.strip() if response.status_code == 200 else b""
        if body:
            _check_xml(body)
        return response


def _check_xml(body: bytes) -> None:
    if b"<!DOCTYPE" in body[:4096].upper():
        raise ProviderError("ENTSO-E's answer declares a DOCTYPE (refused)")
    try:
        ElementTree.fromstring(body)
    except ElementTree.ParseError as exc:
        raise ProviderError(f"ENTSO-E's answer is not well-formed XML ({exc})") from exc


class EntsoePrices:
    """Day-ahead spot prices from the ENTSO-E Transparency Platform, through entsoe-py.

    `EntsoePandasClient.query_day_ahead_prices` gives EUR/MWh per market time unit (60
    minutes, 15 since SDAC's 2025-10-01 switch); /1000 makes it per kWh. Then
    `import_per_kwh = spot + import_adder_per_kwh` (grid fees, levies, taxes: the site's
    tariff) and `export_per_kwh = spot * export_factor` (the feed-in share of spot). Both
    are put on the site step: a coarser price repeats, finer ones average (time weighted).
    `endpoint` sends the requests to another URL than entsoe-py's (a mirror, a test server);
    `client` replaces the entsoe-py client altogether (any object with that method).
    """

    def __init__(
        self,
        api_key: str | None,
        area_code: str,
        import_adder_per_kwh: float = 0.0,
        export_factor: float = 1.0,
        *,
        step_minutes: int = 60,
        endpoint: str | None = None,
        timeout_s: float = 10,
        retry_count: int = 1,
        client: Any = None,
        name: str = "entsoe",
    ):
        from entsoe.mappings import lookup_area

        self.area = None
        for code in (area_code, str(area_code).replace("-", "_")):
            try:
                self.area = lookup_area(code)
                break
            except ValueError:
                continue
        if self.area is None:
            raise ProviderError(f"ENTSO-E area {area_code!r} is not a bidding-zone code or EIC")
        for label, value in (
            ("import_adder_per_kwh", import_adder_per_kwh),
            ("export_factor", export_factor),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ProviderError(f"{label} {value!r} must be a finite number")
        self.import_adder_per_kwh = float(import_adder_per_kwh)
        self.export_factor = float(export_factor)
        self.step = _step(step_minutes)
        self.name = name
        if client is None:
            from entsoe import EntsoePandasClient

            if not api_key:
                raise ProviderError("ENTSO-E needs an API key (a security token)")
            if endpoint is not None and not re.match(r"^https?://", endpoint):
                raise ProviderError(f"endpoint {endpoint!r} is not an http(s) URL")
            client = EntsoePandasClient(
                api_key=api_key,
                session=_EntsoeSession(endpoint),
                retry_count=max(1, int(retry_count)),
                retry_delay=0,
                timeout=timeout_s,
            )
        elif endpoint is not None:
            raise ProviderError("give either an entsoe-py client or an endpoint, not both")
        self.client = client

    def prices(self, start: pd.Timestamp, end: pd.Timestamp) -> pd.DataFrame:
        """Ask ENTSO-E for the day-ahead prices covering [start, end) at the site step."""
        from entsoe.exceptions import NoMatchingDataError

        grid = step_grid(start, end, int(self.step / pd.Timedelta(minutes=1)))
        # from one hold earlier: a window starting mid-hour needs that hour's price
        query_start = (grid[0] - _ENTSOE_MAX_HOLD).tz_convert("UTC")
        query_end = (grid[-1] + self.step).tz_convert("UTC")
        try:
            spot = self.client.query_day_ahead_prices(self.area, start=query_start, end=query_end)
        except NoMatchingDataError as exc:
            raise ProviderError(
                f"ENTSO-E has no day-ahead prices for {self.area.name} from "
                f"{query_start.isoformat()} to {query_end.isoformat()}"
            ) from exc
        except ProviderError:
            raise
        except (ValueError, AttributeError, KeyError, TypeError, IndexError) as exc:
            # entsoe-py's parser fails this way on a broken or empty document
            raise ProviderError(
                f"ENTSO-E's day-ahead document is unreadable ({type(exc).__name__}: {exc})"
            ) from exc
        if not isinstance(spot, pd.Series) or len(spot) == 0:
            raise ProviderError("ENTSO-E returned no day-ahead prices")
        index = _time_index(spot.index, "ENTSO-E's price index").tz_convert("UTC")
        per_kwh = pd.to_numeric(pd.Series(spot.to_numpy(), index=index), errors="coerce") / 1000
        frame = pd.DataFrame(
            {
                "import_per_kwh": per_kwh + self.import_adder_per_kwh,
                "export_per_kwh": per_kwh * self.export_factor,
            }
        )
        return _hold_to_grid(frame, grid, _ENTSOE_MAX_HOLD)


# --- checks ---------------------------------------------------------------------------------


def _stamp(ts: pd.Timestamp) -> str:
    return pd.Timestamp(ts).isoformat()


def find_problem(
    frame: Any,
    columns,
    limits: Mapping[str, tuple[float, float]] | None = None,
    required: pd.DatetimeIndex | None = None,
) -> str | None:
    """What is wrong with a provider's answer, in one line naming the field and row, or None.

    Checks: a non-empty DataFrame with a tz-aware, unique DatetimeIndex and the `columns`;
    a row at every `required` timestamp; and, in those rows (all rows when `required` is
    None), finite numbers inside the inclusive `limits`.
    """
    if not isinstance(frame, pd.DataFrame):
        return f"returned a {type(frame).__name__}, not a DataFrame"
    if frame.empty:
        return "returned an empty frame"
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        has = ", ".join(map(str, frame.columns)) or "none"
        return f"missing column(s) {', '.join(missing)} (has: {has})"
    if not isinstance(frame.index, pd.DatetimeIndex) or frame.index.tz is None:
        return "index is not a tz-aware DatetimeIndex"
    if frame.index.has_duplicates:
        return f"repeats timestamp {_stamp(frame.index[frame.index.duplicated()][0])}"
    rows = frame
    if required is not None:
        frame = rows = frame.tz_convert(required.tz)
        absent = required[~required.isin(frame.index)]
        if len(absent):
            return (
                f"does not cover the window: no row at {_stamp(absent[0])} "
                f"({len(absent)} of {len(required)} intervals missing)"
            )
        rows = frame.loc[required]
    for column in columns:
        values = pd.to_numeric(rows[column], errors="coerce")
        bad = values.isna() & rows[column].notna()
        if bad.any():
            at = bad.idxmax()
            return f"{column} is not a number at {_stamp(at)} ({rows[column][at]!r})"
        array = values.to_numpy(dtype=float)
        not_finite = ~np.isfinite(array)
        if not_finite.any():
            i = int(np.argmax(not_finite))
            return f"{column} is {array[i]} at {_stamp(rows.index[i])}"
        low, high = (limits or {}).get(column, (-math.inf, math.inf))
        outside = (array < low) | (array > high)
        if outside.any():
            i = int(np.argmax(outside))
            return (
                f"{column} = {array[i]:g} at {_stamp(rows.index[i])} is outside "
                f"[{low:g}, {high:g}]"
            )
    return None


# --- fallback core --------------------------------------------------------------------------


class EventKind(str, enum.Enum):
    """Where an answer came from."""

    OK = "OK"
    FALLBACK_LAST_GOOD = "FALLBACK_LAST_GOOD"
    FALLBACK_FILE = "FALLBACK_FILE"


@dataclasses.dataclass(frozen=True)
class ProviderEvent:
    """What happened when a fallback core asked its primary provider (for the event topic)."""

    provider: str
    kind: EventKind
    reason: str

    def line(self) -> str:
        """One line for a log or an event message."""
        return f"{self.provider}: {self.kind.value}: {self.reason}"


class Served(NamedTuple):
    """An answer of a fallback core: the values, and the event saying where they came from."""

    values: pd.DataFrame
    event: ProviderEvent


_SECRET = re.compile(r"(?i)(securityToken|apikey|api_key|token)=[^&\s'\"]+")
_QUERY = re.compile(r"\?[^\s)'\"]*")  # a URL's query string: long, and may hold a key
_ERRNO = re.compile(r"\[Errno -?\d+\][^'\")]*")
_REASON_CHARS = 240


def _one_line(text: str, secrets=()) -> str:
    text = _SECRET.sub(r"\1=***", " ".join(str(text).split()))
    for secret in secrets:
        if secret:
            text = text.replace(secret, "***")
    return text if len(text) <= _REASON_CHARS else text[: _REASON_CHARS - 3] + "..."


def _describe(exc: BaseException) -> str:
    if isinstance(exc, requests.HTTPError) and exc.response is not None:
        response = exc.response
        where = response.url.split("?", 1)[0] if response.url else "?"
        return f"HTTP {response.status_code} {response.reason or ''} from {where}".strip()
    if isinstance(exc, (requests.Timeout, TimeoutError)):
        return f"timed out ({type(exc).__name__}: {_QUERY.sub('', str(exc))})"
    if isinstance(exc, requests.ConnectionError):
        request = getattr(exc, "request", None)
        where = f" to {request.url.split('?', 1)[0]}" if getattr(request, "url", None) else ""
        cause = _ERRNO.search(str(exc))
        detail = cause.group(0) if cause else _QUERY.sub("", str(exc))
        return f"connection failed{where} ({detail})"
    if isinstance(exc, ProviderError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


def _name(provider: Any) -> str:
    return str(getattr(provider, "name", None) or type(provider).__name__)


class _Fallback:
    """The shared core: ask, check, remember, fall back. Subclasses say what a window is."""

    columns: tuple = ()

    def __init__(self, primary, secondary, *, limits, deadline_s, name):
        if primary is None:
            raise ProviderError("a fallback needs a primary provider")
        if deadline_s is not None and not (
            isinstance(deadline_s, (int, float)) and deadline_s > 0
        ):
            raise ProviderError(f"deadline_s {deadline_s!r} must be a positive number or None")
        self.primary = primary
        self.secondary = secondary
        self.limits = dict(limits)
        self.deadline_s = deadline_s
        self.name = name or _name(primary)
        self._secrets = tuple(
            s for s in (getattr(primary, "api_key", None), getattr(primary, "apikey", None)) if s
        )
        self._busy: threading.Thread | None = None
        self._lock = threading.Lock()

    def _call(self, method: Callable, *args):
        """Call the primary, within the deadline when one is set (in a worker thread)."""
        if self.deadline_s is None:
            return method(*args)
        if self._busy is not None and self._busy.is_alive():
            raise TimeoutError(
                f"still busy with an earlier call that passed its {self.deadline_s:g} s deadline"
            )
        box: dict = {}

        def run():
            try:
                box["value"] = method(*args)
            except BaseException as exc:  # handed to the caller below
                box["error"] = exc

        worker = threading.Thread(target=run, name=f"{self.name}-provider", daemon=True)
        worker.start()
        worker.join(self.deadline_s)
        if worker.is_alive():
            self._busy = worker
            raise TimeoutError(f"no answer within the {self.deadline_s:g} s deadline")
        if "error" in box:
            raise box["error"]
        return box["value"]

    def _serve(self, ask_primary, ask_secondary, required, select, remember, last_good):
        with self._lock:
            try:
                frame = self._call(ask_primary)
                problem = find_problem(frame, self.columns, self.limits, required)
            except Exception as exc:  # any provider failure is an event, never a crash
                frame, problem = None, _describe(exc)
            if problem is None:
                values = select(frame)
                remember(frame)
                event = ProviderEvent(self.name, EventKind.OK, f"{len(values)} rows")
                return Served(values, event)
            problem = _one_line(problem, self._secrets)
            kept, why_not = last_good()
            if kept is not None:
                reason = _one_line(f"{problem}; serving the last good values", self._secrets)
                return Served(kept, ProviderEvent(self.name, EventKind.FALLBACK_LAST_GOOD, reason))
            if self.secondary is None:
                raise ProviderError(
                    f"{self.name} failed ({problem}), {why_not}, and no secondary provider "
                    "is configured"
                )
            secondary = _name(self.secondary)
            try:
                values = ask_secondary()
                bad = find_problem(values, self.columns, self.limits, required)
            except Exception as exc:
                bad = _describe(exc)
            if bad is not None:
                raise ProviderError(
                    f"{self.name} failed ({problem}) and the secondary provider {secondary} "
                    f"cannot stand in: {_one_line(bad)}"
                )
            reason = _one_line(f"{problem}; {why_not}; serving {secondary}", self._secrets)
            return Served(
                select(values), ProviderEvent(self.name, EventKind.FALLBACK_FILE, reason)
            )


class ProvidedPrices(_Fallback):
    """Prices from a primary provider, else the last good prices, else a secondary (file).

    `prices(start, end)` returns `Served(values, event)`: the rows at every site step in
    [start, end) and a `ProviderEvent`. Good primary rows are kept (up to `keep` of them,
    the newest) and serve later windows they fully cover. Provider failures never raise;
    a `ProviderError` means a misconfiguration (no secondary and nothing kept, or a
    secondary that cannot cover the window either). `deadline_s` bounds a primary call's
    wall time (it then runs in a worker thread; a call still running is not repeated).
    """

    columns = PRICE_COLUMNS

    def __init__(
        self,
        primary: PriceProvider,
        secondary: PriceProvider | None = None,
        *,
        step_minutes: int,
        limits: Mapping[str, tuple[float, float]] = PRICE_LIMITS,
        deadline_s: float | None = None,
        keep: int = 4 * 24 * 14,
        name: str | None = None,
    ):
        super().__init__(primary, secondary, limits=limits, deadline_s=deadline_s, name=name)
        self.step_minutes = int(_step(step_minutes) / pd.Timedelta(minutes=1))
        self.keep = int(keep)
        self._kept = pd.DataFrame({c: pd.Series(dtype=float) for c in PRICE_COLUMNS})

    def prices(self, start: pd.Timestamp, end: pd.Timestamp) -> Served:
        """The prices covering [start, end) and where they came from."""
        grid = step_grid(start, end, self.step_minutes)
        start, end = grid[0], _aware(end, "end")

        def select(frame):
            return frame.tz_convert(grid.tz).loc[grid, list(PRICE_COLUMNS)].astype(float)

        def remember(frame):
            kept = select(frame).tz_convert("UTC")
            if len(self._kept):
                kept = pd.concat([self._kept[~self._kept.index.isin(kept.index)], kept])
            self._kept = kept.sort_index().iloc[-self.keep :]

        def last_good():
            if len(self._kept) and grid.isin(self._kept.index.tz_convert(grid.tz)).all():
                return self._kept.tz_convert(grid.tz).loc[grid], ""
            return None, "no last good prices cover the window"

        return self._serve(
            lambda: self.primary.prices(start, end),
            lambda: self.secondary.prices(start, end),
            grid,
            select,
            remember,
            last_good,
        )


class ProvidedForecasts(_Fallback):
    """Forecasts from a primary provider, else the last good forecast, else a secondary (file).

    `forecast(issue_time)` returns `Served(values, event)`: the targets in
    [issue_time floored to `step_minutes`, + `horizon_h`), which must include every
    `step_minutes` step of that window, and a `ProviderEvent`. The last good forecast serves
    when it covers the window and was asked at most `max_last_good_age_h` hours earlier
    (None: any age). Same never-raise rules and `deadline_s` as `ProvidedPrices`.
    """

    columns = WEATHER_COLUMNS

    def __init__(
        self,
        primary: WeatherForecastProvider,
        secondary: WeatherForecastProvider | None = None,
        *,
        horizon_h: float = 24,
        step_minutes: int = 60,
        max_last_good_age_h: float | None = 24,
        limits: Mapping[str, tuple[float, float]] = WEATHER_LIMITS,
        deadline_s: float | None = None,
        name: str | None = None,
    ):
        super().__init__(primary, secondary, limits=limits, deadline_s=deadline_s, name=name)
        if not (isinstance(horizon_h, (int, float)) and horizon_h > 0):
            raise ProviderError(f"horizon_h {horizon_h!r} must be a positive number of hours")
        self.horizon = pd.Timedelta(hours=horizon_h)
        self.step_minutes = int(_step(step_minutes) / pd.Timedelta(minutes=1))
        self.max_age = (
            None if max_last_good_age_h is None else pd.Timedelta(hours=max_last_good_age_h)
        )
        self._kept: pd.DataFrame | None = None
        self._kept_at: pd.Timestamp | None = None

    def forecast(self, issue_time: pd.Timestamp) -> Served:
        """The forecast covering the horizon from `issue_time`, and where it came from."""
        issue_time = _aware(issue_time, "issue_time")
        grid = step_grid(issue_time, issue_time + self.horizon, self.step_minutes)
        lo, hi = grid[0], issue_time + self.horizon

        def select(frame):
            index = frame.index.tz_convert(issue_time.tz)
            rows = frame[(index >= lo) & (index < hi)][list(WEATHER_COLUMNS)].astype(float)
            return rows.tz_convert(issue_time.tz)

        def remember(frame):
            # the whole forecast: later issue times may still find their horizon in it
            self._kept = frame[list(WEATHER_COLUMNS)].astype(float)
            self._kept_at = issue_time

        def last_good():
            if self._kept is None:
                return None, "no last good forecast"
            age = issue_time - self._kept_at
            if self.max_age is not None and age > self.max_age:
                return None, f"the last good forecast is {age} old"
            if find_problem(self._kept, WEATHER_COLUMNS, self.limits, grid) is not None:
                return None, "the last good forecast does not cover the horizon"
            return select(self._kept), ""

        return self._serve(
            lambda: self.primary.forecast(issue_time),
            lambda: self.secondary.forecast(issue_time),
            grid,
            select,
            remember,
            last_good,
        )


# --- a site's providers ---------------------------------------------------------------------


def for_site(spec, secondary_prices: PriceProvider | None = None, environ=None):
    """(ProvidedPrices or None, ProvidedForecasts or None) for the live services ``spec`` (a
    ``format.SiteSpec``) names; ``secondary_prices`` (the site's own tariff) stands in when the
    live prices fail. ProviderError names the option that cannot be used.
    """
    import os

    environ = os.environ if environ is None else environ
    prices = forecasts = None
    entry = spec.provider("prices")
    if entry is not None:  # the only price service so far: entsoe
        key_env = entry.option("api_key_env", "ENTSOE_API_KEY")
        key = environ.get(key_env, "")
        if not key:
            raise ProviderError(
                f"providers.prices: the ENTSO-E API key is read from ${key_env}, which is unset"
            )
        live = EntsoePrices(
            key,
            entry.option("area"),
            entry.option("import_adder_per_kwh", 0.0),
            entry.option("export_factor", 1.0),
            step_minutes=spec.step_minutes,
            endpoint=entry.option("endpoint"),
            timeout_s=entry.option("timeout_s", 10.0),
        )
        prices = ProvidedPrices(
            live,
            secondary_prices,
            step_minutes=spec.step_minutes,
            deadline_s=entry.option("deadline_s", 15.0),
        )
    entry = spec.provider("weather_forecasts")
    if entry is not None:  # the only weather service so far: open-meteo
        live = OpenMeteoForecasts(
            entry.option("latitude"),
            entry.option("longitude"),
            entry.option("url", OPEN_METEO_URL),
            entry.option("timeout_s", 10.0),
        )
        forecasts = ProvidedForecasts(
            live,
            None,
            horizon_h=max(PREDICTION_HOURS) + 1,
            step_minutes=60,
            max_last_good_age_h=entry.option("max_last_good_age_h", 24.0),
            deadline_s=entry.option("deadline_s", 15.0),
        )
    return prices, forecasts
