"""Site price and weather providers: recorded responses served by a real local HTTP server."""

import json
import pathlib
import threading
import time
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pandas as pd
import pytest

from ems_site.providers import (
    PRICE_COLUMNS,
    WEATHER_COLUMNS,
    EntsoePrices,
    EventKind,
    FilePrices,
    FileWeatherForecasts,
    OpenMeteoForecasts,
    PriceProvider,
    ProvidedForecasts,
    ProvidedPrices,
    ProviderError,
    ProviderEvent,
    WeatherForecastProvider,
    find_problem,
    parse_open_meteo,
    step_grid,
)

DATA = pathlib.Path(__file__).parent / "data" / "providers"
DE_LU_60 = (DATA / "entsoe_day_ahead_de_lu_pt60m.xml").read_text()
NL_15 = (DATA / "entsoe_day_ahead_nl_pt15m.xml").read_text()
NO_DATA = (DATA / "entsoe_no_matching_data.xml").read_text()
OPEN_METEO = (DATA / "open_meteo_forecast_berlin.json").read_text()
TOKEN = "test-token-5f0c2a"
FAST = 0.3  # seconds: the live providers' timeout in these tests
UTC = "UTC"


def ts(text):
    return pd.Timestamp(text)


class RecordedServer:
    """A real HTTP server on 127.0.0.1 serving recorded bodies by path."""

    def __init__(self):
        self.replies = {}
        self.requests = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):
                parts = urllib.parse.urlsplit(self.path)
                params = dict(urllib.parse.parse_qsl(parts.query))
                server.requests.append((parts.path, params))
                if parts.path == "/api" and params.get("offset", "0") != "0":
                    # ENTSO-E answers a document offset past the last one like this
                    status, body, kind, delay = 200, NO_DATA.encode(), "text/xml", 0.0
                else:
                    status, body, kind, delay = server.replies.get(
                        parts.path, (404, b"not found", "text/plain", 0.0)
                    )
                time.sleep(delay)
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", kind)
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (the timeout cases)

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.httpd.block_on_close = False
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.02,), daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def reply(self, path, body, status=200, content_type=None, delay=0.0):
        if isinstance(body, str):
            body = body.encode()
        if content_type is None:
            content_type = "text/xml" if path == "/api" else "application/json"
        self.replies[path] = (status, body, content_type, delay)

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    srv = RecordedServer()
    yield srv
    srv.close()


def entsoe(server, area="DE_LU", step=60, **kwargs):
    kwargs.setdefault("timeout_s", FAST)
    return EntsoePrices(
        TOKEN, area, 0.25, 0.9, step_minutes=step, endpoint=server.url + "/api", **kwargs
    )


def open_meteo(server, **kwargs):
    kwargs.setdefault("timeout_s", FAST)
    return OpenMeteoForecasts(52.52, 13.41, base_url=server.url + "/v1/forecast", **kwargs)


def file_prices(step=60):
    index = pd.date_range("2025-05-31T00:00Z", "2025-10-20T00:00Z", freq="60min")
    frame = pd.DataFrame({"import_per_kwh": 0.30, "export_per_kwh": 0.05}, index=index)
    return FilePrices(frame, step_minutes=step)


def forecast_frame(issues=("2025-06-01T00:00Z", "2025-06-02T00:00Z")):
    rows = []
    for k, issue in enumerate(issues):
        for target in pd.date_range(issue, periods=72, freq="60min"):
            rows.append((ts(issue), target, 10.0 + k, 60.0, 50.0, 100.0 + k))
    return pd.DataFrame(rows, columns=["issue_time", "target_time", *WEATHER_COLUMNS])


DAY = (ts("2025-06-01T22:00Z"), ts("2025-06-02T22:00Z"))  # DE-LU's delivery day 2025-06-02


# --- the interfaces and the file providers ------------------------------------------------


