"""The gateway on a site folder (issue: run it on a real building), against simulated Modbus.

The site: four buildings of CityLearn's 2020 climate-zone-1 dataset (not the 2022 challenge's) at
a 15-minute step, in America/New_York, with a time-of-use tariff that pays for export, its
devices named by ``site.yaml``: two buildings with vendor register maps, two with SunSpec devices
the gateway discovers (battery control through models 124 and 704), and live price and weather
services that are down all along. Forecaster, optimiser, metrics and gateway processes run it in
accelerated wall-clock time across the 2018-03-11 daylight-saving change; sim_device and
sunspec_sim processes are the buildings. The references are independent of the gateway: the
site's own data (what the simulated meters counted), the tariff rules evaluated here by hand in
local time, the KPIs recomputed by hand from the bag's measurements, and the plans it was sent.

The CI run covers 2 days (across the DST change); ``EMS_ACCEPTANCE_DAYS=7`` runs the week.
"""

import datetime
import json
import os
import zoneinfo

import numpy as np
import pytest
import yaml
from test_gateway import Nodes, SimSite, executable, node_env, read_bag, wait_until
from test_providers import RecordedServer

from conftest import ems
from ems_site.source import community_data

DATASET_DAYS = "60,16"  # 2018-03-02 .. 03-17 local; DST starts 2018-03-11 02:00
STEPS_PER_DAY = 96
DAYS = int(os.environ.get("EMS_ACCEPTANCE_DAYS", "2"))
START = STEPS_PER_DAY * 8 + 40 if DAYS < 7 else STEPS_PER_DAY * 7  # both cross the DST change
HORIZON = 16  # 4 h
PERIOD = 0.4  # wall seconds per 15-minute step
ZONE = zoneinfo.ZoneInfo("America/New_York")
PEAK = dict(import_per_kwh=0.32, export_per_kwh=0.09)
OFF_PEAK = dict(import_per_kwh=0.11, export_per_kwh=0.03)


def tariff_by_hand(utc: datetime.datetime) -> tuple[float, float]:
    """The rule below, read without the EMS: weekdays 07:00-20:59 local are peak."""
    local = utc.astimezone(ZONE)
    peak = local.isoweekday() <= 5 and 7 <= local.hour <= 20
    p = PEAK if peak else OFF_PEAK
    return p["import_per_kwh"], p["export_per_kwh"]


@pytest.fixture(scope="module")
def services():
    """The live price and weather services, down: ENTSO-E under maintenance, Open-Meteo
    answering garbage."""
    srv = RecordedServer()
    srv.reply("/api", "<html>maintenance</html>", status=503, content_type="text/html")
    srv.reply("/v1/forecast", '{"hourly": {"time": ["soon"]}}')
    yield srv
    srv.close()


