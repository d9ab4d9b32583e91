"""Retraining on the planner host from the gateway's bags (ems_forecaster.retrain), and the
forecaster's hot reload of the swapped model (ems_forecaster.service.ModelWatcher).

Real parts: a site folder imported from CityLearn's 2022 phase-3 files at a 15-minute step, bags
written by the project's BagRecorder (rosbag2 MCAP) holding real CommunityObservation messages
as the gateway publishes them, LightGBM models in the store's file format, and the `ems retrain`
entry point in a subprocess. Every model is small (few trees, 4 leads) and seeded.
"""

import hashlib
import importlib.resources
import json
import os
import pathlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from ems_forecaster import retrain as rt
from ems_forecaster import store
from ems_forecaster.factory import corrections_of, make_forecast_service
from ems_forecaster.online import OnlineForecaster
from ems_forecaster.retrain import RetrainOutcome as Outcome
from ems_msgs.msg import CommunityObservation
from ems_sim.bag import BagRecorder
from ems_site import citylearn, loader

DATA = importlib.resources.files("citylearn") / "data"
BUILDINGS = ["11", "12"]
DAYS, EARLY_DAYS = 28, 14  # the site's whole span; the part its own history files hold
STEPS_PER_DAY = 96  # 15 minutes
EARLY = EARLY_DAYS * STEPS_PER_DAY
TOTAL = DAYS * STEPS_PER_DAY
LEADS = 4
SMALL = dict(n_estimators=20, num_leaves=15, min_data_in_leaf=20)
EPOCH_NS = 1_700_000_000 * 10**9


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    """(site folder with the first EARLY_DAYS days, the whole DAYS-day data the gateway saw)."""
    root = tmp_path_factory.mktemp("sites")
    imported = citylearn.read_dataset(
        DATA / "citylearn_challenge_2022_phase_3", name="retrain site", buildings=BUILDINGS
    )
    early = citylearn.write_site(imported.days(60, EARLY_DAYS).at_step(15), root / "early")
    whole = citylearn.write_site(imported.days(60, DAYS).at_step(15), root / "whole")
    return early, loader.load_site(whole)


def observation(data, row: int, load=None) -> CommunityObservation:
    """The observation a gateway publishes at the start of step row + 1 (it carries row)."""
    b = len(data.building_ids)
    m = CommunityObservation()
    m.stamp.sec, m.stamp.nanosec = divmod(EPOCH_NS + (row + 1) * 900 * 10**9, 10**9)
    m.step = row + 1
    m.building_ids = list(data.building_ids)
    m.non_shiftable_load_kwh = (
        data.non_shiftable_load_kwh[row] if load is None else load
    ).tolist()
    m.solar_generation_kwh = data.solar_generation_kwh[row].tolist()
    m.battery_energy_kwh = [0.1] * b
    m.plan_status = "plan"
    m.net_consumption_kwh = (
        np.asarray(m.non_shiftable_load_kwh) - data.solar_generation_kwh[row] + 0.1
    ).tolist()
    m.soc_kwh = [3.0] * b
    m.capacity_kwh = [bat.capacity_kwh for bat in data.batteries]
    m.nominal_power_kw = [bat.nominal_power_kw for bat in data.batteries]
    m.efficiency = [bat.efficiency for bat in data.batteries]
    m.price_horizon = 1
    m.price_per_kwh = [float(data.price_per_kwh[min(row + 1, data.n_steps - 1)])]
    m.carbon_kg_per_kwh = [float(data.carbon_kg_per_kwh[min(row + 1, data.n_steps - 1)])]
    m.previous_price_per_kwh = float(data.price_per_kwh[row])
    m.previous_carbon_kg_per_kwh = float(data.carbon_kg_per_kwh[row])
    from ems_site.data import EXOGENOUS_COLUMNS

    m.exogenous_names = list(EXOGENOUS_COLUMNS)
    m.exogenous_values = data.exogenous[row].tolist()
    return m


GARBAGE = b"\x00\x01\x00\x00" + b"\xff" * 40  # a CDR header, then a string count of 2**32 - 1