def test_providers_satisfy_their_interfaces(server):
    assert isinstance(file_prices(), PriceProvider)
    assert isinstance(entsoe(server), PriceProvider)
    assert isinstance(FileWeatherForecasts(forecast_frame()), WeatherForecastProvider)
    assert isinstance(open_meteo(server), WeatherForecastProvider)
    assert not isinstance(file_prices(), WeatherForecastProvider)


def test_step_grid_floors_on_the_local_clock():
    grid = step_grid(ts("2025-06-02T10:20Z"), ts("2025-06-02T12:00Z"), 60)
    assert list(grid) == [ts("2025-06-02T10:00Z"), ts("2025-06-02T11:00Z")]
    kolkata = step_grid(ts("2025-06-02T10:20+05:30"), ts("2025-06-02T11:00+05:30"), 60)
    assert list(kolkata) == [ts("2025-06-02T04:30Z")]
    assert str(kolkata.tz) == "UTC+05:30"
    with pytest.raises(ProviderError, match="tz-aware"):
        step_grid(pd.Timestamp("2025-06-02T10:00"), ts("2025-06-02T11:00Z"), 60)
    with pytest.raises(ProviderError, match="not after"):
        step_grid(ts("2025-06-02T10:00Z"), ts("2025-06-02T10:00Z"), 60)


def test_file_prices_repeat_and_average_on_the_site_step():
    index = pd.date_range("2025-06-02T00:00Z", periods=4, freq="60min")
    frame = pd.DataFrame(
        {"import_per_kwh": [0.1, 0.2, 0.3, 0.4], "export_per_kwh": [0.0, -0.1, 0.1, 0.0]},
        index=index,
    )
    quarter = FilePrices(frame, step_minutes=15).prices(
        ts("2025-06-02T00:00Z"), ts("2025-06-02T04:00Z")
    )
    assert len(quarter) == 16
    assert quarter["import_per_kwh"].tolist() == [0.1] * 4 + [0.2] * 4 + [0.3] * 4 + [0.4] * 4
    two_hours = FilePrices(frame, step_minutes=120).prices(
        ts("2025-06-02T00:00Z"), ts("2025-06-02T04:00Z")
    )
    assert two_hours["import_per_kwh"].tolist() == pytest.approx([0.15, 0.35])
    assert two_hours["export_per_kwh"].tolist() == pytest.approx([-0.05, 0.05])
    # without a step: the rows in [start, end), as they are, in start's zone
    raw = FilePrices(frame).prices(ts("2025-06-02T03:00+02:00"), ts("2025-06-02T04:00+02:00"))
    assert list(raw.index) == [ts("2025-06-02T01:00Z")]
    assert str(raw.index.tz) == "UTC+02:00"
    with pytest.raises(ProviderError, match="tz-aware"):
        FilePrices(frame.tz_localize(None))
    with pytest.raises(ProviderError, match="missing column.*export_per_kwh"):
        FilePrices(frame[["import_per_kwh"]])


def test_file_forecasts_serve_the_latest_issue_at_or_before():
    provider = FileWeatherForecasts(forecast_frame())
    at_issue = provider.forecast(ts("2025-06-02T00:00Z"))
    assert at_issue["temperature_c"].unique().tolist() == [11.0]
    assert at_issue.index[0] == ts("2025-06-02T00:00Z") and len(at_issue) == 72
    before = provider.forecast(ts("2025-06-01T23:59Z"))
    assert before["temperature_c"].unique().tolist() == [10.0]
    assert list(before.columns) == list(WEATHER_COLUMNS)
    with pytest.raises(ProviderError, match="no forecast was issued at or before"):
        provider.forecast(ts("2025-05-31T00:00Z"))


# --- live providers on recorded answers ---------------------------------------------------