@pytest.fixture(scope="module")
def site(tmp_path_factory, services):
    import importlib.resources

    dataset = (
        importlib.resources.files("citylearn") / "data" / "citylearn_challenge_2020_climate_zone_1"
    )
    out = tmp_path_factory.mktemp("gw_site") / "cz1"
    ems(
        "site",
        "import-citylearn",
        str(dataset),
        "--out",
        str(out),
        "--buildings",
        "1,2,3,4",
        "--price-per-kwh",
        "0.25",
        "--step-minutes",
        "15",
        "--days",
        DATASET_DAYS,
        "--time-zone",
        "America/New_York",
    )
    doc = yaml.safe_load((out / "site.yaml").read_text())
    doc["tariff"] = {
        "kind": "time_of_use",
        **OFF_PEAK,
        "rules": [
            {
                "months": list(range(1, 13)),
                "days": [1, 2, 3, 4, 5],
                "hours": list(range(7, 21)),
                **PEAK,
            }
        ],
    }
    doc["kpi_windows"] = "months"
    doc["devices"] = "devices.yaml"
    doc["providers"] = {
        "prices": {"service": "entsoe", "area": "DE_LU", "endpoint": services.url + "/api"},
        "weather_forecasts": {
            "service": "open-meteo",
            "latitude": 40.7,
            "longitude": -74.0,
            "url": services.url + "/v1/forecast",
        },
    }
    (out / "site.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


# Buildings 1 and 2 are vendor devices read through YAML register maps; 3 and 4 are SunSpec
# devices the gateway discovers (battery control through model 124 and 704).
SUNSPEC = {"Building_3": "124", "Building_4": "704"}


def devices_file(site, sims) -> None:
    config = os.path.abspath(
        os.path.join(os.path.dirname(__file__), "..", "src", "ems_gateway", "config")
    )
    spec = yaml.safe_load((site / "site.yaml").read_text())
    buildings = []
    for b, sim in zip(spec["buildings"], sims):
        dev = {"host": "127.0.0.1", "port": sim.port}
        kw = b["battery"]["nominal_power_kw"]
        ratings = {"max_charge_kw": kw, "max_discharge_kw": kw, "efficiency": 0.9}
        if b["id"] in SUNSPEC:  # only where it answers: the models are discovered
            meter = {**dev, "unit_id": 1}
            battery = {**dev, "unit_id": 2, "control": SUNSPEC[b["id"]], "revert_s": 5}
        else:
            meter = {**dev, "unit_id": 1, "register_map": f"{config}/vendor_meter.yaml"}
            battery = {**dev, "unit_id": 2, "register_map": f"{config}/vendor_battery.yaml"}
        buildings.append({"id": b["id"], "meter": meter, "battery": {**battery, **ratings}})
    (site / "devices.yaml").write_text(yaml.safe_dump({"buildings": buildings}))


class SiteSim(SimSite):
    """One building of the site folder: sim_device (vendor maps) or sunspec_sim (SunSpec)."""

    def __init__(self, tmp, site, building, epoch, soc0):
        tmp.mkdir(parents=True, exist_ok=True)
        super().__init__(tmp, epoch, PERIOD, soc0=soc0, substeps=5, start=False)
        self.args += ["--site", str(site), "--building", building, "--epoch-step", str(START)]
        if building in SUNSPEC:
            self.args = [
                executable("ems_gateway", "sunspec_sim"),
                *("--port", str(self.port), "--period", str(PERIOD), "--epoch", repr(epoch)),
                *("--epoch-step", str(START), "--substeps", "5", "--soc0", str(soc0)),
                *("--unit", "1", "--site", str(site), "--building", building),
            ]
        self.start()


def test_a_week_of_a_15_minute_site_through_the_gateway(site, tmp_path):
    model = tmp_path / "site.model.zip"
    ems(
        "train",
        "--site",
        str(site),
        "--leads",
        str(HORIZON),
        "--trees",
        "5",
        "--model",
        str(model),
    )
    steps = DAYS * STEPS_PER_DAY
    epoch = datetime.datetime.now().timestamp() + 25.0  # node start-up, with margin
    ids = [f"Building_{i}" for i in (1, 2, 3, 4)]
    half = [b.capacity_kwh / 2 for b in community_data(site).batteries]
    sims = [SiteSim(tmp_path / b, site, b, epoch, soc0) for b, soc0 in zip(ids, half)]
    devices_file(site, sims)
    nodes = Nodes(tmp_path, {**node_env(), "ENTSOE_API_KEY": "test-token"})
    bag = tmp_path / "bag"
    common = {
        "site": str(site),
        "start_step": START,
        "hours": steps,
        "v_f": 1,
        "v_o": 1,
        "horizon": HORIZON,
    }
    try:
        nodes.start(
            "ems_forecaster",
            "forecaster_node",
            {**common, "forecast": "point", "model_path": str(model)},
        )
        nodes.start(
            "ems_optimizer", "optimizer_node", {**common, "forecast": "point", "solver": "piqp"}
        )
        # the gateway's last observation is of step START + steps - 2: the metrics end there
        nodes.start("ems_metrics", "metrics_node", {**common, "hours": steps - 1})
        nodes.start(
            "ems_gateway",
            "gateway_node",
            {
                "site": str(site),
                "horizon": HORIZON,
                "period_s": PERIOD,
                "control_period_s": 0.1,
                "epoch_s": epoch,
                "epoch_step": START,
                "run_hours": steps,
                "ramp_kw_per_s": 5000.0,
                "soc_min_frac": 0.02,
                "soc_max_frac": 0.98,
                "watchdog_timeout_s": 4 * PERIOD,
                "modbus_timeout_s": 0.3,
                "reconnect_min_s": 0.2,
                "reconnect_max_s": 1.0,
                "bag_path": str(bag),
            },
        )
        gateway = nodes.procs["gateway_node"]
        wait_until(epoch + steps * PERIOD)
        gateway.wait(timeout=60)
        assert gateway.returncode == 0, nodes.log("gateway_node")
    finally:
        nodes.stop()
        for sim in sims:
            sim.stop()

    data = community_data(site)
    got = read_bag(bag)
    obs = got["/ems/observation"]
    seen = [o.step for o in obs]
    assert seen[0] <= START + 2 and seen == list(range(seen[0], START + steps)), seen
    log = nodes.log("gateway_node")
    assert "Traceback" not in log
    assert "rejected" not in nodes.log("forecaster_node") + nodes.log("optimizer_node")

    # the live services failed all along: said once each, in the bag; the site's files served
    events = got["/ems/gateway/event"]
    fallbacks = [e.reason for e in events if e.kind == "provider_fallback"]
    assert len(fallbacks) == 2, fallbacks
    assert any("503" in r for r in fallbacks) and any("open-meteo" in r for r in fallbacks)

    # buildings 3 and 4: SunSpec devices, discovered (each meter and battery said once)
    found = [e.reason for e in events if e.kind == "status" and "SunSpec discovery" in e.reason]
    assert sorted(r.split(":")[0] for r in found) == [
        f"{b}/{d}" for b in SUNSPEC for d in ("battery", "meter")
    ], found

    # the site's data and clock: step k starts at the site's first timestamp + k * 15 min
    names = list(obs[0].exogenous_names)
    hour_col = names.index("hour")
    crossed = set()
    for o in obs:
        start = data.timestamps[o.step].to_pydatetime()
        imp, _ = tariff_by_hand(start)
        assert o.price_per_kwh[0] == pytest.approx(imp), (o.step, start)
        assert len(o.price_per_kwh) == HORIZON
        before = data.timestamps[o.step - 1].to_pydatetime().astimezone(ZONE)
        assert o.exogenous_values[hour_col] == pytest.approx(
            before.hour + 1 + before.minute / 60
        ), o.step  # the row of step k-1, in local time across the DST change
        crossed.add(before.utcoffset())
    assert len(crossed) == 2, crossed  # EST and EDT both seen

    # What the meters counted is the site's own load and PV (register resolution: 1 Wh). In
    # accelerated time a boundary read late (a busy 2-core machine: tens to hundreds of ms of a
    # 400 ms step) moves energy across the boundary, from one step into the one before: on an
    # idle machine most steps are exact, under load within a slice or two, and inside the run
    # nothing is lost. Only the run's two ends can leak: the first step may lose part of itself
    # to the step before the window, the last may gain part of the step after it.
    k = np.array([o.step - 1 for o in obs[1:]])
    load = np.array([o.non_shiftable_load_kwh for o in obs[1:]])
    solar = np.array([o.solar_generation_kwh for o in obs[1:]])
    for o in obs[1:]:
        np.testing.assert_allclose(
            o.net_consumption_kwh,
            np.asarray(o.non_shiftable_load_kwh) - o.solar_generation_kwh + o.battery_energy_kwh,
            atol=1e-9,
        )
    truth = data.non_shiftable_load_kwh[k]
    assert np.mean(np.abs(solar - data.solar_generation_kwh[k]) < 0.01) > 0.5
    assert np.all(np.abs(load - truth).mean(axis=0) < 0.3 * truth.mean(axis=0))
    edges = data.non_shiftable_load_kwh[k[0]] + data.non_shiftable_load_kwh[k[-1] + 1]
    off = np.abs(load.sum(axis=0) - truth.sum(axis=0))
    assert np.all(off <= edges + 1e-3 * truth.sum(axis=0)), (off, edges)
    solar_edges = data.solar_generation_kwh[k[0]] + data.solar_generation_kwh[k[-1] + 1] + 0.05
    solar_sum = data.solar_generation_kwh[k].sum(axis=0)
    off = np.abs(solar.sum(axis=0) - solar_sum)
    assert np.all(off <= solar_edges + 1e-3 * solar_sum), (off, solar_edges)

    # Plans were applied: the measured energy of step k follows plan k's first step. Not to the
    # Wh: in accelerated time plan k lands ~70 ms into a 400 ms step (the old plan serves until
    # then), late boundary reads move energy between steps, and the envelope keeps the SOC
    # band the planner does not know.
    plans = {p.origin_step: p for p in got["/ems/plan"]}
    assert all(p.status == "optimal" for p in plans.values())
    by_step = {o.step: o for o in obs}
    wanted, measured = [], []
    for k in range(START + 8, START + steps - 2):
        if k in plans and k + 1 in by_step:
            wanted.append(np.reshape(plans[k].energy_kwh, (len(ids), plans[k].horizon))[:, 0])
            measured.append(by_step[k + 1].battery_energy_kwh)
    wanted, measured = np.array(wanted), np.array(measured)
    assert len(wanted) > 0.8 * (steps - 10), len(wanted)
    for b in range(len(ids)):
        assert np.corrcoef(wanted[:, b], measured[:, b])[0, 1] > 0.7, ids[b]
    assert np.abs(wanted).sum() > 1.0
    assert np.abs(measured - wanted).sum() < 0.6 * np.abs(wanted).sum()
    for o in obs:
        caps = np.asarray(o.capacity_kwh)
        assert np.all(np.asarray(o.soc_kwh) <= 0.98 * caps + 0.5), o.step

    # KPIs with the site's tariff, import and export, by hand from the bag's measurements
    offline = tmp_path / "offline"
    metrics = json.loads(
        ems("metrics", str(bag), "--site", str(site), "--out", str(offline)).stdout.splitlines()[
            -1
        ]
    )
    rows = [o for o in obs if o.step > START]
    district = np.array([sum(o.net_consumption_kwh) for o in rows])
    base = np.array(
        [sum(np.subtract(o.non_shiftable_load_kwh, o.solar_generation_kwh)) for o in rows]
    )
    prices = np.array([tariff_by_hand(data.timestamps[o.step - 1].to_pydatetime()) for o in rows])

    def cost(net):
        return np.sum(prices[:, 0] * np.maximum(net, 0) - prices[:, 1] * np.maximum(-net, 0))

    assert metrics["cost"] == pytest.approx(cost(district) / cost(base), rel=1e-9)
    # the metrics node said the same online: the gateway waited for its report on the last
    # observation (metrics_drain_s) before it closed the bag
    saved = json.loads((offline / "metrics.json").read_text())
    assert saved["online_step"] == obs[-1].step, saved["online_step"]
    assert metrics["differ_from_online"] == [], metrics

    # the report: figures on the site's local time
    figures = tmp_path / "figures"
    out = ems("report", str(bag), "--site", str(site), "--out", str(figures)).stdout
    assert (figures / "report.png").stat().st_size > 10_000, out
