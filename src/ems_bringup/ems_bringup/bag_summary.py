"""What the run's bag says: message counts, the last metrics report, the forecasts of the fan chart
(the district's, `report.chart_fan`) and the revision plot, and the optimiser's solve times.
"""

from __future__ import annotations

import pathlib

import numpy as np

from ems_sim.bag import ems_typestore, read_bag

from .report import chart_fan, is_fan_origin


def read_run_bag(path: pathlib.Path, start: int, fan_hours: list[int] | None = None) -> dict:
    """What a run's report needs from its bag: counts, last metrics, forecasts, solve times."""
    store = ems_typestore()
    metrics, metrics_step, forecasts, points, counts = {}, -1, {}, {}, {}
    solve_s, n_solves = 0.0, 0
    for m in read_bag(path):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        if m.topic == "/ems/metrics":  # the newest report (timestamps tie at the end of a run)
            msg = store.deserialize_cdr(m.data, m.msgtype)
            if msg.step > metrics_step:
                metrics_step = int(msg.step)
                metrics = dict(zip(msg.names, (float(v) for v in msg.values)))
        elif m.topic == "/ems/plan":
            msg = store.deserialize_cdr(m.data, m.msgtype)
            solve_s += float(msg.solve_time_s)
            n_solves += 1
        elif m.topic == "/ems/forecast":
            # Copies: a decoded array is a view of its message's bytes, so keeping it would keep
            # every hour's whole fan alive (docs/results.md, "What a run holds in memory").
            msg = store.deserialize_cdr(m.data, m.msgtype)
            points[int(msg.origin_step)] = np.array(msg.point).reshape(
                len(msg.building_ids), int(msg.horizon)
            )
            if not (
                int(msg.origin_step) in fan_hours
                if fan_hours
                else is_fan_origin(int(msg.origin_step), start)
            ):
                continue
            forecasts[int(msg.origin_step)] = chart_fan(
                np.asarray(msg.scenarios).reshape(
                    int(msg.n_scenarios), len(msg.building_ids), int(msg.horizon)
                )
            )
    return {
        "metrics": metrics,
        "metrics_step": metrics_step,
        "forecasts": forecasts,
        "points": points,
        "counts": counts,
        "solve_s": solve_s,
        "n_solves": n_solves,
    }