def test_entsoe_hourly_prices_become_per_kwh_import_and_export(server):
    server.reply("/api", DE_LU_60)
    prices = entsoe(server).prices(*DAY)
    assert list(prices.columns) == list(PRICE_COLUMNS)
    assert len(prices) == 24 and prices.index[0] == DAY[0]
    # position 1 (22:00Z): 96.47 EUR/MWh -> 0.09647 EUR/kWh
    assert prices.loc[ts("2025-06-01T22:00Z"), "import_per_kwh"] == pytest.approx(0.34647)
    assert prices.loc[ts("2025-06-01T22:00Z"), "export_per_kwh"] == pytest.approx(0.086823)
    # position 14 (11:00Z, 13:00 in Berlin): -5.43 EUR/MWh
    assert prices.loc[ts("2025-06-02T11:00Z"), "import_per_kwh"] == pytest.approx(0.24457)
    assert prices.loc[ts("2025-06-02T11:00Z"), "export_per_kwh"] == pytest.approx(-0.004887)
    # the request entsoe-py made: day-ahead prices (A44) of DE-LU, our token, first document
    path, params = server.requests[0]
    assert path == "/api"
    assert params["documentType"] == "A44"
    assert params["in_Domain"] == params["out_Domain"] == "10Y1001A1001A82H"
    assert params["securityToken"] == TOKEN and params["offset"] == "0"


def test_entsoe_hourly_prices_repeat_four_times_at_a_15_minute_step(server):
    server.reply("/api", DE_LU_60)
    prices = entsoe(server, step=15).prices(*DAY)
    assert len(prices) == 96
    first_hour = prices.loc[ts("2025-06-01T22:00Z") : ts("2025-06-01T22:45Z"), "import_per_kwh"]
    assert first_hour.tolist() == pytest.approx([0.34647] * 4)
    assert prices.loc[ts("2025-06-01T23:00Z"), "import_per_kwh"] == pytest.approx(0.34132)
    # a window starting mid-hour still gets that hour's price
    mid = entsoe(server, step=15).prices(ts("2025-06-02T11:30Z"), ts("2025-06-02T12:00Z"))
    assert mid["export_per_kwh"].tolist() == pytest.approx([-0.004887] * 2)


def test_entsoe_15_minute_prices_at_15_and_60_minute_steps(server):
    server.reply("/api", NL_15)
    window = (ts("2025-10-14T22:00Z"), ts("2025-10-15T22:00Z"))
    quarter = entsoe(server, area="NL", step=15).prices(*window)
    assert len(quarter) == 96
    assert quarter["import_per_kwh"].iloc[:4].tolist() == pytest.approx(
        [0.32575, 0.32769, 0.32959, 0.32933]
    )
    # curve A03: position 6 is omitted, so it repeats position 5 (71.34 EUR/MWh)
    assert quarter.loc[ts("2025-10-14T23:15Z"), "import_per_kwh"] == pytest.approx(0.32134)
    hourly = entsoe(server, area="NL", step=60).prices(*window)
    assert len(hourly) == 24
    # mean of 75.75, 77.69, 79.59, 79.33 and of 71.34, 71.34, 75.25, 78.31 EUR/MWh
    assert hourly["import_per_kwh"].iloc[:2].tolist() == pytest.approx([0.32809, 0.32406])
    assert hourly["export_per_kwh"].iloc[0] == pytest.approx(0.078090 * 0.9)
    assert server.requests[0][1]["in_Domain"] == "10YNL----------L"


def test_entsoe_area_codes_and_configuration():
    assert EntsoePrices(TOKEN, "DE-LU").area.name == "DE_LU"
    assert EntsoePrices(TOKEN, "10YNL----------L").area.name == "NL"
    with pytest.raises(ProviderError, match="not a bidding-zone"):
        EntsoePrices(TOKEN, "XX")
    with pytest.raises(ProviderError, match="API key"):
        EntsoePrices("", "NL")
    with pytest.raises(ProviderError, match="export_factor"):
        EntsoePrices(TOKEN, "NL", export_factor=float("nan"))


