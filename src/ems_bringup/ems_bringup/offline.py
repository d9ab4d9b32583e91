"""Offline analysis of a bag alone: `ems metrics BAG` and `ems report` without the run's files.

Every metric and KPI is recomputed from the bag.

The bag's observations and forecasts go through the metrics node's own core (`MetricsService`),
in the order the community recorded them, so the result equals what the node published online
(its last /ems/metrics report is in the bag to compare). The run's horizon comes from the
forecasts (H_F - v_F + 1), its end from the last observation.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pandas as pd

from ems_metrics.kpis import KpiTracker
from ems_metrics.service import MetricsService
from ems_sim.bag import ems_typestore, read_bag

DAY = 24


def _messages(bag):
    store = ems_typestore()
    for m in read_bag(bag, ["/ems/observation", "/ems/forecast", "/ems/metrics"]):
        yield m.topic, store.deserialize_cdr(m.data, m.msgtype)


def run_horizon(bag) -> int:
    """The run's planning horizon, from the bag's first forecast (H_F - v_F + 1)."""
    for topic, msg in _messages(bag):
        if topic == "/ems/forecast":
            return int(msg.horizon) - (int(msg.next_origin_step) - int(msg.origin_step)) + 1
    raise ValueError(f"bag: {bag} has no /ems/forecast message: cannot tell the horizon")


def metrics_from_bag(bag: str | pathlib.Path, data=None) -> dict:
    """{"final": offline metrics, "online": the last report on /ems/metrics, "daily": DataFrame}.

    daily: per day of observed steps, that day's own KPIs (normalised by the same day without
    batteries) and the cumulative score and MAE at the day's end. ``data``: the site's
    CommunityData, for its load-factor windows and export price (as the metrics node has them).
    """
    bag = pathlib.Path(bag)
    observations = [msg for topic, msg in _messages(bag) if topic == "/ems/observation"]
    if not observations:
        raise ValueError(f"bag: {bag} has no /ems/observation message")
    horizon, end = run_horizon(bag), int(observations[-1].step)
    service = (
        MetricsService(horizon, end_step=end)
        if data is None
        else MetricsService.for_data(horizon, end, data)
    )
    per_day = DAY if data is None else DAY * data.steps_per_hour
    online, online_step, rows = {}, -1, []
    day_kpis, day_start = KpiTracker(), None
    for topic, msg in _messages(bag):
        if topic == "/ems/forecast":
            try:
                service.on_forecast_msg(msg)
            except ValueError:
                pass  # the node rejected it too
        elif topic == "/ems/metrics":
            if msg.step > online_step:
                online_step, online = int(msg.step), dict(zip(msg.names, map(float, msg.values)))
        else:
            report = service.on_observation_msg(msg)
            hour = int(msg.step) - 1
            day_start = hour if day_start is None else day_start
            uncontrollable = np.asarray(msg.non_shiftable_load_kwh) - np.asarray(
                msg.solar_generation_kwh
            )
            day_kpis.update(
                np.asarray(msg.net_consumption_kwh, float),
                uncontrollable,
                msg.previous_price_per_kwh,
                msg.previous_carbon_kg_per_kwh,
            )
            if (hour + 1 - day_start) % per_day == 0 or msg.done:
                rows.append(
                    {
                        "day": len(rows),
                        "first_hour": hour + 1 - day_kpis.hours,
                        "hours": day_kpis.hours,
                        **{
                            k: v
                            for k, v in day_kpis.result().items()
                            if not k.endswith(("_raw", "_no_battery"))
                        },
                        "cumulative_score": report.get("score", np.nan),
                        "cumulative_mae": report.get("mae", np.nan),
                    }
                )
                day_kpis = KpiTracker()
    return {
        "final": service.report(),
        "online": online,
        "online_step": online_step,
        "daily": pd.DataFrame(rows),
    }


def timeseries_from_bag(bag: str | pathlib.Path, data=None) -> pd.DataFrame:
    """The run's timeseries.csv rebuilt from the observations (step k-1 in observation k). What
    the optimiser requested is not in the bag: ``requested_energy_kwh`` is the energy applied.
    ``data``: the site's CommunityData, for its own columns (local time, export price, windows).
    """
    rows = []
    for topic, msg in _messages(bag):
        if topic != "/ems/observation" or msg.step == 0:
            continue
        load, solar = np.asarray(msg.non_shiftable_load_kwh), np.asarray(msg.solar_generation_kwh)
        for b, bid in enumerate(msg.building_ids):
            rows.append(
                {
                    "step": int(msg.step) - 1,
                    "building_id": bid,
                    "non_shiftable_load_kwh": load[b],
                    "solar_generation_kwh": solar[b],
                    "requested_energy_kwh": msg.battery_energy_kwh[b],
                    "battery_energy_kwh": msg.battery_energy_kwh[b],
                    "soc_kwh": msg.soc_kwh[b],
                    "net_consumption_kwh": msg.net_consumption_kwh[b],
                    "net_consumption_no_battery_kwh": load[b] - solar[b],
                    "price_per_kwh": msg.previous_price_per_kwh,
                    "carbon_kg_per_kwh": msg.previous_carbon_kg_per_kwh,
                    "plan_status": msg.plan_status,
                }
            )
    if not rows:
        raise ValueError(f"bag: {bag} has no observations after the first step")
    frame = pd.DataFrame(rows)
    if data is None:
        return frame
    steps = frame["step"].to_numpy()
    if steps.max() >= data.n_steps:
        raise ValueError(
            f"bag: {bag} runs to step {steps.max()}, past the site data's {data.n_steps} steps"
        )
    from ems_sim.community import add_site_columns

    return add_site_columns(data, frame, steps)


def point_forecasts(bag: str | pathlib.Path) -> dict[int, np.ndarray]:
    """Origin -> the point forecast [B, H_F] of every forecast in the bag."""
    return {
        int(msg.origin_step): np.asarray(msg.point, float).reshape(
            len(msg.building_ids), int(msg.horizon)
        )
        for topic, msg in _messages(bag)
        if topic == "/ems/forecast"
    }


def plot_daily(daily: pd.DataFrame, path: pathlib.Path) -> None:
    """The daily KPIs figure: each day's score and the score so far, then each day's KPIs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    ax = axes[0]
    ax.bar(daily["day"], daily["score"], color="tab:blue", alpha=0.6, label="score of the day")
    ax.plot(daily["day"], daily["cumulative_score"], color="k", label="score so far")
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    ax.set_ylabel("score (1 = no battery)")
    ax.legend(loc="upper right")
    ax = axes[1]
    for key, color in (("cost", "tab:green"), ("carbon", "tab:brown"), ("grid", "tab:purple")):
        ax.plot(daily["day"], daily[key], color=color, label=key, lw=1)
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("day of the run")
    ax.set_ylabel("KPI of the day")
    ax.legend(loc="upper right", ncol=3)
    fig.suptitle("Daily KPIs recomputed from the bag")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
