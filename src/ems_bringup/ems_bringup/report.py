"""A run's figures: report.png (net load with and without the EMS, SOC, a forecast fan chart, the
KPIs), revisions.png (how the forecasts of a few target hours were revised as they came closer)
and, for scenario forecasts, calibration.png (PIT histograms, interval coverage).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

FAN_EVERY_H = 12  # the fan chart shows the forecasts issued every 12 h from the run's start
SOC_LINES = 12  # up to this many buildings get a SOC line each; more, their median and spread


def is_fan_origin(origin: int, start: int) -> bool:
    """Whether the fan chart shows the forecast issued at ``origin`` by a run from ``start``."""
    return (origin - start) % FAN_EVERY_H == 0


def chart_fan(scenarios) -> np.ndarray:
    """What a run keeps of a fan [N, B, L] for the chart, which shows the district: its sum over
    the buildings, [N, 1, L]. Whole fans, one every FAN_EVERY_H hours of a year, would take
    gigabytes at a thousand buildings.
    """
    return np.asarray(scenarios, dtype=float).sum(axis=1, keepdims=True)


def plot_figures(
    out,
    ts,
    result,
    forecasts: dict | None = None,
    points: dict | None = None,
    fan_hours: list[int] | None = None,
) -> None:
    """Every figure of a run folder. forecasts: origin -> [N, B, H_F] or the district's
    [N, 1, H_F] (`chart_fan`) for the fan chart (origins
    ``fan_hours``, default every 12 h of the week shown); points: origin -> [B, H_F] for the
    revision plot (left out when not given).
    """
    plot_report(out / "report.png", ts, result, forecasts, fan_hours=fan_hours)
    if points:
        plot_revisions(out / "revisions.png", ts, points)
    if not plot_calibration(out / "calibration.png", result):
        (out / "calibration.png").unlink(missing_ok=True)  # a point run: no calibration to show


def time_axis(ts):
    """(x of steps, steps per week, axis label): each step's local wall-clock start where the
    timeseries has it (a site's ``time`` column, ISO 8601 with offset), else the step numbers.
    """
    if "time" not in ts:
        return (lambda steps: np.asarray(steps)), 168, "hour"
    first = ts.groupby("step")["time"].first()
    local = pd.DatetimeIndex(pd.to_datetime(first.str[:19]))  # the wall clock, offset dropped
    minutes = int(ts["step_minutes"].iloc[0])
    s0, n = int(first.index[0]), len(first)

    def x(steps):
        i = np.asarray(steps, dtype=np.int64) - s0
        inside = local[np.clip(i, 0, n - 1)]
        beyond = pd.to_timedelta(np.clip(i - (n - 1), 0, None) * minutes, unit="min")
        return inside + beyond

    return x, 7 * 24 * 60 // minutes, f"local time (UTC{first.iloc[0][19:]})"


def plot_report(
    path,
    ts,
    result,
    forecasts: dict | None = None,
    week_start: int | None = None,
    fan_hours: list[int] | None = None,
) -> None:
    """report.png: a week of district net load with and without the EMS, SOC, a forecast fan
    chart, and the KPIs.
    """
    district = ts.groupby("step")[["net_consumption_kwh", "net_consumption_no_battery_kwh"]].sum()
    steps = district.index.to_numpy()
    x, per_week, unit = time_axis(ts)
    if week_start is None:
        offset = max(0, min(len(steps) - per_week, len(steps) // 2))
        week_start = int(steps[0] + offset - offset % FAN_EVERY_H)
        if fan_hours:
            week_start = max(int(steps[0]), min(fan_hours) - 12)
    week = (steps >= week_start) & (steps < week_start + per_week)

    fig, axes = plt.subplots(2, 2, figsize=(15, 9), constrained_layout=True)
    ax = axes[0, 0]
    ax.plot(
        x(steps[week]),
        district["net_consumption_no_battery_kwh"].to_numpy()[week],
        label="no battery",
        color="0.6",
    )
    ax.plot(
        x(steps[week]),
        district["net_consumption_kwh"].to_numpy()[week],
        label="with EMS",
        color="C0",
    )
    ax.set(title="District net consumption (one week)", xlabel=unit, ylabel="kWh")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend()

    ax = axes[0, 1]
    soc = ts.pivot(index="step", columns="building_id", values="soc_kwh")
    soc = soc.loc[week_start : week_start + per_week - 1]
    hours = x(soc.index.to_numpy())
    if soc.shape[1] <= SOC_LINES:
        for building in soc.columns:
            ax.plot(hours, soc[building].to_numpy(), lw=1, label=building)
        ax.legend(fontsize=7, ncol=4, loc="upper right")
        ax.set(title="State of charge per building (same week)", xlabel=unit, ylabel="kWh")
    else:  # a line and a legend entry per building would bury the axes
        lo, mid, hi = np.quantile(soc.to_numpy(), [0.1, 0.5, 0.9], axis=1)
        ax.fill_between(hours, lo, hi, color="C0", alpha=0.25, label="10–90 % of buildings")
        ax.plot(hours, mid, color="C0", lw=1.2, label="median building")
        ax.legend(fontsize=8, loc="upper right")
        ax.set(
            title=f"State of charge across {soc.shape[1]} buildings (same week)",
            xlabel=unit,
            ylabel="kWh",
        )

    ax = axes[1, 0]
    actual = ts.groupby("step")["net_consumption_no_battery_kwh"].sum()
    shown = actual.loc[week_start : week_start + per_week - 1]
    ax.plot(x(shown.index.to_numpy()), shown.to_numpy(), color="k", lw=1.5, label="actual")
    if forecasts:
        origins = sorted(
            o
            for o in forecasts
            if week_start <= o < week_start + per_week
            and (o in fan_hours if fan_hours else is_fan_origin(o, week_start))
        )
        for i, o in enumerate(origins):
            fc = np.asarray(forecasts[o])  # [N, B, L], or the district's [N, 1, L] (chart_fan)
            district_fc = fc.sum(axis=1)
            hours = x(np.arange(o, o + district_fc.shape[1]))
            color = plt.cm.viridis(i / max(1, len(origins) - 1))
            if district_fc.shape[0] > 1:
                lo, hi = np.quantile(district_fc, [0.1, 0.9], axis=0)
                ax.fill_between(hours, lo, hi, color=color, alpha=0.2)
            ax.plot(hours, np.median(district_fc, axis=0), color=color, lw=1)
    ax.set(
        title=f"District uncontrollable net load: forecasts issued every {FAN_EVERY_H} h",
        xlabel=unit,
        ylabel="kWh",
    )
    ax.legend()
    if unit != "hour":
        for a in (axes[0, 0], axes[0, 1], axes[1, 0]):
            a.tick_params(axis="x", labelrotation=30)

    ax = axes[1, 1]
    kpis = result["kpis"]
    names = list(kpis)
    ax.barh(names, [kpis[n] for n in names], color=["C2" if kpis[n] < 1 else "C3" for n in names])
    ax.axvline(1.0, color="k", lw=0.8)
    for i, n in enumerate(names):
        ax.text(kpis[n], i, f" {kpis[n]:.4f}", va="center")
    mae = result["forecast"]["effective"].get("mae")
    ax.set(
        title=f"KPIs (1 = no battery)   score {kpis['score']:.4f}"
        + (f", MAE {mae:.3f} kWh" if mae else ""),
        xlim=(0, max(1.2, max(kpis.values()) * 1.15)),
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_revisions(path, ts, points: dict, targets: list[int] | None = None) -> None:
    """Vertical stability: each target hour's district forecast as issued 1 .. H_F hours ahead,
    against what happened. points: origin -> point forecast [B, H_F].
    """
    actual = ts.groupby("step")["net_consumption_no_battery_kwh"].sum()
    origins = sorted(points)
    n_leads = np.asarray(points[origins[0]]).shape[1]
    if targets is None:  # four hours of the middle day, once every origin before them is known
        first = origins[0] + n_leads
        mid = max(first, (origins[0] + origins[-1]) // 2)
        targets = [
            t for t in (mid, mid + 6, mid + 12, mid + 18) if t in actual.index and t <= origins[-1]
        ]
    fig, ax = plt.subplots(figsize=(10, 5), constrained_layout=True)
    for i, t in enumerate(targets):
        leads = [t - o for o in origins if 0 <= t - o < n_leads]
        values = [np.asarray(points[t - lead])[:, lead].sum() for lead in leads]
        color = f"C{i}"
        ax.plot(np.array(leads) + 1, values, "o-", color=color, ms=3, lw=1, label=f"hour {t}")
        if t in actual.index:
            ax.axhline(actual.loc[t], color=color, ls="--", lw=0.8)
    ax.invert_xaxis()
    ax.set(
        title="Forecast revisions of chosen target hours (dashed: actual)",
        xlabel="lead (hours ahead)",
        ylabel="district uncontrollable net load, kWh",
    )
    if targets:
        ax.legend()
    else:  # a run shorter than the horizon has no hour that was forecast at every lead
        ax.text(
            0.5,
            0.5,
            f"no target hour: fewer than {n_leads} hours of forecasts",
            transform=ax.transAxes,
            ha="center",
        )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_calibration(path, result) -> bool:
    """calibration.png for a scenario run: PIT histograms and interval coverage against nominal.

    Returns False (and draws nothing) when the run has no scenario metrics.
    """
    groups = {g: result["forecast"].get(g, {}) for g in ("effective", "issued")}
    if not any(s.get("pit") for s in groups.values()):
        return False
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    ax = axes[0]
    width = 0.4
    for i, (group, summary) in enumerate(groups.items()):
        pit = np.asarray(summary.get("pit") or [])
        if pit.size:
            centres = (np.arange(pit.size) + 0.5) / pit.size
            ax.bar(
                centres + (i - 0.5) * width / pit.size,
                pit * pit.size,
                width / pit.size,
                label=group,
            )
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="calibrated")
    ax.set(
        title="PIT histogram (flat = calibrated; U = too narrow, hump = too wide)",
        xlabel="PIT",
        ylabel="density",
        xlim=(0, 1),
    )
    ax.legend()
    ax = axes[1]
    nominal = {"coverage_80": 0.8, "coverage_90": 0.9}
    x = np.arange(len(nominal))
    for i, (group, summary) in enumerate(groups.items()):
        values = [summary.get(k, np.nan) for k in nominal]
        ax.bar(x + (i - 0.5) * 0.35, values, 0.35, label=group)
    ax.scatter(x, list(nominal.values()), color="k", marker="_", s=800, zorder=3, label="nominal")
    es = groups["effective"].get("es")
    ax.set(
        title="Interval coverage" + (f"   (ES {es:.3f})" if es is not None else ""),
        xticks=x,
        xticklabels=["10-90 %", "5-95 %"],
        ylim=(0, 1),
    )
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_net_load_comparison(path, runs: dict, week_start: int | None = None) -> None:
    """compare.png: the district net consumption of several runs over one week (no battery in grey)
    and the distribution of hourly ramps over the whole run, e.g. the oracle against the EMS,
    with and without switching costs. ``runs`` maps a label to a run's timeseries DataFrame.
    """
    district = {
        label: ts.groupby("step")[["net_consumption_kwh", "net_consumption_no_battery_kwh"]].sum()
        for label, ts in runs.items()
    }
    first = next(iter(district.values()))
    steps = first.index.to_numpy()
    if week_start is None:
        week_start = int(steps[len(steps) // 2])
    week = slice(week_start, week_start + 167)
    fig, axes = plt.subplots(
        1, 2, figsize=(16, 5), gridspec_kw={"width_ratios": [2.2, 1]}, constrained_layout=True
    )
    ax = axes[0]
    ax.plot(
        first.loc[week, "net_consumption_no_battery_kwh"], color="0.65", lw=2, label="no battery"
    )
    for label, frame in district.items():
        ax.plot(frame.loc[week, "net_consumption_kwh"], lw=1.2, label=label)
    ax.axhline(0, color="k", lw=0.5)
    ax.set(
        title=f"District net consumption, hours {week_start}-{week_start + 167}",
        xlabel="hour",
        ylabel="kWh",
    )
    ax.legend(fontsize=8)
    ax = axes[1]
    ramps = [np.abs(np.diff(first["net_consumption_no_battery_kwh"].to_numpy()))]
    ramps += [
        np.abs(np.diff(frame["net_consumption_kwh"].to_numpy())) for frame in district.values()
    ]
    ax.boxplot(ramps, showfliers=False)
    ax.set_xticks(
        range(1, len(ramps) + 1), ["no battery", *district], rotation=20, ha="right", fontsize=8
    )
    ax.set(title="Hourly ramp |net_t - net_t-1| over the run (switching)", ylabel="kWh")
    fig.savefig(path, dpi=110)
    plt.close(fig)
