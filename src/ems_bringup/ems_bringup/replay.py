"""`ems replay BAG`: a recorded run's hours fed into new forecaster or optimiser configurations.

- ``--feed forecaster`` (open loop): the bag player republishes the recorded observations, exactly
  as recorded, into a forecaster of the new config; its forecasts are scored on the same hours as
  the recorded ones.
- ``--feed optimizer`` (re-plan): the community simulates the recorded hours again (loads, solar,
  tariff and weather from the bag, the same battery physics), the forecaster issues the recorded
  forecasts, and an optimiser of the new config plans. The same config gives the recorded plans
  bit for bit; another (v_O, switching costs, solver) gives new plans and their KPIs.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from ems_core.status import is_optimal
from ems_sim.bag import ems_typestore, read_bag
from ems_sim.bag_data import recorded_run

from .config import ConfigError, load_config, split_setting
from .offline import metrics_from_bag
from .outputs import FORECAST_METRICS, KPI_KEYS

RUN_KEYS = ("phase", "buildings", "horizon", "v_o")
FORCED = ("forecast", "replay_bag", "v_f", "start_step", "hours")


def replay_config(config, custom: dict, sets: list[str], feed: str, bag: pathlib.Path) -> dict:
    """The params file, then the recorded run's settings,
    then --set (hours are always the bag's).
    """
    run = recorded_run(bag)
    overrides = {k: custom[f"ems.{k}"] for k in RUN_KEYS if f"ems.{k}" in custom}
    user = dict(split_setting(item) for item in sets)
    overrides.update(user)
    overrides.update(start_step=run.start_step, hours=run.hours)
    if feed == "optimizer":
        from ems_forecaster.replay import RecordedForecasts

        clash = sorted(k for k in user if k in FORCED)
        if clash:
            raise ConfigError(
                f"{clash[0]}: set by the bag in a re-plan replay (its forecasts and hours)"
            )
        overrides.update(forecast="replay", replay_bag=str(bag), v_f=RecordedForecasts(bag).v_f)
    return load_config(config, overrides)


def _plans(bag) -> dict[int, np.ndarray]:
    store = ems_typestore()
    out = {}
    for m in read_bag(bag, ["/ems/plan"]):
        msg = store.deserialize_cdr(m.data, m.msgtype)
        if is_optimal(msg.status):
            out[int(msg.origin_step)] = np.array(msg.energy_kwh, float)  # not a view of the bytes
    return out


def compare_plans(recorded_bag, out: pathlib.Path) -> dict:
    """The replay's plans and KPIs against the recorded run's: how many plans are identical."""
    old, new = _plans(recorded_bag), _plans(out / "bag")
    common = sorted(set(old) & set(new))
    same = [k for k in common if old[k].shape == new[k].shape and np.array_equal(old[k], new[k])]
    diffs = [
        float(np.max(np.abs(old[k] - new[k]))) for k in common if old[k].shape == new[k].shape
    ]
    recorded = metrics_from_bag(recorded_bag)["final"]
    replayed = json.loads((out / "kpis.json").read_text())["kpis"]
    kpis = {k: {"recorded": recorded.get(k), "replayed": replayed.get(k)} for k in KPI_KEYS}
    return {
        "summary": {
            "recorded_plans": len(old),
            "replayed_plans": len(new),
            "compared": len(common),
            "identical": len(same),
            "max_abs_diff_kwh": max(diffs, default=None),
            "score_recorded": recorded.get("score"),
            "score_replayed": replayed.get("score"),
        },
        "kpis": kpis,
    }


def compare_forecasts(recorded_bag, new_bag) -> dict:
    """The forecast metrics of a new bag against the recorded bag's, effective and issued."""
    old, new = metrics_from_bag(recorded_bag)["final"], metrics_from_bag(new_bag)["final"]
    rows = {}
    for prefix in ("", "issued_"):
        for m in FORECAST_METRICS:
            if prefix + m in old or prefix + m in new:
                rows[prefix + m] = {
                    "recorded": old.get(prefix + m),
                    "replayed": new.get(prefix + m),
                }
    summary = {
        f"{k}_{side}": v[side]
        for k, v in rows.items()
        if not k.startswith("issued_")
        for side in ("recorded", "replayed")
    }
    return {"summary": summary, "metrics": rows}