def write_bag(path, data, rows, load=None, garbage_at=None, chunk_bytes=1 << 20) -> pathlib.Path:
    """A gateway-like bag of the observations of ``rows`` (``load(row)`` overrides the load;
    the message of row ``garbage_at`` is not CDR).
    """
    recorder = BagRecorder(
        path, ["/ems/observation", "/ems/gateway/event"], chunk_bytes=chunk_bytes
    )
    for row in rows:
        cdr = serialize_message(observation(data, row, None if load is None else load(row)))
        if row == garbage_at:
            cdr = GARBAGE
        recorder.write("/ems/observation", EPOCH_NS + (row + 1) * 900 * 10**9, cdr)
    recorder.close()
    return pathlib.Path(path)


def sha(path) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def live(sites, tmp_path_factory):
    """A live model trained on the site's own history (a first retrain, without bags)."""
    path = tmp_path_factory.mktemp("live") / f"site{store.SUFFIX}"
    result = rt.retrain(path, [], sites[0], LEADS, beat_naive=True, **SMALL)
    assert result.outcome is Outcome.SWAPPED, result.summary()
    assert result.rows == EARLY and result.rows_from_site == EARLY
    assert result.reason.startswith("no live model yet: accepted")
    v = result.validation  # no live model: the bar is the same-time-yesterday forecast
    assert "mae_old" not in v and v["mae_new"] < v["mae_same_time_yesterday"]
    return path


def copy_live(live, tmp_path) -> pathlib.Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / f"site{store.SUFFIX}"
    path.write_bytes(live.read_bytes())
    return path


# ---------------------------------------------------------------------------- reading
def test_bags_become_the_site_history_with_duplicates_dropped(sites, tmp_path):
    early, whole = sites
    bag_dir = tmp_path / "bags"
    write_bag(bag_dir / "gateway-a", whole, range(EARLY, EARLY + 600))
    write_bag(bag_dir / "gateway-b", whole, range(EARLY + 550, TOTAL))  # overlaps by 50 steps
    read, reports = rt.read_bags([bag_dir], step_minutes=15)
    assert [r.name for r in reports] == ["gateway-a", "gateway-b"]
    history = rt.combine(loader.load_site(early), read, 15, "retrain site")
    assert (history.first_step, history.last_step) == (0, TOTAL - 1)
    assert (history.from_site, history.from_bags, history.filled) == (EARLY, TOTAL - EARLY, 0)
    assert reports[1].duplicates == 50 and reports[1].used == TOTAL - EARLY - 600
    d = history.data
    for field in ("non_shiftable_load_kwh", "solar_generation_kwh"):
        assert np.array_equal(getattr(d, field), getattr(whole, field)), field
    # the exogenous rows: the bag's where it has them, the site's own file before
    assert np.array_equal(d.exogenous[EARLY:], whole.exogenous[EARLY:])
    # a short gap is filled and counted; a long one cuts the history (the newest piece is used)
    read, _ = rt.read_bags(
        [
            write_bag(
                tmp_path / "gappy", whole, [*range(EARLY, EARLY + 100), *range(EARLY + 103, TOTAL)]
            )
        ],
        15,
    )
    assert rt.combine(loader.load_site(early), read, 15).filled == 3
    read, _ = rt.read_bags(
        [
            write_bag(
                tmp_path / "holey", whole, [*range(EARLY, EARLY + 100), *range(EARLY + 200, TOTAL)]
            )
        ],
        15,
    )
    cut = rt.combine(loader.load_site(early), read, 15)
    assert cut.first_step == EARLY + 200 and "a gap of 100 steps" in cut.notes[0]