def test_open_meteo_values_land_at_their_target_times(server):
    server.reply("/v1/forecast", OPEN_METEO)
    forecast = open_meteo(server).forecast(ts("2025-06-02T00:00Z"))
    assert list(forecast.columns) == list(WEATHER_COLUMNS)
    # temperature and humidity are instants at the hour
    assert forecast.loc[ts("2025-06-02T00:00Z"), "temperature_c"] == 14.2
    assert forecast.loc[ts("2025-06-02T14:00Z"), "temperature_c"] == 23.4
    assert forecast.loc[ts("2025-06-02T14:00Z"), "relative_humidity_pct"] == 44
    # radiation labelled 12:00 is the 11:00-12:00 mean: the 11:00 interval start
    assert forecast.loc[ts("2025-06-02T11:00Z"), "direct_irradiance_w_m2"] == 612.0
    assert forecast.loc[ts("2025-06-02T11:00Z"), "diffuse_irradiance_w_m2"] == 204.0
    assert forecast.loc[ts("2025-06-02T03:00Z"), "diffuse_irradiance_w_m2"] == 38.0
    # 24 labels: the last hour has no following radiation label
    assert forecast.index[0] == ts("2025-06-02T00:00Z") and len(forecast) == 23
    path, params = server.requests[0]
    assert path == "/v1/forecast"
    assert (
        params["hourly"]
        == "temperature_2m,relative_humidity_2m,diffuse_radiation,direct_radiation"
    )
    assert params["timezone"] == "UTC"
    assert float(params["latitude"]) == 52.52 and float(params["longitude"]) == 13.41
    # the index comes in the issue time's zone
    berlin = open_meteo(server).forecast(ts("2025-06-02T02:00+02:00"))
    assert berlin.index[0] == ts("2025-06-02T02:00+02:00")


def test_open_meteo_parser_honours_the_utc_offset():
    body = json.loads(OPEN_METEO)
    body["utc_offset_seconds"] = 7200
    frame = parse_open_meteo(body)
    assert frame.index[0] == ts("2025-06-01T22:00Z")


# --- the fallback core --------------------------------------------------------------------


def test_fallback_serves_the_primary_when_good_and_recovers(server):
    server.reply("/api", DE_LU_60)
    provided = ProvidedPrices(entsoe(server), file_prices(), step_minutes=60)
    values, event = provided.prices(*DAY)
    assert event == ProviderEvent("entsoe", EventKind.OK, "24 rows")
    assert values.loc[ts("2025-06-02T11:00Z"), "import_per_kwh"] == pytest.approx(0.24457)
    server.reply("/api", "oops", status=500, content_type="text/html")
    values, event = provided.prices(*DAY)
    assert event.kind is EventKind.FALLBACK_LAST_GOOD
    assert values.loc[ts("2025-06-02T11:00Z"), "import_per_kwh"] == pytest.approx(0.24457)
    server.reply("/api", DE_LU_60)
    assert provided.prices(*DAY).event.kind is EventKind.OK


def _with(text, old, new):
    assert old in text
    return text.replace(old, new, 1)


PRICE_FAILURES = {
    "http 500": (
        dict(body="<html>Internal Server Error</html>", status=500, content_type="text/html"),
        "HTTP 500",
    ),
    "timeout": (dict(body=DE_LU_60, delay=1.0), "timed out"),
    "malformed xml": (
        dict(body=DE_LU_60[: DE_LU_60.index("<price.amount>88.05") + 17]),
        "ENTSO-E's answer is not well-formed XML (no element found",
    ),
    "empty body": (dict(body=""), "unreadable"),
    "no data": (dict(body=NO_DATA), "no day-ahead prices for DE_LU"),
    "nan": (
        dict(
            body=_with(
                _with(DE_LU_60, "<curveType>A03", "<curveType>A01"),
                "<price.amount>-5.43<",
                "<price.amount>NaN<",
            )
        ),
        "import_per_kwh is nan at 2025-06-02T11:00:00+00:00",
    ),
    "absurd": (
        dict(body=_with(DE_LU_60, "<price.amount>171.8<", "<price.amount>12000<")),
        "import_per_kwh = 12.25 at 2025-06-02T18:00:00+00:00 is outside [-10, 10]",
    ),
}


