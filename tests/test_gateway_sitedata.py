"""The gateway's site data (what the devices cannot tell): rows past the data's end, live
providers and their fallbacks, the device file named by site.yaml. Pure core; the providers ask a
real local HTTP server serving recorded responses (tests/data/providers)."""

import json

import numpy as np
import pandas as pd
import pytest
from test_providers import OPEN_METEO, RecordedServer

from ems_gateway.site import SiteData, file_prices
from ems_site import format as site_format
from ems_site.data import EXOGENOUS_COLUMNS, BatterySpec, CommunityData
from ems_site.providers import (
    EntsoePrices,
    OpenMeteoForecasts,
    ProvidedForecasts,
    ProvidedPrices,
    for_site,
)

STEP_MIN = 15
N = 14 * 96  # two weeks of 15-minute steps


def data(start="2025-05-20T00:00Z") -> CommunityData:
    stamps = pd.date_range(start, periods=N, freq=f"{STEP_MIN}min")
    k = np.arange(N)
    return CommunityData(
        phase="test",
        building_ids=("B1",),
        non_shiftable_load_kwh=np.ones((N, 1)),
        solar_generation_kwh=np.zeros((N, 1)),
        price_per_kwh=0.1 + 0.001 * (k % 672),  # a different price at each step of the week
        carbon_kg_per_kwh=0.2 + 0.0001 * k,
        exogenous=np.tile(np.arange(len(EXOGENOUS_COLUMNS), dtype=float), (N, 1)),
        batteries=(BatterySpec(10.0, 5.0, 0.9, 1e-5, 0.0),),
        step_minutes=STEP_MIN,
        time_zone="Europe/Berlin",
        timestamps=stamps,
        export_price_per_kwh=np.full(N, 0.04),
    )


@pytest.fixture
def server():
    srv = RecordedServer()
    yield srv
    srv.close()


def test_rows_past_the_end_repeat_the_last_week_and_say_so_once():
    d = data()
    sd = SiteData(d, 8)
    np.testing.assert_array_equal(sd.prices(100), d.price_per_kwh[100:108])
    assert sd.take_events() == []
    week = 7 * 96
    past = sd.prices(N + 5)  # step N + 5: the last week's step N - week + 5
    np.testing.assert_array_equal(past, d.price_per_kwh[N - week + 5 : N - week + 13])
    assert sd.previous_carbon(N + 5) == d.carbon_kg_per_kwh[N - week + 4]
    sd.prices(N + 6)
    events = sd.take_events()
    assert len(events) == 1 and events[0][0] == "status" and "past the site data" in events[0][1]
    # the calendar past the end is the step's own local time (Berlin, summer time)
    row = sd.exogenous(N + 1)  # row N: the step starting at the data's first time + N steps
    when = (d.timestamps[0] + pd.Timedelta(minutes=STEP_MIN) * N).tz_convert("Europe/Berlin")
    names = list(EXOGENOUS_COLUMNS)
    assert row[names.index("hour")] == when.hour + 1 + when.minute / 60
    assert row[names.index("month")] == when.month
    assert row[names.index("daylight_savings_status")] == 1.0


def test_a_failing_price_service_falls_back_to_the_tariff_file_and_back(server):
    d = data("2025-06-01T22:00Z")
    server.reply("/api", "<html>maintenance</html>", status=503, content_type="text/html")
    live = EntsoePrices("token", "DE_LU", step_minutes=STEP_MIN, endpoint=server.url + "/api")
    sd = SiteData(d, 4, prices=ProvidedPrices(live, file_prices(d), step_minutes=STEP_MIN))
    np.testing.assert_allclose(sd.prices(10), d.price_per_kwh[10:14])  # the file serves
    (kind, text), *more = sd.take_events()
    assert kind == "provider_fallback" and "503" in text and "site tariff" in text, text
    sd.prices(11)
    assert sd.take_events() == []  # said on change, not every step
    assert sd.previous_price(12) == pytest.approx(d.price_per_kwh[11])


def test_live_weather_forecasts_fill_the_predicted_columns(server):
    server.reply("/v1/forecast", OPEN_METEO)
    d = data("2025-06-01T22:00Z")  # 2025-06-02 00:00 Berlin: the recorded day
    live = OpenMeteoForecasts(52.52, 13.41, server.url + "/v1/forecast", 2)
    sd = SiteData(d, 4, forecasts=ProvidedForecasts(live, horizon_h=13, step_minutes=60))
    step = 9  # row 8 = 2025-06-01T24:00Z = 02:00 local
    row = sd.exogenous(step)
    when = d.timestamps[step - 1]
    body = json.loads(OPEN_METEO)["hourly"]
    target = (when + pd.Timedelta(hours=6)).strftime("%Y-%m-%dT%H:%M")
    names = list(EXOGENOUS_COLUMNS)
    i = body["time"].index(target)
    assert row[names.index("outdoor_dry_bulb_temperature_predicted_6h")] == pytest.approx(
        body["temperature_2m"][i]
    )
    assert row[names.index("outdoor_relative_humidity_predicted_12h")] == pytest.approx(
        body["relative_humidity_2m"][
            body["time"].index((when + pd.Timedelta(hours=12)).strftime("%Y-%m-%dT%H:%M"))
        ]
    )
    # no 24 h target in a 24-hour recording: the file's column stays
    j = names.index("outdoor_dry_bulb_temperature_predicted_24h")
    assert row[j] == d.exogenous[step - 1, j]
    assert sd.take_events() == []
    server.reply("/v1/forecast", "{not json", status=200)
    live_after = sd.exogenous(step + 1)  # garbage: the last good forecast serves
    assert np.isfinite(live_after).all()
    ((kind, text),) = sd.take_events()
    assert kind == "provider_fallback" and "last good" in text, text


def test_site_yaml_names_devices_and_providers(tmp_path):
    doc = {
        "format": "ems-site/1",
        "name": "t",
        "time_zone": "Europe/Berlin",
        "step_minutes": 15,
        "buildings": [
            {
                "id": "B1",
                "battery": {"capacity_kwh": 10, "nominal_power_kw": 5},
                "history": "b.csv",
            }
        ],
        "tariff": {"kind": "flat", "import_per_kwh": 0.3},
        "carbon": {"kg_per_kwh": 0.4},
        "weather": {"observations": "w.csv"},
        "devices": "devices.yaml",
        "providers": {
            "prices": {"service": "entsoe", "area": "DE_LU", "api_key_env": "MY_KEY"},
            "weather_forecasts": {"service": "open-meteo", "latitude": 52.5, "longitude": 13.4},
        },
    }
    spec = site_format.parse(doc, tmp_path)
    assert spec.devices == "devices.yaml"
    assert spec.provider("prices").option("area") == "DE_LU"
    again = site_format.parse(__import__("yaml").safe_load(site_format.to_yaml(spec)), tmp_path)
    assert again == spec
    with pytest.raises(ValueError, match=r"\$MY_KEY, which is unset"):
        for_site(spec, environ={})
    prices, forecasts = for_site(spec, environ={"MY_KEY": "k"})
    assert prices.step_minutes == 15 and forecasts is not None
    bad = {**doc, "providers": {"prices": {"service": "nordpool", "area": "SE3"}}}
    with pytest.raises(ValueError, match=r"providers\.prices\.service: 'nordpool'"):
        site_format.parse(bad, tmp_path)
    bad = {**doc, "providers": {"weather_forecasts": {"service": "open-meteo", "latitude": 1}}}
    with pytest.raises(ValueError, match=r"providers\.weather_forecasts\.longitude: missing"):
        site_format.parse(bad, tmp_path)