def test_a_bag_that_cannot_be_used_is_named_and_skipped(sites, tmp_path):
    early, whole = sites
    bags = tmp_path / "bags"
    write_bag(bags / "good", whole, range(EARLY, EARLY + 300))
    (bags / "not_mcap").mkdir()
    (bags / "not_mcap" / "not_mcap_0.mcap").write_bytes(b"not an mcap file " * 30)
    (bags / "bad_yaml").mkdir()
    (bags / "bad_yaml" / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed")
    write_bag(bags / "undecodable", whole, range(EARLY + 300, EARLY + 400), garbage_at=EARLY + 350)
    cut = write_bag(bags / "cut_short", whole, range(EARLY + 400, EARLY + 900), chunk_bytes=8192)
    mcap = next(cut.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    nan = write_bag(
        bags / "nan_rows",
        whole,
        range(EARLY + 900, EARLY + 1000),
        load=lambda r: np.full(2, np.nan) if r % 10 == 0 else whole.non_shiftable_load_kwh[r],
    )
    read, reports = rt.read_bags([bags], 15)
    by = {r.name: r for r in reports}
    assert sorted(by) == sorted(
        ["good", "not_mcap", "bad_yaml", "undecodable", "cut_short", nan.name]
    )
    assert by["not_mcap"].status == "skipped" and "not an MCAP file" in by["not_mcap"].reason
    assert by["bad_yaml"].status == "skipped" and "not valid YAML" in by["bad_yaml"].reason
    assert by["undecodable"].status == "skipped"
    assert "observation message 50" in by["undecodable"].reason
    assert by["cut_short"].status == "read" and 0 < by["cut_short"].observations < 500
    assert "of the 500 recorded observations read" in by["cut_short"].notes[0]
    assert by["nan_rows"].dropped == 10 and "non-finite" in by["nan_rows"].notes[0]
    assert [r.name for r, _ in read] == ["good", "cut_short", "nan_rows"]
    # the same through a retrain: the skipped bags are in its notes and its log line
    result = rt.retrain(tmp_path / f"m{store.SUFFIX}", [bags], early, LEADS, log=True, **SMALL)
    logged = rt.read_log(result.model)[-1]
    for name in ("not_mcap", "bad_yaml", "undecodable"):
        assert any(name in n for n in result.notes), result.notes
        assert any(b["name"] == name and b["status"] == "skipped" for b in logged["bags"])


# ----------------------------------------------------------------------- swap, refusals
def test_a_retrain_swaps_atomically_under_a_concurrent_reader(sites, live, tmp_path):
    early, whole = sites
    path = copy_live(live, tmp_path)
    old = path.read_bytes()
    bags = tmp_path / "bags"
    write_bag(bags / "gateway-1", whole, range(EARLY, TOTAL))
    seen, errors, stop = set(), [], threading.Event()

    def reader():
        while not stop.is_set():
            try:
                store.load(path, LEADS)
                seen.add(sha(path))
                time.sleep(0.02)  # the retrain shares the GIL
            except Exception as exc:  # noqa: BLE001 — what the test counts
                errors.append(exc)

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        result = rt.retrain(path, [bags], early, LEADS, **SMALL)
        time.sleep(0.3)  # the reader goes on reading the new file
    finally:
        stop.set()
        thread.join()
    assert result.outcome is Outcome.SWAPPED, result.summary()
    assert errors == [] and seen == {hashlib.sha256(old).hexdigest(), sha(path)}
    assert rt.previous_path(path).read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir() if "partial" in p.name) == []
    model = store.load(path, LEADS)
    assert (model.training["first_step"], model.training["last_step"]) == (0, TOTAL - 1)
    assert model.training["bags"] == ["gateway-1"] and model.training["hours"] == TOTAL
    v = result.validation
    assert v["mae_new"] <= v["mae_old"] * (1 + rt.TOLERANCE) and v["first_step"] >= EARLY
    (line,) = rt.read_log(path)
    assert line["outcome"] == "swapped" and line["rows"] == TOTAL
    assert line["rows_from_bags"] == TOTAL - EARLY
    assert line["validation"]["mae_old"] == pytest.approx(v["mae_old"])
    assert line["bags"][0]["name"] == "gateway-1" and line["bags"][0]["used"] == TOTAL - EARLY
    # nothing new since: kept, untouched
    again = rt.retrain(path, [bags], early, LEADS, **SMALL)
    assert again.outcome is Outcome.KEPT_NO_NEW_DATA and str(TOTAL - 1) in again.reason


def _kept(path, before: str, result, outcome):
    assert result.outcome is outcome, result.summary()
    assert sha(path) == before  # byte for byte
    assert not rt.previous_path(path).exists()
    assert rt.read_log(path)[-1]["outcome"] == outcome.value
    assert rt.read_log(path)[-1]["reason"] == result.reason


def test_too_little_or_nan_data_keeps_the_old_model_and_says_why(sites, live, tmp_path):
    early, whole = sites
    path = copy_live(live, tmp_path)
    before = sha(path)
    three_days = write_bag(tmp_path / "three_days", whole, range(EARLY, EARLY + 3 * STEPS_PER_DAY))
    result = rt.retrain(path, [three_days], early, LEADS, bags_only=True, **SMALL)
    _kept(path, before, result, Outcome.KEPT_TOO_LITTLE_DATA)
    assert f"{3 * STEPS_PER_DAY} contiguous steps" in result.reason
    assert "needs at least" in result.reason
    # fewer new steps than a day and the leads since the live model: no fair validation yet
    fresh = write_bag(tmp_path / "fresh", whole, range(EARLY, EARLY + 50))
    result = rt.retrain(path, [fresh], early, LEADS, **SMALL)
    _kept(path, before, result, Outcome.KEPT_TOO_LITTLE_DATA)
    assert result.reason.startswith(
        f"50 steps newer than the live model's training (to step {EARLY - 1})"
    )
    # the gateway recorded NaN loads for most of the new days: dropped, the history cut short
    nan = write_bag(
        tmp_path / "nan",
        whole,
        range(EARLY, TOTAL),
        load=lambda r: np.full(2, np.nan) if r < TOTAL - 200 else whole.non_shiftable_load_kwh[r],
    )
    result = rt.retrain(path, [nan], early, LEADS, bags_only=True, **SMALL)
    _kept(path, before, result, Outcome.KEPT_TOO_LITTLE_DATA)
    assert "200 contiguous steps" in result.reason
    assert result.bags[0].dropped == TOTAL - 200 - EARLY
    assert "non-finite" in result.bags[0].notes[0]
    # a bag of an hourly gateway for this 15-minute site: skipped, nothing left to train on
    hourly = citylearn.read_dataset(
        DATA / "citylearn_challenge_2022_phase_3", name="hourly", buildings=BUILDINGS
    )
    hourly_data = hourly.days(60, 20).assemble()
    bag = write_bag(tmp_path / "hourly", hourly_data, range(0, 480))
    result = rt.retrain(path, [bag], early, LEADS, bags_only=True, **SMALL)
    _kept(path, before, result, Outcome.KEPT_TOO_LITTLE_DATA)
    assert "advances 1 h per step; the site's step is 15 min" in result.bags[0].reason


def test_a_failed_retrain_keeps_the_old_model_and_says_why(sites, live, tmp_path):
    early, whole = sites
    path = copy_live(live, tmp_path)
    before = sha(path)
    bag = write_bag(tmp_path / "bag", whole, range(EARLY, TOTAL))
    refused = rt.retrain(path, [bag], early, LEADS, **{**SMALL, "num_leaves": 1})
    _kept(path, before, refused, Outcome.KEPT_FAILED)
    assert "LightGBMError" in refused.reason and "num_leaves" in refused.reason
    broken = tmp_path / "broken_site"
    broken.mkdir()
    (broken / "site.yaml").write_text((early / "site.yaml").read_text() + "\nsurprise: 1\n")
    result = rt.retrain(path, [bag], broken, LEADS, **SMALL)
    _kept(path, before, result, Outcome.KEPT_FAILED)
    assert result.reason.startswith("site: ") and "surprise" in result.reason


def test_a_worse_candidate_is_refused(sites, tmp_path):
    """The live model: the site's own 14 days, 80 trees per lead. The candidate: 14 later days
    of bags alone (``bags_only``), 20 trees, fitted on their first 80 %: fewer origins and fewer
    trees. Both are scored on the last 20 % of the bags, which neither has seen; with tolerance
    0 the candidate is refused.
    """
    early, whole = sites
    path = tmp_path / f"m{store.SUFFIX}"
    assert rt.retrain(path, [], early, LEADS, **{**SMALL, "n_estimators": 80}).swapped
    before = sha(path)
    bag = write_bag(tmp_path / "bag", whole, range(EARLY, TOTAL))
    result = rt.retrain(path, [bag], early, LEADS, tolerance=0.0, bags_only=True, **SMALL)
    _kept(path, before, result, Outcome.KEPT_WORSE)
    v = result.validation
    assert v["mae_new"] > v["mae_old"] and v["first_step"] > EARLY
    assert "worse than the live model's" in result.reason


# --------------------------------------------------------------------------- schedule
def test_the_schedule_retrains_every_period(sites, live, tmp_path):
    early, whole = sites
    path = copy_live(live, tmp_path)
    bags = tmp_path / "bags"
    nine_days = EARLY + 9 * STEPS_PER_DAY
    write_bag(bags / "gateway-1", whole, range(EARLY, nine_days))
    starts = []

    def run():  # validation is another test's: accept any finite candidate here
        starts.append(time.monotonic())
        return rt.retrain(path, [bags], early, LEADS, tolerance=9.0, bags_only=True, **SMALL)

    def on_result(result):
        if len(starts) == 2:  # the gateway recorded more between the second and third run
            write_bag(bags / "gateway-2", whole, range(nine_days, TOTAL))

    results = rt.run_schedule(0.5, run, max_runs=3, on_result=on_result)
    outcomes = [r.outcome for r in results]
    assert outcomes[1] is Outcome.KEPT_NO_NEW_DATA
    assert outcomes[0] is Outcome.SWAPPED and outcomes[2] is Outcome.SWAPPED, outcomes
    assert len(rt.read_log(path)) == 3
    assert all(b - a >= 0.5 - 1e-3 for a, b in zip(starts, starts[1:]))
    assert store.load(path).training["last_step"] == TOTAL - 1
    with pytest.raises(ValueError, match="every_s"):
        rt.run_schedule(0, run)
    assert rt.parse_period("24h") == 86400 and rt.parse_period("30m") == 1800
    assert rt.parse_period("1.5d") == 1.5 * 86400 and rt.parse_period("90") == 90
    with pytest.raises(ValueError, match="--every"):
        rt.parse_period("soon")


def test_ems_retrain_command_runs_on_a_schedule_and_prints_json(sites, live, tmp_path):
    early, whole = sites
    path = copy_live(live, tmp_path)
    bags = tmp_path / "bags"
    write_bag(bags / "gateway-1", whole, range(EARLY, TOTAL))
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([*sys.path, os.environ.get("PYTHONPATH", "")]),
    }
    args = ["--site", str(early), "--bags", str(bags), "--model", str(path), "--leads", str(LEADS)]
    proc = subprocess.run(
        [sys.executable, "-m", "ems_forecaster.retrain", *args, "--trees", "20"]
        + ["--every", "0.2s", "--runs", "2", "--json", "--bags-only", "--tolerance", "9"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [line["outcome"] for line in lines] == ["swapped", "kept_no_new_data"]
    assert len(rt.read_log(path)) == 2
    bad = subprocess.run(
        [sys.executable, "-m", "ems_forecaster.retrain", *args, "--every", "soon"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert bad.returncode == 2 and "--every: 'soon'" in bad.stderr


# ------------------------------------------------------------------------- hot reload
def test_the_forecaster_picks_up_a_swapped_model_without_a_restart(sites, live, tmp_path):
    early, whole = sites
    path = copy_live(live, tmp_path)
    params = {
        "site": str(early),
        "v_f": 1,
        "horizon": LEADS,
        "forecast": "point",
        "seed": 0,
        "model_path": str(path),
        "start_step": EARLY - 700,  # the first step fed below is a revision
    }
    heard = []
    service = make_forecast_service(params, progress=False, on_reload=lambda *a: heard.append(a))
    reference = make_forecast_service(
        {**params, "model_path": str(copy_live(live, tmp_path / "x"))}
    )
    reference.watcher = None  # the same model, never reloaded
    assert service.watcher is not None

    def feed(svc, row):
        return svc.on_observation(
            row + 1,
            whole.non_shiftable_load_kwh[row],
            whole.solar_generation_kwh[row],
            whole.exogenous[row],
        )

    rows = iter(range(EARLY - 700, TOTAL - 1))
    for row in [next(rows) for _ in range(700)]:
        assert np.array_equal(feed(service, row).point, feed(reference, row).point)
    # a retrain swaps a new model in while the forecaster runs
    bag = write_bag(tmp_path / "bag", whole, range(EARLY, EARLY + 10 * STEPS_PER_DAY))
    assert rt.retrain(path, [bag], early, LEADS, tolerance=9.0, bags_only=True, **SMALL).swapped
    new_model = store.load(path, LEADS)
    row = next(rows)
    issued = feed(service, row)
    assert service.watcher.reloads == 1 and heard[-1][0] and "reloaded" in heard[-1][1]
    # the reloaded model serves with the run's online corrections, not the file's own
    fresh = OnlineForecaster(new_model.with_corrections(corrections_of(params)), steps_per_hour=4)
    window = max(new_model.window, LEADS)
    for r in range(row - window + 1, row + 1):
        fresh.observe(
            r, whole.non_shiftable_load_kwh[r], whole.solar_generation_kwh[r], whole.exogenous[r]
        )
    assert np.array_equal(issued.point, fresh.forecast(row + 1, LEADS))
    assert not np.array_equal(issued.point, feed(reference, row).point)
    # a damaged file put in its place is refused: the new model keeps serving, and it says why
    good = path.read_bytes()
    damaged = tmp_path / "damaged"
    damaged.write_bytes(good[: len(good) // 2])
    os.replace(damaged, path)
    for _ in range(3):
        row = next(rows)
        fresh.observe(
            row,
            whole.non_shiftable_load_kwh[row],
            whole.solar_generation_kwh[row],
            whole.exogenous[row],
        )
        assert np.array_equal(feed(service, row).point, fresh.forecast(row + 1, LEADS))
    assert service.watcher.reloads == 1
    assert [ok for ok, _ in heard] == [True, False]  # said once, not at every revision
    assert "cannot serve" in heard[-1][1] and "keeping the model served" in heard[-1][1]
    # the same bytes again (a touch, a copy): nothing to reload
    restored = tmp_path / "restored"
    restored.write_bytes(good)
    os.replace(restored, path)
    row = next(rows)
    fresh.observe(
        row,
        whole.non_shiftable_load_kwh[row],
        whole.solar_generation_kwh[row],
        whole.exogenous[row],
    )
    assert np.array_equal(feed(service, row).point, fresh.forecast(row + 1, LEADS))
    assert service.watcher.reloads == 1 and len(heard) == 2


# --------------------------------------------------------------- a real gateway's bag
@pytest.mark.graph
def test_a_real_gateway_bag_reads_row_for_row(tmp_path):
    """The gateway node against its simulated Modbus devices (tests/test_gateway.py) records a
    bag; every observation in it becomes the history row of the step before it, with the
    site data's exogenous row, and a retrain on it says how much more history it needs.
    """
    from test_gateway import START, Nodes, SimSite, gateway_params, node_env

    from ems_sim.dataset import load_phase

    period, hours = 1.0, 8  # as tests/test_gateway.py: half-second hours miss readings under load
    epoch = time.time() + 8.0
    site = SimSite(tmp_path, epoch, period)
    nodes = Nodes(tmp_path, node_env())
    bag = tmp_path / "gateway_bag"
    try:
        nodes.start(
            "ems_gateway",
            "gateway_node",
            gateway_params(site.site_file(), bag, epoch, period, hours),
        )
        gateway = nodes.procs["gateway_node"]
        gateway.wait(hours * period + 40)
        assert gateway.returncode == 0, nodes.log("gateway_node")
    finally:
        nodes.stop()
        site.stop()
    read, reports = rt.read_bags([bag], step_minutes=60)
    assert len(read) == 1, reports
    ((report, rows),) = read
    assert report.status == "read" and report.dropped == 0 and report.observations >= hours - 2
    steps = rows.steps.tolist()
    assert steps == list(range(steps[0], steps[0] + len(steps))) and steps[0] >= START
    phase = load_phase("3", ["Building_11"])
    assert np.array_equal(rows.exogenous, phase.exogenous[rows.steps])
    assert np.all(rows.load >= 0) and np.all(np.isfinite(rows.net))
    history = rt.combine(None, read, 60)
    assert (history.first_step, history.last_step) == (steps[0], steps[-1])
    result = rt.retrain(tmp_path / f"m{store.SUFFIX}", [bag], None, 24, **SMALL)
    assert result.outcome is Outcome.KEPT_TOO_LITTLE_DATA and "needs at least" in result.reason
    assert not (tmp_path / f"m{store.SUFFIX}").exists()