def _cases(failures, with_last_good):
    """Every failure without a last good answer; a few also with one (the same core)."""
    cases = [pytest.param(c, False, id=f"{c}-file") for c in failures]
    return cases + [pytest.param(c, True, id=f"{c}-last-good") for c in with_last_good]


@pytest.mark.parametrize(
    "case, had_good", _cases(PRICE_FAILURES, ["http 500", "timeout", "malformed xml", "nan"])
)
def test_price_failures_fall_back_with_a_reason(server, case, had_good):
    reply, reason = PRICE_FAILURES[case]
    provided = ProvidedPrices(entsoe(server), file_prices(), step_minutes=60)
    if had_good:
        server.reply("/api", DE_LU_60)
        assert provided.prices(*DAY).event.kind is EventKind.OK
    server.reply("/api", **reply)
    values, event = provided.prices(*DAY)
    assert event.provider == "entsoe"
    assert reason in event.reason
    assert "\n" not in event.reason and TOKEN not in event.reason
    assert list(values.index) == list(pd.date_range(*DAY, freq="60min", inclusive="left"))
    if had_good:
        assert event.kind is EventKind.FALLBACK_LAST_GOOD
        assert values.loc[ts("2025-06-01T22:00Z"), "import_per_kwh"] == pytest.approx(0.34647)
    else:
        assert event.kind is EventKind.FALLBACK_FILE
        assert event.reason.endswith("serving file")
        assert values["import_per_kwh"].unique().tolist() == [0.30]


def test_price_window_not_covered_falls_back_to_the_file(server):
    server.reply("/api", DE_LU_60)
    provided = ProvidedPrices(entsoe(server), file_prices(), step_minutes=60)
    provided.prices(*DAY)
    values, event = provided.prices(ts("2025-06-02T12:00Z"), ts("2025-06-03T12:00Z"))
    assert event.kind is EventKind.FALLBACK_FILE
    assert "does not cover the window: no row at 2025-06-02T22:00:00+00:00" in event.reason
    assert "(14 of 24 intervals missing)" in event.reason
    assert "no last good prices cover the window" in event.reason
    assert len(values) == 24 and values["export_per_kwh"].unique().tolist() == [0.05]


class Stub:
    name = "stub"

    def __init__(self, frame):
        self.frame = frame

    def prices(self, start, end):
        return self.frame

    def forecast(self, issue_time):
        return self.frame


def test_wrong_or_missing_columns_and_other_garbage_are_named():
    grid = pd.date_range(*DAY, freq="60min", inclusive="left")
    good = pd.DataFrame({"import_per_kwh": 0.2, "export_per_kwh": 0.1}, index=grid)
    cases = {
        "missing column(s) export_per_kwh (has: import_per_kwh, export)": good.rename(
            columns={"export_per_kwh": "export"}
        ),
        "returned an empty frame": good.iloc[:0],
        "returned a list, not a DataFrame": [1, 2],
        "index is not a tz-aware DatetimeIndex": good.tz_localize(None),
        "repeats timestamp 2025-06-01T22:00:00+00:00": pd.concat([good.iloc[:1], good]),
        "export_per_kwh is inf at 2025-06-02T00:00:00+00:00": good.assign(
            export_per_kwh=[0.1, 0.1, np.inf] + [0.1] * 21
        ),
        "import_per_kwh is not a number at 2025-06-01T23:00:00+00:00 ('n/a')": good.assign(
            import_per_kwh=[0.2, "n/a"] + [0.2] * 22
        ),
    }
    for reason, frame in cases.items():
        values, event = ProvidedPrices(Stub(frame), file_prices(), step_minutes=60).prices(*DAY)
        assert event.kind is EventKind.FALLBACK_FILE, reason
        assert event.reason.startswith(reason), event.reason
        assert event.provider == "stub"
        assert len(values) == 24


