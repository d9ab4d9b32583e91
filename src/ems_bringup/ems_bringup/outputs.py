"""What a run leaves in its folder (docs/design.md section 6): kpis.json,
timeseries.csv, config, figures.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pandas as pd
import yaml

from ems_core.status import is_fallback_text
from ems_metrics.kpis import district_kpis, load_factor_window

KPI_KEYS = (
    "cost",
    "carbon",
    "ramping",
    "one_minus_load_factor",
    "grid",
    "score",
    "score_no_switching",
)
FORECAST_METRICS = ("mae", "mac_v", "mac_h", "es", "sdc_v", "sdc_h", "coverage_80", "coverage_90")


def save_config(out: pathlib.Path, cfg: dict) -> pathlib.Path:
    """Write ``cfg`` as a params file (config.yaml) into ``out``, so the run can be repeated."""
    path = out / "config.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": cfg}}, sort_keys=False))
    return path


def kpis_from_timeseries(ts: pd.DataFrame) -> dict:
    """The district KPIs of a run, recomputed from its timeseries."""
    wide = lambda col: ts.pivot(index="step", columns="building_id", values=col).to_numpy()  # noqa: E731
    site = [c for c in ("step_minutes", "export_price_per_kwh", "kpi_window") if c in ts]
    hourly = ts.groupby("step")[["price_per_kwh", "carbon_kg_per_kwh", *site]].first()
    options = {}  # a site's step, calendar windows and export price (Community.timeseries)
    if "kpi_window" in hourly:
        options["window_labels"] = hourly["kpi_window"].to_numpy()
    elif "step_minutes" in hourly:
        options["window"] = load_factor_window(float(hourly["step_minutes"].iloc[0]) / 60)
    if "export_price_per_kwh" in hourly:
        options["export_price_per_kwh"] = hourly["export_price_per_kwh"].to_numpy()
    return district_kpis(
        wide("net_consumption_kwh"),
        wide("net_consumption_no_battery_kwh"),
        hourly["price_per_kwh"].to_numpy(),
        hourly["carbon_kg_per_kwh"].to_numpy(),
        **options,
    )


def fallback_hours(ts: pd.DataFrame) -> int:
    """Hours of a run's timeseries whose battery energy came from the fallback, not a plan."""
    return int(ts.groupby("step")["plan_status"].first().map(is_fallback_text).sum())


def fallback_reasons(ts: pd.DataFrame) -> dict:
    """Hours per fallback reason (the plan_status of hours that did not apply a plan)."""
    status = ts.groupby("step")["plan_status"].first()
    return {str(k): int(v) for k, v in status[status.map(is_fallback_text)].value_counts().items()}


def forecast_summary(report: dict) -> dict:
    """The forecast metrics of the last MetricsReport: effective and issued; MAE by lead and the
    PIT histogram as lists.
    """
    out = {}
    for group, prefix in (("effective", ""), ("issued", "issued_")):
        summary = {m: report[prefix + m] for m in FORECAST_METRICS if prefix + m in report}
        summary["mae_by_lead"] = _numbered(report, prefix + "mae_lead_")
        summary["pit"] = _numbered(report, prefix + "pit_")
        out[group] = summary
    return out


def _numbered(report: dict, stem: str) -> list:
    """The values of keys stem + <integer>, in the integers' order."""
    items = [(k[len(stem) :], v) for k, v in report.items() if k.startswith(stem)]
    return [v for _, v in sorted((int(i), v) for i, v in items if i.isdigit())]


def write_outputs(
    out: pathlib.Path,
    cfg: dict,
    ts: pd.DataFrame,
    report: dict,
    timings: dict,
    mode: str,
    forecasts: dict | None = None,
    points: dict | None = None,
) -> dict:
    """Write a run's folder (timeseries.csv, kpis.json, config.yaml, figures); its kpis.json."""
    out.mkdir(parents=True, exist_ok=True)
    ts.to_csv(out / "timeseries.csv", index=False, float_format="%.17g")
    kpis = kpis_from_timeseries(ts)
    result = {
        "kpis": {k: kpis[k] for k in KPI_KEYS},
        "kpis_detail": kpis,
        "forecast": forecast_summary(report),
        "online_metrics_last_step": report,
        "fallback_hours": fallback_hours(ts),
        "fallback_reasons": fallback_reasons(ts),
        "mode": mode,
        "timings": timings,
        "config": cfg,
    }
    (out / "kpis.json").write_text(json.dumps(result, indent=2, default=_jsonable))
    save_config(out, cfg)
    from .report import plot_figures

    plot_figures(out, ts, result, forecasts, points)
    return result


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(type(value))
