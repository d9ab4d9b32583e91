"""What the run's bag says: message counts, the last metrics report, the forecasts of the fan chart,
and the optimiser's solve times."""
from __future__ import annotations

import pathlib

import numpy as np
from rosbags.rosbag2 import Reader

from ems_sim.bag import ems_typestore

from .report import is_fan_origin


def read_run_bag(path: pathlib.Path, start: int) -> dict:
    store = ems_typestore()
    metrics, metrics_step, forecasts, counts = {}, -1, {}, {}
    solve_s, n_solves = 0.0, 0
    with Reader(path) as reader:
        for conn, _, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/ems/metrics":  # the newest report (timestamps tie at the end of a run)
                msg = store.deserialize_cdr(raw, conn.msgtype)
                if msg.step > metrics_step:
                    metrics_step = int(msg.step)
                    metrics = dict(zip(msg.names, (float(v) for v in msg.values)))
            elif conn.topic == "/ems/plan":
                msg = store.deserialize_cdr(raw, conn.msgtype)
                solve_s += float(msg.solve_time_s)
                n_solves += 1
            elif conn.topic == "/ems/forecast":
                msg = store.deserialize_cdr(raw, conn.msgtype)
                if not is_fan_origin(int(msg.origin_step), start):
                    continue
                forecasts[int(msg.origin_step)] = np.asarray(msg.scenarios).reshape(
                    int(msg.n_scenarios), len(msg.building_ids), int(msg.horizon))
    return {"metrics": metrics, "metrics_step": metrics_step, "forecasts": forecasts, "counts": counts,
            "solve_s": solve_s, "n_solves": n_solves}