def test_a_failed_primary_with_nothing_to_stand_in_raises_provider_error(server):
    server.reply("/api", "", status=503, content_type="text/plain")
    with pytest.raises(ProviderError, match="HTTP 503.*no secondary provider"):
        ProvidedPrices(entsoe(server), step_minutes=60).prices(*DAY)
    short = FilePrices(
        pd.DataFrame({"import_per_kwh": [0.3], "export_per_kwh": [0.0]}, index=[DAY[0]]),
        step_minutes=60,
    )
    with pytest.raises(ProviderError, match="secondary provider file cannot stand in"):
        ProvidedPrices(entsoe(server), short, step_minutes=60).prices(*DAY)
    with pytest.raises(ProviderError, match="primary"):
        ProvidedPrices(None, short, step_minutes=60)
    assert issubclass(ProviderError, ValueError)


def test_connection_refused_is_an_event_without_the_api_key():
    dead = RecordedServer()
    dead.close()  # nothing listens on that port any more
    provider = EntsoePrices(TOKEN, "DE_LU", endpoint=dead.url + "/api", timeout_s=FAST)
    _, event = ProvidedPrices(provider, file_prices(), step_minutes=60).prices(*DAY)
    assert event.kind is EventKind.FALLBACK_FILE
    assert "connection failed" in event.reason and "Connection refused" in event.reason
    assert TOKEN not in event.reason


def test_a_deadline_bounds_a_slow_primary(server):
    server.reply("/api", DE_LU_60, delay=1.0)
    provided = ProvidedPrices(
        entsoe(server, timeout_s=5), file_prices(), step_minutes=60, deadline_s=FAST
    )
    began = time.monotonic()
    _, event = provided.prices(*DAY)
    assert time.monotonic() - began < 0.9
    assert event.kind is EventKind.FALLBACK_FILE
    assert "no answer within the 0.3 s deadline" in event.reason
    _, event = provided.prices(*DAY)
    assert "still busy with an earlier call" in event.reason
    assert len(server.requests) <= 2  # the busy call was not repeated


FORECAST_ISSUE = ts("2025-06-02T06:00Z")


def _om(edit):
    body = json.loads(OPEN_METEO)
    edit(body["hourly"])
    return json.dumps(body)


FORECAST_FAILURES = {
    "http 500": (
        dict(body="Internal Server Error", status=500, content_type="text/plain"),
        "Open-Meteo answered HTTP 500",
    ),
    "http 400": (
        dict(body='{"error":true,"reason":"Cannot initialize WeatherVariable"}', status=400),
        "HTTP 400: Cannot initialize WeatherVariable",
    ),
    "timeout": (dict(body=OPEN_METEO, delay=1.0), "timed out"),
    "malformed json": (dict(body=OPEN_METEO[:300]), "Open-Meteo's body is not JSON"),
    "empty body": (dict(body=""), "Open-Meteo answered an empty body"),
    "null value": (
        dict(body=_om(lambda h: h["direct_radiation"].__setitem__(12, None))),
        "direct_irradiance_w_m2 is nan at 2025-06-02T11:00:00+00:00",
    ),
    "missing field": (
        dict(body=_om(lambda h: h.pop("relative_humidity_2m"))),
        "hourly.relative_humidity_2m is missing",
    ),
    "short field": (
        dict(body=_om(lambda h: h["temperature_2m"].pop())),
        "hourly.temperature_2m has 23 values for 24 times",
    ),
    "negative irradiance": (
        dict(body=_om(lambda h: h["direct_radiation"].__setitem__(12, -5))),
        "direct_irradiance_w_m2 = -5 at 2025-06-02T11:00:00+00:00 is outside [0, 1500]",
    ),
    "huge irradiance": (
        dict(body=_om(lambda h: h["diffuse_radiation"].__setitem__(9, 1600))),
        "diffuse_irradiance_w_m2 = 1600 at 2025-06-02T08:00:00+00:00",
    ),
    "humidity": (
        dict(body=_om(lambda h: h["relative_humidity_2m"].__setitem__(7, 130))),
        "relative_humidity_pct = 130 at 2025-06-02T07:00:00+00:00 is outside [0, 100]",
    ),
}


