"""Retrain a site's forecaster on the planner host from what the gateway recorded. Pure core.

One retrain (:func:`retrain`):

1. **Read the bags** (:func:`read_bags`): every ``/ems/observation`` of one or more gateway bag
   folders (MCAP; a folder of bag folders, as the gateway's ``bag_dir``, is read bag by bag). The
   observation published at the start of step k carries step k-1's measured load, PV and net
   energy per building and its exogenous (weather, calendar) row, so it gives history row k-1.
   A step recorded twice (split or overlapping bags) is kept once, from the first bag in order.
   A bag that cannot be read, decoded or used (another site, buildings or step) is skipped and
   named with the reason; an observation with a non-finite or negative energy is dropped and
   counted. Nothing is dropped without a word in the :class:`BagReport`.
2. **Combine** with the site's own history (the site folder's series, optional): rows are
   aligned by step index (the gateway's step k is the site grid's step k, docs/site-format.md),
   a bag's row replaces the site's at the same step, and a bag whose calendar columns disagree
   with the site's on the steps both hold is skipped (it is not on the site's grid). Gaps of up to
   ``max_gap_steps`` are filled by linear interpolation; a longer gap cuts the history, and the
   newest piece is trained on.
3. **Train and validate**: :func:`~ems_forecaster.training.train_on_site` fits a candidate on
   the early part (time-ordered, causal features) and scores it on the newest held-out part,
   beside the same-time-yesterday forecast; the live model is scored on the same origins. The held
   out part is the last ``validation_fraction`` of the history, or, where the live model was
   fitted on part of that, the steps after its newest one (so neither model has seen them; fewer
   than a day and the leads of them: kept, too little data, until more are recorded). The
   candidate is accepted only if it trained, its forecasts are finite, and its MAE is at most
   ``(1 + tolerance)`` times the live model's (with ``beat_naive``, the same-time-yesterday
   MAE's too; without a usable live model, a finite candidate serves: no model, no forecast).
   The accepted model is then fitted on the whole history.
4. **Swap atomically** (:func:`swap_in`): the new model is written beside the live file under a
   temporary name, fsynced, loaded back (every member's sha256 checked), and renamed onto the
   live path (``os.replace``), the folder fsynced; a reader opens the old file or the new one,
   never a part. The replaced model stays beside it as ``<stem>.previous.model.zip``. Otherwise
   the live file is not touched, byte for byte.
5. **Log**: one JSON line per retrain in ``<stem>.retrain.jsonl`` beside the model (time, bags,
   rows, validation MAE old/new/naive, outcome, reason); :func:`run_schedule` repeats the
   retrain every period; :func:`main` is ``ems retrain``.

The forecaster picks a swapped model up without a restart (:class:`ems_forecaster.service.
ModelWatcher`). docs/retrain.md says how to run it on the planner host.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import enum
import fcntl
import json
import math
import os
import pathlib
import re
import sys
import threading
import time
import traceback
import uuid
from typing import Callable, Iterable, Sequence

import numpy as np

from ems_site.data import EXOGENOUS_COLUMNS, BatterySpec, CommunityData

from . import store

OBSERVATION_TOPIC = "/ems/observation"
TOLERANCE = 0.02
"""The candidate may be this much worse (relative MAE) than the live model and still replace it:
two fits on nearly the same data differ by noise, and a fresh model has seen the newest days."""
VALIDATION_FRACTION = 0.2
MAX_GAP_STEPS = 4
"""Missing steps in a row that are filled by interpolation (a site's default max_gap_steps)."""
LOG_SUFFIX = ".retrain.jsonl"
PREVIOUS = ".previous"
_CALENDAR = [EXOGENOUS_COLUMNS.index(c) for c in ("month", "hour", "day_type")]
_HOUR = EXOGENOUS_COLUMNS.index("hour")


class RetrainOutcome(str, enum.Enum):
    """What a retrain did: swapped the model in, or kept the old one and why."""

    SWAPPED = "swapped"
    KEPT_WORSE = "kept_worse"  # trained, but validated worse than the live model
    KEPT_FAILED = "kept_failed"  # the site, training, a forecast or the write failed
    KEPT_TOO_LITTLE_DATA = "kept_too_little_data"  # too few contiguous steps to train and validate
    KEPT_NO_NEW_DATA = "kept_no_new_data"  # nothing newer than the live model was trained on


# ------------------------------------------------------------------------------ bags
@dataclasses.dataclass
class BagReport:
    """What became of one bag folder: read (all or part of it), or skipped and why."""

    name: str
    status: str = "read"  # read | skipped
    observations: int = 0  # observation messages in the bag
    used: int = 0  # rows it gave the history (after duplicates and dropped ones)
    first_step: int | None = None  # history rows (observation step - 1)
    last_step: int | None = None
    dropped: int = 0  # observations with unusable values
    duplicates: int = 0  # steps an earlier bag (or this one) already gave
    notes: list[str] = dataclasses.field(default_factory=list)
    reason: str = ""  # why it was skipped

    def skip(self, reason: str) -> None:
        """Mark the bag skipped: none of its rows are used."""
        self.status, self.reason, self.used = "skipped", reason, 0


@dataclasses.dataclass
class BagRows:
    """One bag's rows: history row index (observation step - 1) -> values, in step order."""

    building_ids: tuple[str, ...]
    steps: np.ndarray  # [n] int
    load: np.ndarray  # [n, B]
    pv: np.ndarray  # [n, B]
    net: np.ndarray  # [n, B]: the measured net, battery included
    exogenous: np.ndarray  # [n, F], in EXOGENOUS_COLUMNS order
    price: np.ndarray  # [n]
    carbon: np.ndarray  # [n]
    batteries: tuple[BatterySpec, ...]


def bag_folders(path) -> list[pathlib.Path]:
    """``path`` if it is a bag folder, else its sub-folders (a gateway's ``bag_dir``), by name."""
    from ems_sim.bag import BagError, NotABagFolder, open_bag_folder

    path = pathlib.Path(path)
    try:
        return [open_bag_folder(path)]
    except NotABagFolder:
        return sorted(p for p in path.iterdir() if p.is_dir())
    except BagError:
        if path.is_dir() and not (path / "metadata.yaml").exists():
            return sorted(p for p in path.iterdir() if p.is_dir())
        return [path]  # a damaged bag: read_bags names it


def _decode_bag(path: pathlib.Path, report: BagReport):
    """The bag's observations, decoded, or None (the report says why)."""
    from ems_sim.bag import BagError, ems_typestore, open_bag_folder, read_bag

    types = ems_typestore()
    out = []
    try:
        open_bag_folder(path)
        for i, m in enumerate(read_bag(path, [OBSERVATION_TOPIC])):
            try:
                out.append(types.deserialize_cdr(m.data, m.msgtype))
            except Exception as exc:  # rosbags' SerdeError and the struct/Unicode errors under it
                report.skip(
                    f"observation message {i} (t = {m.log_time_ns} ns) cannot be decoded "
                    f"({type(exc).__name__}: {exc})"
                )
                return None
    except BagError as exc:
        report.skip(f"not a readable bag ({exc.why})")
        return None
    except OSError as exc:
        report.skip(f"not a readable bag ({exc})")
        return None
    report.observations = len(out)
    recorded = _recorded_count(path)
    if recorded is not None and recorded > len(out):
        report.notes.append(
            f"{len(out)} of the {recorded} recorded observations read (a file cut short or "
            "damaged: the rest is lost)"
        )
    return out


def _recorded_count(path: pathlib.Path) -> int | None:
    """The observation count metadata.yaml records (None if it does not say)."""
    from ems_sim.bag import BagError, read_info  # the one reader of metadata.yaml

    try:
        info = read_info(path) or {}
        for entry in info.get("topics_with_message_count") or []:
            if entry["topic_metadata"]["name"] == OBSERVATION_TOPIC:
                return int(entry["message_count"])
    except (BagError, KeyError, TypeError, ValueError):
        return None
    return None


def _bag_rows(path: pathlib.Path, report: BagReport, step_minutes: int | None) -> BagRows | None:
    """One bag's usable rows in step order, or None (skipped: the report says why)."""
    observations = _decode_bag(path, report)
    if observations is None:
        return None
    if not observations:
        report.skip("no observation in the bag")
        return None
    ids = tuple(observations[-1].building_ids)
    names = tuple(observations[-1].exogenous_names)
    if sorted(names) != sorted(EXOGENOUS_COLUMNS):
        report.skip(
            f"exogenous_names: {list(names)[:3]}... are not the forecaster's columns "
            f"({list(EXOGENOUS_COLUMNS)[:3]}...)"
        )
        return None
    order = [names.index(c) for c in EXOGENOUS_COLUMNS]
    rows: dict[int, tuple] = {}
    for o in observations:
        step = int(o.step) - 1
        why = _unusable(o, ids, names)
        if why:
            report.dropped += 1
            if report.dropped <= 3:
                report.notes.append(f"observation of step {int(o.step)} dropped: {why}")
            continue
        if step in rows:
            report.duplicates += 1
            continue
        rows[step] = o
    if report.dropped > 3:
        report.notes.append(f"{report.dropped} observations dropped in all")
    if not rows:
        report.skip(f"none of its {len(observations)} observations is usable")
        return None
    steps = np.array(sorted(rows), dtype=np.int64)
    obs = [rows[int(k)] for k in steps]

    def stack(field):
        return np.array([np.asarray(getattr(o, field), float) for o in obs])

    exogenous = stack("exogenous_values")[:, order]
    if step_minutes is not None and steps.size > 1:
        consecutive = np.flatnonzero(np.diff(steps) == 1)
        if consecutive.size:
            advance = np.mod(np.diff(exogenous[:, _HOUR])[consecutive], 24)
            median = float(np.median(advance))
            if not math.isclose(median, step_minutes / 60.0, rel_tol=1e-6):
                report.skip(
                    f"its calendar 'hour' advances {median:g} h per step; the site's step is "
                    f"{step_minutes} min (a gateway of another step?)"
                )
                return None
    first = obs[-1]
    batteries = tuple(
        BatterySpec(float(c), float(p), float(e), 1e-5, 0.0)
        for c, p, e in zip(first.capacity_kwh, first.nominal_power_kw, first.efficiency)
    )
    return BagRows(
        ids,
        steps,
        stack("non_shiftable_load_kwh"),
        stack("solar_generation_kwh"),
        stack("net_consumption_kwh"),
        exogenous,
        np.array([float(o.previous_price_per_kwh) for o in obs]),
        np.array([float(o.previous_carbon_kg_per_kwh) for o in obs]),
        batteries,
    )


def _unusable(o, ids: tuple, names: tuple) -> str:
    """Why an observation cannot be a history row ('' if it can)."""
    if int(o.step) < 1:
        return "step 0 carries no measured step"
    if tuple(o.building_ids) != ids:
        return f"building_ids {list(o.building_ids)}, the bag's newest {list(ids)}"
    if tuple(o.exogenous_names) != names:
        return "exogenous_names differ from the bag's newest observation's"
    for field in ("non_shiftable_load_kwh", "solar_generation_kwh", "net_consumption_kwh"):
        values = np.asarray(getattr(o, field), float)
        if values.shape != (len(ids),):
            return f"{field}: {values.size} values for {len(ids)} buildings"
        if not np.all(np.isfinite(values)):
            return f"{field}: non-finite value"
        if field != "net_consumption_kwh" and np.any(values < 0):
            return f"{field}: negative value {values.min()!r}"
    values = np.asarray(o.exogenous_values, float)
    if values.shape != (len(names),) or not np.all(np.isfinite(values)):
        return "exogenous_values: missing or non-finite"
    return ""


def read_bags(
    paths: Iterable, step_minutes: int | None = None
) -> tuple[list[tuple[BagReport, BagRows]], list[BagReport]]:
    """Every bag folder under ``paths`` (bag folders or folders of them): the (report, rows) of
    each readable one, in order of their first step, and the reports of all (skipped ones too).

    ``step_minutes``: the site's step; a bag whose calendar advances at another step is skipped.
    """
    reports, read = [], []
    for folder in (f for p in paths for f in bag_folders(p)):
        report = BagReport(folder.name)
        reports.append(report)
        rows = _bag_rows(folder, report, step_minutes)
        if rows is not None:
            read.append((report, rows))
    read.sort(key=lambda item: int(item[1].steps[0]))
    return read, reports


# --------------------------------------------------------------------------- history
@dataclasses.dataclass
class History:
    """The history a retrain fits on: contiguous steps ``first_step`` .. ``first_step + T - 1``."""

    data: CommunityData  # arrays [T, ...]; phase = the site's name
    first_step: int
    filled: int  # steps filled by interpolation
    from_bags: int  # rows from bags
    from_site: int  # rows from the site's own history
    notes: list[str]

    @property
    def last_step(self) -> int:
        """The newest step of the history."""
        return self.first_step + self.data.n_steps - 1


def combine(
    site: CommunityData | None,
    bags: list[tuple[BagReport, BagRows]],
    step_minutes: int,
    name: str = "site",
    max_gap_steps: int = MAX_GAP_STEPS,
) -> History | None:
    """The site's rows (if given) and the bags' rows on one grid of steps, newest piece; None
    when there is no row at all.
    """
    notes: list[str] = []
    ids = bags[-1][1].building_ids if bags else (site.building_ids if site else ())
    if site is not None and not set(ids) <= set(site.building_ids):
        lacks = sorted(set(ids) - set(site.building_ids))
        notes.append(f"site history not used: it lacks buildings {lacks} that the gateway records")
        site = None
    if site is not None:
        site = site.select(list(ids))
    rows: dict[int, tuple] = {}  # step -> (load, pv, exogenous, price, carbon, source)
    if site is not None:
        for k in range(site.n_steps):
            rows[k] = (
                site.non_shiftable_load_kwh[k],
                site.solar_generation_kwh[k],
                site.exogenous[k],
                site.price_per_kwh[k],
                site.carbon_kg_per_kwh[k],
                "site",
            )
    batteries = site.batteries if site is not None else None
    seen: set[int] = set()
    for report, bag in bags:
        if tuple(sorted(bag.building_ids)) != tuple(sorted(ids)):
            report.skip(f"buildings {list(bag.building_ids)}, the history's {list(ids)}")
            continue
        col = [bag.building_ids.index(b) for b in ids]
        if site is not None:
            both = [i for i, k in enumerate(bag.steps) if int(k) < site.n_steps]
            if both:
                mine = bag.exogenous[both][:, _CALENDAR]
                theirs = site.exogenous[bag.steps[both]][:, _CALENDAR]
                bad = np.flatnonzero(np.any(np.abs(mine - theirs) > 1e-6, axis=1))
                if bad.size:
                    i = both[int(bad[0])]
                    k = int(bag.steps[i])
                    report.skip(
                        f"not on the site's grid: at step {k} its calendar (month, hour, "
                        f"day_type) is {bag.exogenous[i, _CALENDAR].tolist()}, the site's "
                        f"{site.exogenous[k, _CALENDAR].tolist()}"
                    )
                    continue
        used = 0
        for i, k in enumerate(bag.steps):
            k = int(k)
            if k in seen:
                report.duplicates += 1
                continue
            seen.add(k)
            rows[k] = (
                bag.load[i, col],
                bag.pv[i, col],
                bag.exogenous[i],
                bag.price[i],
                bag.carbon[i],
                report.name,
            )
            used += 1
        report.used = used
        report.first_step, report.last_step = int(bag.steps[0]), int(bag.steps[-1])
        if report.duplicates:
            report.notes.append(f"{report.duplicates} steps already read from another bag")
        if batteries is None:
            batteries = tuple(bag.batteries[c] for c in col)
    if not rows:
        return None
    steps = np.array(sorted(rows), dtype=np.int64)
    gaps = np.flatnonzero(np.diff(steps) > max_gap_steps + 1)
    first = int(steps[gaps[-1] + 1]) if gaps.size else int(steps[0])
    if gaps.size:
        before = int(steps[gaps[-1]])
        notes.append(
            f"a gap of {first - before - 1} steps (steps {before + 1}..{first - 1}) cuts the "
            f"history: the {int(np.sum(steps <= before))} steps before it are not used"
        )
    steps = steps[steps >= first]
    last = int(steps[-1])
    n = last - first + 1
    b, f = len(ids), len(EXOGENOUS_COLUMNS)
    load, pv = np.full((n, b), np.nan), np.full((n, b), np.nan)
    exogenous = np.full((n, f), np.nan)
    price, carbon = np.full(n, np.nan), np.full(n, np.nan)
    sources = {"site": 0, "bag": 0}
    for k in steps:
        r = rows[int(k)]
        i = int(k) - first
        load[i], pv[i], exogenous[i], price[i], carbon[i] = r[:5]
        sources["site" if r[5] == "site" else "bag"] += 1
    missing = np.isnan(price)
    filled = int(missing.sum())
    if filled:
        known = np.flatnonzero(~missing)
        where = np.flatnonzero(missing)
        for a in (load, pv, exogenous):
            for j in range(a.shape[1]):
                a[where, j] = np.interp(where, known, a[known, j])
        for a in (price, carbon):
            a[where] = np.interp(where, known, a[known])
        notes.append(
            f"{filled} missing steps (gaps up to {max_gap_steps}) filled by interpolation"
        )
    data = CommunityData(
        name,
        tuple(ids),
        load,
        pv,
        price,
        carbon,
        exogenous,
        batteries or tuple(BatterySpec(1.0, 1.0, 0.9, 1e-5, 0.0) for _ in ids),
        step_minutes=int(step_minutes),
    )
    return History(data, first, filled, sources["bag"], sources["site"], notes)


# ------------------------------------------------------------------------- result, log
@dataclasses.dataclass
class RetrainResult:
    """One retrain: what it did and why, on what, and the validation numbers."""

    outcome: RetrainOutcome
    reason: str
    model: str
    time: str = ""  # UTC, ISO 8601, when it started
    seconds: float = 0.0
    bags: list[BagReport] = dataclasses.field(default_factory=list)
    rows: int = 0  # steps of history fitted on
    buildings: list[str] = dataclasses.field(default_factory=list)
    first_step: int | None = None
    last_step: int | None = None
    rows_from_bags: int = 0
    rows_from_site: int = 0
    filled: int = 0
    notes: list[str] = dataclasses.field(default_factory=list)
    validation: dict = dataclasses.field(default_factory=dict)

    @property
    def swapped(self) -> bool:
        """Whether the new model replaced the live one."""
        return self.outcome is RetrainOutcome.SWAPPED

    def to_dict(self) -> dict:
        """The result as the log records it (JSON types only)."""
        out = dataclasses.asdict(self)
        out["outcome"] = self.outcome.value
        return out

    def summary(self) -> str:
        """One line for a person: the outcome, the reason and the MAEs."""
        v = self.validation
        maes = ", ".join(
            f"{k} {v[k]:.4f}" for k in ("mae_new", "mae_old", "mae_same_time_yesterday") if k in v
        )
        return f"{self.outcome.value}: {self.reason}" + (f" (MAE {maes} kWh)" if maes else "")


def _stem(path: pathlib.Path) -> str:
    name = path.name
    return name[: -len(store.SUFFIX)] if name.endswith(store.SUFFIX) else path.stem


def log_path(model_path) -> pathlib.Path:
    """The retrain log beside the model: ``<stem>.retrain.jsonl``."""
    path = pathlib.Path(model_path)
    return path.with_name(_stem(path) + LOG_SUFFIX)


def previous_path(model_path) -> pathlib.Path:
    """Where the model a swap replaced is kept: ``<stem>.previous.model.zip``."""
    path = pathlib.Path(model_path)
    return path.with_name(_stem(path) + PREVIOUS + store.SUFFIX)


def read_log(model_path) -> list[dict]:
    """Every retrain the log beside the model records, oldest first."""
    path = log_path(model_path)
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _append_log(result: RetrainResult) -> None:
    path = log_path(result.model)
    line = json.dumps(result.to_dict(), default=_json_default) + "\n"
    with open(path, "a") as handle:
        handle.write(line)
        handle.flush()
        os.fsync(handle.fileno())


def _json_default(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    return str(value)


# ------------------------------------------------------------------------------ swap
def _fsync_dir(folder: pathlib.Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def swap_in(model, path, n_leads: int | None = None) -> None:
    """Put ``model`` at ``path`` atomically and durably; the replaced file is kept beside it
    (:func:`previous_path`). A failure leaves ``path`` as it was.
    """
    path = pathlib.Path(path)
    folder = path.parent
    tmp = folder / f".{path.name}.retrain-{os.getpid()}-{uuid.uuid4().hex[:8]}.partial"
    try:
        store.save(model, tmp)  # itself written beside tmp and renamed: tmp is whole
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        store.load(tmp, n_leads)  # what readers will open: every member's sha256 checked
        if path.exists():
            keep = folder / f".{previous_path(path).name}.{uuid.uuid4().hex[:8]}.partial"
            os.link(path, keep)
            os.replace(keep, previous_path(path))
        os.replace(tmp, path)
        _fsync_dir(folder)
    finally:
        tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------- retrain
def _load_site(site, bags_only: bool):
    """(CommunityData or None, name, step_minutes, max_gap_steps) of ``site``."""
    if isinstance(site, CommunityData):
        return (None if bags_only else site), site.phase, site.step_minutes, MAX_GAP_STEPS
    from ems_site.format import read
    from ems_site.loader import load_site

    spec = read(str(site))
    data = None if bags_only else load_site(str(site))
    return data, spec.name, spec.step_minutes, spec.max_gap_steps


def _current(path: pathlib.Path, n_leads: int, steps_per_hour: int):
    """(the live model cut to ``n_leads``, None) or (None, why it cannot be compared)."""
    if not path.exists():
        return None, "no live model yet"
    try:
        model = store.load(path, n_leads)
        model.require_steps_per_hour(steps_per_hour)
        if tuple(model.exogenous_names) != EXOGENOUS_COLUMNS:
            raise ValueError("exogenous_names: not the site's columns")
    except ValueError as exc:  # ModelFileError too
        return None, f"live model unusable ({exc})"
    if model.n_leads > n_leads:
        model = store.truncated(model, n_leads)
    return model, ""


def _trained_until(model, site_name: str) -> int | None:
    """The newest step the live model was fitted on: a retrain records it; a model of
    ``ems train --site`` on this site was fitted on its steps 0 .. hours-1; else None.
    """
    if model is None:
        return None
    training = model.training
    if training.get("last_step") is not None:
        return int(training["last_step"])
    if training.get("phase") == site_name and training.get("hours"):
        return int(training["hours"]) - 1
    return None


def _mae(model, data: CommunityData, origins: np.ndarray, n_leads: int) -> float:
    net = data.uncontrollable_net_load_kwh
    forecast = model.predict_origins(
        data.non_shiftable_load_kwh, data.solar_generation_kwh, data.exogenous, origins, n_leads
    )
    actual = net[origins[:, None] + np.arange(n_leads)].transpose(0, 2, 1)
    return float(np.abs(forecast - actual).mean())


def retrain(
    model_path,
    bags: Sequence,
    site=None,
    n_leads: int | None = None,
    seed: int = 0,
    tolerance: float = TOLERANCE,
    validation_fraction: float = VALIDATION_FRACTION,
    bags_only: bool = False,
    force: bool = False,
    beat_naive: bool = False,
    progress: bool = False,
    log: bool = True,
    **model_options,
) -> RetrainResult:
    """Retrain the model at ``model_path`` from ``bags`` (and ``site``'s own history), swap it
    in if it validates, log the result beside the model; never raises for a failed retrain.

    ``site``: a site folder (or a CommunityData): its step, name, gap rule and, unless
    ``bags_only``, its history. Without it the step is read from the bags' calendar.
    ``n_leads``: default 24 h of steps. ``force``: retrain even without new steps.
    ``beat_naive``: the candidate must also be within ``tolerance`` of the same-time-yesterday
    forecast (by default that MAE is only reported; without a usable live model any candidate
    that trains and forecasts finite values is accepted: no model serves no forecast).
    ``model_options``: NetLoadForecaster options (e.g. ``n_estimators``).
    """
    path = pathlib.Path(model_path)
    started = time.monotonic()
    result = RetrainResult(
        RetrainOutcome.KEPT_FAILED,
        "",
        str(path),
        datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    )
    lock = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = open(path.with_name(_stem(path) + ".retrain.lock"), "a")
        fcntl.flock(lock, fcntl.LOCK_EX)  # one retrain of a model at a time (timer and a person)
        outcome, reason = _retrain(
            result,
            path,
            bags,
            site,
            n_leads,
            seed,
            tolerance,
            validation_fraction,
            bags_only,
            force,
            beat_naive,
            progress,
            model_options,
        )
        result.outcome, result.reason = outcome, reason
    except Exception as exc:  # noqa: BLE001 — a failed retrain keeps the model and says why
        result.outcome = RetrainOutcome.KEPT_FAILED
        where = traceback.extract_tb(exc.__traceback__)[-1]
        result.reason = (
            f"{type(exc).__name__}: {exc} (at {pathlib.Path(where.filename).name}:{where.lineno})"
        )
    finally:
        result.seconds = round(time.monotonic() - started, 3)
        if log:
            try:
                _append_log(result)
            except OSError as exc:
                result.notes.append(f"the log could not be written ({exc})")
        if lock is not None:
            fcntl.flock(lock, fcntl.LOCK_UN)
            lock.close()
    return result


def _retrain(
    result: RetrainResult,
    path: pathlib.Path,
    bag_paths,
    site,
    n_leads,
    seed,
    tolerance,
    validation_fraction,
    bags_only,
    force,
    beat_naive,
    progress,
    model_options,
) -> tuple[RetrainOutcome, str]:
    from .model import NetLoadForecaster
    from .training import train_on_site

    K = RetrainOutcome
    site_data, name, step_minutes, max_gap = (None, "site", None, MAX_GAP_STEPS)
    if site is not None:
        try:
            site_data, name, step_minutes, max_gap = _load_site(site, bags_only)
        except ValueError as exc:  # SiteError
            return K.KEPT_FAILED, f"site: {exc}"
    read, result.bags = read_bags(bag_paths, step_minutes)
    if step_minutes is None:
        step_minutes = _step_of_bags(read)
    history = combine(site_data, read, step_minutes, name, max_gap)
    skipped = [b for b in result.bags if b.status == "skipped"]
    if skipped:
        result.notes.append(
            f"{len(skipped)} bag(s) skipped: "
            + "; ".join(f"{b.name}: {b.reason}" for b in skipped)
        )
    if history is None:
        return K.KEPT_TOO_LITTLE_DATA, "no usable history: " + (
            "no bag could be read" if result.bags else "no bag found"
        )
    data = history.data
    result.notes += history.notes
    result.rows, result.buildings = data.n_steps, list(data.building_ids)
    result.first_step, result.last_step = history.first_step, history.last_step
    result.rows_from_bags, result.rows_from_site = history.from_bags, history.from_site
    result.filled = history.filled
    s = data.steps_per_hour
    n_leads = 24 * s if n_leads is None else int(n_leads)
    current, why_not = _current(path, n_leads, s)
    trained_until = _trained_until(current, name)
    if current is not None and not force and trained_until is not None:
        if history.last_step <= trained_until:
            return K.KEPT_NO_NEW_DATA, (
                f"no step newer than the live model's last ({trained_until}); the newest is "
                f"{history.last_step}"
            )
    window = NetLoadForecaster(n_leads, steps_per_hour=s).window
    need = window + n_leads
    split = int(data.n_steps * (1 - validation_fraction))
    day = 24 * s
    note = ""
    if trained_until is not None:  # validate on steps the live model has not seen: a fair race
        new_from = trained_until + 1 - history.first_step
        if new_from > split:
            unseen = data.n_steps - new_from
            if unseen < n_leads + day:
                return K.KEPT_TOO_LITTLE_DATA, (
                    f"{max(0, unseen)} steps newer than the live model's training (to step "
                    f"{trained_until}); validating on steps it has not seen needs "
                    f"{n_leads + day} (a day and {n_leads} leads)"
                )
            split = new_from
    elif current is not None:
        note = "; the live model's training steps are unknown: it may have seen these"
    minimum = need + n_leads + 1
    if split < need or data.n_steps - split < n_leads + 1:
        return K.KEPT_TOO_LITTLE_DATA, (
            f"history: {data.n_steps} contiguous steps (steps {history.first_step}.."
            f"{history.last_step}), a validated retrain needs at least "
            f"{math.ceil(minimum / (1 - validation_fraction))} ({need} to train: a week and "
            f"{n_leads} leads, then {validation_fraction:.0%} held out)"
            + ("; " + "; ".join(history.notes) if history.notes else "")
        )
    fraction = (data.n_steps - split - 0.5) / data.n_steps  # train_on_site's split is then `split`
    model, report = train_on_site(
        data, n_leads, seed, None, progress, validation_fraction=fraction, **model_options
    )
    if report.get("train_steps") != split:  # a guard: train_on_site splits as computed above
        raise RuntimeError(f"train_on_site split at {report.get('train_steps')}, not {split}")
    origins = np.arange(max(split, window), data.n_steps - n_leads + 1)
    validation = {
        "first_step": history.first_step + split,
        "origins": int(origins.size),
        "train_steps": split,
        "mae_new": report["validation_mae"],
        "mae_same_time_yesterday": report["validation_mae_same_time_yesterday"],
    }
    result.validation = validation
    if not math.isfinite(validation["mae_new"]):
        return K.KEPT_FAILED, "the candidate's validation forecasts are not finite"
    check = model.predict_origins(
        data.non_shiftable_load_kwh,
        data.solar_generation_kwh,
        data.exogenous,
        origins[-min(origins.size, day) :],
        n_leads,
        adapt=False,
    )
    if not np.all(np.isfinite(check)):
        return K.KEPT_FAILED, "the model fitted on the whole history forecasts non-finite values"
    naive = validation["mae_same_time_yesterday"]
    where = f"({validation['origins']} origins from step {validation['first_step']}){note}"
    bars = []  # (what, its MAE): the candidate may be at most (1 + tolerance) times each
    if current is not None:
        validation["mae_old"] = _mae(current, data, origins, n_leads)
        bars.append(("the live model", validation["mae_old"]))
    else:
        result.notes.append(f"{why_not}: nothing to compare with but same-time-yesterday")
    if beat_naive:
        bars.append(("same-time-yesterday", naive))
    for against, baseline in bars:
        if not validation["mae_new"] <= baseline * (1 + tolerance):
            return K.KEPT_WORSE, (
                f"the candidate's validation MAE {validation['mae_new']:.4f} kWh is worse than "
                f"{against}'s {baseline:.4f} by more than {tolerance:.0%} {where}"
            )
    model.training = {
        **model.training,
        "first_step": history.first_step,
        "last_step": history.last_step,
        "bags": sorted(b.name for b in result.bags if b.status == "read" and b.used),
    }
    swap_in(model, path, n_leads)
    if current is None:
        return K.SWAPPED, (
            f"{why_not}: accepted with validation MAE {validation['mae_new']:.4f} kWh "
            f"(same-time-yesterday {naive:.4f}) {where}"
        )
    return K.SWAPPED, (
        f"validation MAE {validation['mae_new']:.4f} kWh against the live model's "
        f"{validation['mae_old']:.4f} (same-time-yesterday {naive:.4f}) {where}"
    )


def _step_of_bags(read) -> int:
    """The step (minutes) the bags' calendar advances by, without a site to say it."""
    advances = []
    for _, rows in read:
        consecutive = np.flatnonzero(np.diff(rows.steps) == 1)
        advances += np.mod(np.diff(rows.exogenous[:, _HOUR])[consecutive], 24).tolist()
    if not advances:
        return 60
    return int(round(float(np.median(advances)) * 60))


# -------------------------------------------------------------------------- schedule
def run_schedule(
    every_s: float,
    run: Callable[[], RetrainResult],
    max_runs: int | None = None,
    stop: threading.Event | None = None,
    on_result: Callable[[RetrainResult], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> list[RetrainResult]:
    """Call ``run`` now and then every ``every_s`` seconds (on a fixed grid: a slow retrain does
    not shift the next ones; a missed slot is skipped, not caught up) until ``max_runs`` runs or
    ``stop`` is set. ``on_result`` gets each result. Returns the results.
    """
    if not every_s > 0:
        raise ValueError(f"every_s: must be > 0, got {every_s}")
    stop = stop or threading.Event()
    results: list[RetrainResult] = []
    start = clock()
    k = 0
    while not stop.is_set() and (max_runs is None or len(results) < max_runs):
        result = run()
        results.append(result)
        if on_result is not None:
            on_result(result)
        if max_runs is not None and len(results) >= max_runs:
            break
        k = max(k + 1, math.floor((clock() - start) / every_s) + 1)
        stop.wait(max(0.0, start + k * every_s - clock()))
    return results


# ------------------------------------------------------------------------------- CLI
_UNITS = {"s": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0, "d": 86400.0}


def parse_period(text: str) -> float:
    """A period like ``24h``, ``30m``, ``90s``, ``1d`` or plain seconds, in seconds."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(s|m|min|h|d)?\s*", str(text))
    if not match or float(match.group(1)) <= 0:
        raise ValueError(f"--every: {text!r}: expected a period like 24h, 30m, 90s or 1d")
    return float(match.group(1)) * _UNITS[match.group(2) or "s"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ems retrain",
        description="Retrain the site's forecaster from the gateway's bags; swap it in "
        "atomically if it validates, else keep the live model and say why (docs/retrain.md).",
    )
    parser.add_argument("--site", required=True, help="the site folder (docs/site-format.md)")
    parser.add_argument(
        "--bags",
        required=True,
        action="append",
        help="a bag folder or a folder of them (the gateway's bag_dir); repeatable",
    )
    parser.add_argument(
        "--model",
        help="the live model file to replace (default: the site model `ems run --site` serves)",
    )
    parser.add_argument("--leads", type=int, help="forecast leads in steps (default: 24 h)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trees", type=int, help="LightGBM trees per lead (default: 100)")
    parser.add_argument(
        "--tolerance",
        type=float,
        default=TOLERANCE,
        help="relative MAE the candidate may lose to the live model (default: 0.02)",
    )
    parser.add_argument(
        "--validation-fraction", type=float, default=VALIDATION_FRACTION, help="default: 0.2"
    )
    parser.add_argument(
        "--bags-only", action="store_true", help="do not add the site folder's own history"
    )
    parser.add_argument("--force", action="store_true", help="retrain even without new steps")
    parser.add_argument(
        "--beat-same-time-yesterday",
        action="store_true",
        help="refuse a candidate worse than the same-time-yesterday forecast too",
    )
    parser.add_argument(
        "--every", help="retrain every period (24h, 30m, 1d, seconds) until stopped"
    )
    parser.add_argument("--once", action="store_true", help="retrain once (the default)")
    parser.add_argument("--runs", type=int, help="with --every: stop after this many retrains")
    parser.add_argument("--json", action="store_true", help="print each result as a JSON line")
    return parser


def main(argv=None) -> int:
    """``ems retrain``: exit 0 when the model was swapped or kept for a reason (worse, too little
    or no new data), 1 when a retrain failed, 2 on a usage error.
    """
    args = _parser().parse_args(argv)
    for option, value, low in (
        ("--leads", args.leads, 1),
        ("--trees", args.trees, 1),
        ("--runs", args.runs, 1),
    ):
        if value is not None and value < low:
            print(f"ems retrain: {option}: must be >= {low}", file=sys.stderr)
            return 2
    if not 0 < args.validation_fraction < 1 or not args.tolerance >= 0:
        print("ems retrain: --validation-fraction in (0, 1), --tolerance >= 0", file=sys.stderr)
        return 2
    try:
        every = None if args.once or not args.every else parse_period(args.every)
        model = args.model or _default_model(args.site, args.leads, args.seed)
    except ValueError as exc:
        print(f"ems retrain: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    options = {} if args.trees is None else {"n_estimators": args.trees}

    def once() -> RetrainResult:
        return retrain(
            model,
            args.bags,
            args.site,
            args.leads,
            args.seed,
            args.tolerance,
            args.validation_fraction,
            args.bags_only,
            args.force,
            args.beat_same_time_yesterday,
            **options,
        )

    def show(result: RetrainResult) -> None:
        if args.json:
            print(json.dumps(result.to_dict(), default=_json_default), flush=True)
        else:
            print(f"ems retrain: {result.model}: {result.summary()}", flush=True)
            for note in result.notes:
                print(f"  {note}", flush=True)

    if every is None:
        results = [once()]
        show(results[0])
    else:
        stop = threading.Event()
        import signal

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        results = run_schedule(every, once, args.runs, stop, show)
    return 1 if results and results[-1].outcome is RetrainOutcome.KEPT_FAILED else 0


def _default_model(site, n_leads, seed) -> str:
    """The site model path `ems run --site SITE` serves (store.site_model_path)."""
    from ems_site.loader import load_site

    data = load_site(str(site))
    leads = 24 * data.steps_per_hour if n_leads is None else int(n_leads)
    return str(store.site_model_path(data, leads, seed))


if __name__ == "__main__":
    sys.exit(main())