@pytest.mark.parametrize(
    "case, had_good",
    _cases(FORECAST_FAILURES, ["http 500", "timeout", "malformed json", "null value", "humidity"]),
)
def test_forecast_failures_fall_back_with_a_reason(server, case, had_good):
    reply, reason = FORECAST_FAILURES[case]
    provided = ProvidedForecasts(
        open_meteo(server), FileWeatherForecasts(forecast_frame()), horizon_h=12
    )
    if had_good:
        server.reply("/v1/forecast", OPEN_METEO)
        assert provided.forecast(FORECAST_ISSUE - pd.Timedelta(hours=1)).event.kind is EventKind.OK
    server.reply("/v1/forecast", **reply)
    values, event = provided.forecast(FORECAST_ISSUE)
    assert event.provider == "open-meteo"
    assert reason in event.reason
    assert list(values.index) == list(pd.date_range(FORECAST_ISSUE, periods=12, freq="60min"))
    if had_good:
        assert event.kind is EventKind.FALLBACK_LAST_GOOD
        assert values.loc[ts("2025-06-02T11:00Z"), "direct_irradiance_w_m2"] == 612.0
    else:
        assert event.kind is EventKind.FALLBACK_FILE
        assert values["temperature_c"].unique().tolist() == [11.0]


def test_forecast_ok_window_not_covered_and_stale_last_good(server):
    server.reply("/v1/forecast", OPEN_METEO)
    provided = ProvidedForecasts(
        open_meteo(server), FileWeatherForecasts(forecast_frame()), horizon_h=12
    )
    values, event = provided.forecast(ts("2025-06-02T06:20Z"))
    assert event == ProviderEvent("open-meteo", EventKind.OK, "13 rows")
    assert values.index[0] == ts("2025-06-02T06:00Z") and values.index[-1] == ts(
        "2025-06-02T18:00Z"
    )
    values, event = provided.forecast(ts("2025-06-02T18:00Z"))
    assert event.kind is EventKind.FALLBACK_FILE
    assert "no row at 2025-06-02T23:00:00+00:00 (7 of 12 intervals missing)" in event.reason
    assert "the last good forecast does not cover the horizon" in event.reason
    later = ProvidedForecasts(
        open_meteo(server),
        FileWeatherForecasts(forecast_frame()),
        horizon_h=2,
        max_last_good_age_h=1,
    )
    server.reply("/v1/forecast", OPEN_METEO)
    later.forecast(ts("2025-06-02T06:00Z"))
    server.reply("/v1/forecast", "", status=502, content_type="text/plain")
    assert later.forecast(ts("2025-06-02T06:30Z")).event.kind is EventKind.FALLBACK_LAST_GOOD
    _, event = later.forecast(ts("2025-06-02T08:00Z"))
    assert event.kind is EventKind.FALLBACK_FILE
    assert "the last good forecast is 0 days 02:00:00 old" in event.reason


def test_forecast_secondary_without_an_issue_raises_provider_error(server):
    server.reply("/v1/forecast", "", status=500, content_type="text/plain")
    provided = ProvidedForecasts(open_meteo(server), FileWeatherForecasts(forecast_frame()))
    with pytest.raises(ProviderError, match="no forecast was issued at or before"):
        provided.forecast(ts("2025-05-30T00:00Z"))


def test_find_problem_accepts_a_good_frame():
    grid = pd.date_range(*DAY, freq="60min", inclusive="left")
    good = pd.DataFrame({"import_per_kwh": -0.5, "export_per_kwh": -0.6}, index=grid)
    assert find_problem(good, PRICE_COLUMNS, {"import_per_kwh": (-10, 10)}, grid) is None
    assert find_problem(good.iloc[1:], PRICE_COLUMNS, None, grid).startswith(
        "does not cover the window: no row at 2025-06-01T22:00:00+00:00 (1 of 24"
    )
