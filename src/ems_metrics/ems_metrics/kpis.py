"""CityLearn 2022 district KPIs (docs/design.md section 5), batch and online.

The quantities are those of CityLearn 1.8.0's ``cost_function.CostFunction`` applied to district
series, as the 2022 challenge (CityLearn 1.3.6) scored a district, over control steps t of any
length (E in kWh per step, prices per kWh):

- cost: sum_t max(0, p_t * sum_b E_bt)        (clipped at district level)
- carbon: sum_t sum_b max(0, e_t * E_bt)      (clipped per building)
- ramping: sum_{t>=1} |E_t - E_{t-1}|          on the district series E_t = sum_b E_bt, per step
- one_minus_load_factor: mean over windows of 1 - window mean / window max, on the district
  series. By default a window is a block of 730 steps (block = floor(t / window), t counted from
  the first step given; the last block may be partial and weighs as much as a full one): 730 hours
  at 1-hour steps, ``load_factor_window(step_hours)`` steps at others. Alternatively the caller
  labels each step (e.g. its calendar month): consecutive steps with the same label form a window.

With an export price p_exp_t (optional; negative prices allowed) the cost is instead
sum_t (p_t * max(E_t, 0) - p_exp_t * max(-E_t, 0)) on the district series: an imported kWh costs
p_t, an exported kWh earns p_exp_t. The cost may then be <= 0, and so may the no-battery cost that
normalises it: read ``cost_raw`` when it is.

Each is divided by the same quantity of the run without batteries; grid = mean(ramping,
one_minus_load_factor), score = mean(cost, carbon, grid), score_no_switching = mean(cost, carbon).
A ratio whose no-battery quantity is 0 (e.g. ramping after a single step) is NaN: it is undefined.
The un-normalised values are returned too, as ``<name>_raw`` and ``<name>_no_battery``.
"""

import math

import numpy as np

LOAD_FACTOR_WINDOW = 730  # steps; 730 hours at the default 1-hour step
KPI_NAMES = ("cost", "carbon", "ramping", "one_minus_load_factor")


def load_factor_window(step_hours=1.0):
    """The default load-factor block in steps: 730 hours of ``step_hours`` steps (730 at 1 h)."""
    steps = LOAD_FACTOR_WINDOW / step_hours if step_hours > 0 else math.nan
    if not (steps >= 1 and abs(steps - round(steps)) < 1e-9):
        raise ValueError(f"step_hours: {step_hours} does not divide {LOAD_FACTOR_WINDOW} hours")
    return round(steps)


def _checked_window(window):
    window = LOAD_FACTOR_WINDOW if window is None else window
    if not (window >= 1 and window == int(window)):
        raise ValueError(f"window: expected a whole number of steps >= 1, got {window}")
    return int(window)


def _one_minus_load_factor(block_mean, block_max):
    """1 - mean/max with numpy's (= pandas', = CityLearn's) semantics for a zero block max."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 - np.divide(block_mean, block_max)


def _raw_kpis(net, price, carbon, starts, export_price):
    district = net.sum(axis=1)
    block_mean = np.add.reduceat(district, starts) / np.diff(np.append(starts, len(district)))
    block_max = np.maximum.reduceat(district, starts)
    if export_price is None:
        cost = np.maximum(0.0, price * district).sum()
    else:
        cost = (
            price * np.maximum(district, 0.0) - export_price * np.maximum(-district, 0.0)
        ).sum()
    return {
        "cost": float(cost),
        "carbon": float(np.maximum(0.0, carbon[:, None] * net).sum()),
        "ramping": float(np.abs(np.diff(district)).sum()),
        "one_minus_load_factor": float(np.mean(_one_minus_load_factor(block_mean, block_max))),
    }


def _ratio(value, base):
    return value / base if base != 0 else math.nan


def normalised_kpis(raw, raw_no_battery):
    """The KPI dict from raw values of the run and of the run without batteries (by KPI_NAMES)."""
    out = {name: _ratio(raw[name], raw_no_battery[name]) for name in KPI_NAMES}
    out["grid"] = (out["ramping"] + out["one_minus_load_factor"]) / 2
    out["score"] = (out["cost"] + out["carbon"] + out["grid"]) / 3
    out["score_no_switching"] = (out["cost"] + out["carbon"]) / 2
    for name in KPI_NAMES:
        out[f"{name}_raw"] = raw[name]
        out[f"{name}_no_battery"] = raw_no_battery[name]
    return out


def district_kpis(
    net_kwh,
    net_no_battery_kwh,
    price,
    carbon,
    window=None,
    *,
    window_labels=None,
    export_price_per_kwh=None,
):
    """District KPIs of a run.

    net_kwh, net_no_battery_kwh: [T, B] net consumption per step and building, with and without
    batteries; price, carbon: [T] price per kWh and carbon intensity (kg/kWh) of each step.
    window: load-factor block in steps (default 730), or window_labels: [T] label per step
    (e.g. the calendar month), consecutive equal labels forming a window; not both.
    export_price_per_kwh: [T] (or one value) earned per exported kWh; None: today's clipped cost.
    Returns the dict of the module docstring.
    """
    net = np.asarray(net_kwh, dtype=float)
    base = np.asarray(net_no_battery_kwh, dtype=float)
    price = np.asarray(price, dtype=float)
    carbon = np.asarray(carbon, dtype=float)
    if net.ndim != 2 or net.shape != base.shape or net.shape[0] == 0:
        raise ValueError(
            f"net and no-battery net must both be [T>0, B], got {net.shape}, {base.shape}"
        )
    t = net.shape[0]
    if price.shape != (t,) or carbon.shape != (t,):
        raise ValueError(f"price and carbon must be [T={t}], got {price.shape}, {carbon.shape}")
    if window_labels is None:
        starts = np.arange(0, t, _checked_window(window))
    elif window is not None:
        raise ValueError("window and window_labels: give one, not both")
    else:
        labels = np.asarray(window_labels)
        if labels.shape != (t,):
            raise ValueError(f"window_labels must be [T={t}], got {labels.shape}")
        if labels.dtype.kind == "f" and not np.all(np.isfinite(labels)):
            raise ValueError("window_labels: non-finite label")
        starts = np.flatnonzero(np.append(True, labels[1:] != labels[:-1]))
    export = None
    if export_price_per_kwh is not None:
        export = np.asarray(export_price_per_kwh, dtype=float)
        if export.shape not in ((), (t,)):
            raise ValueError(
                f"export_price_per_kwh must be [T={t}] or one value, got {export.shape}"
            )
    return normalised_kpis(
        _raw_kpis(net, price, carbon, starts, export),
        _raw_kpis(base, price, carbon, starts, export),
    )


class _RawAccumulator:
    """Running raw KPIs of one net-consumption series: O(B) per step, O(1) memory.

    window None: windows by label (a new label closes the open window).
    """

    def __init__(self, window):
        self.window = window
        self.steps = 0
        self.cost = 0.0
        self.carbon = 0.0
        self.ramping = 0.0
        self.previous = None  # district net consumption of the previous step
        self.closed_blocks_sum = 0.0  # sum of 1 - LF over completed blocks
        self.closed_blocks = 0
        self.block_sum = 0.0  # current (partial) block
        self.block_max = -math.inf
        self.block_steps = 0
        self.label = None  # of the current block, when windows are by label

    def update(self, net_b, price, carbon, label=None, export_price=None):
        district = float(np.sum(net_b))
        if export_price is None:
            self.cost += max(0.0, price * district)
        else:
            self.cost += price * max(district, 0.0) - export_price * max(-district, 0.0)
        self.carbon += float(np.maximum(0.0, carbon * net_b).sum())
        if self.previous is not None:
            self.ramping += abs(district - self.previous)
        self.previous = district
        if self.window is None and self.block_steps and label != self.label:
            self._close_block()
        self.label = label
        self.block_sum += district
        self.block_max = max(self.block_max, district)
        self.steps += 1
        self.block_steps += 1
        if self.block_steps == self.window:
            self._close_block()

    def _close_block(self):
        self.closed_blocks_sum += self._open_block_value()
        self.closed_blocks += 1
        self.block_sum, self.block_max, self.block_steps = 0.0, -math.inf, 0

    def _open_block_value(self):
        return float(_one_minus_load_factor(self.block_sum / self.block_steps, self.block_max))

    def raw(self):
        total, blocks = self.closed_blocks_sum, self.closed_blocks
        if self.block_steps:
            total, blocks = total + self._open_block_value(), blocks + 1
        return {
            "cost": self.cost,
            "carbon": self.carbon,
            "ramping": self.ramping,
            "one_minus_load_factor": total / blocks,
        }


class KpiTracker:
    """District KPIs of all steps fed so far, one step at a time (O(B) per update).

    ``result()`` equals ``district_kpis`` on the same prefix up to floating-point summation order:
    ``KpiTracker(window)`` that of ``district_kpis(..., window)``; ``labelled_windows=True`` that
    of ``window_labels`` (each update then gives its step's ``window_label``);
    ``with_export_price=True`` that of ``export_price_per_kwh`` (each update gives its step's).
    """

    def __init__(self, window=None, *, labelled_windows=False, with_export_price=False):
        if labelled_windows and window is not None:
            raise ValueError("window and labelled_windows: give one, not both")
        self.labelled_windows = bool(labelled_windows)
        self.with_export_price = bool(with_export_price)
        block = None if self.labelled_windows else _checked_window(window)
        self._run = _RawAccumulator(block)
        self._no_battery = _RawAccumulator(block)

    @property
    def steps(self):
        """Steps fed so far."""
        return self._run.steps

    @property
    def hours(self):
        """Steps fed so far (hours at the default 1-hour step)."""
        return self._run.steps

    def update(
        self,
        net_b,
        net_no_battery_b,
        price,
        carbon,
        window_label=None,
        export_price_per_kwh=None,
    ):
        """Add one step: net consumption per building [B] with and without batteries, price,
        carbon, and the step's window label and export price when the tracker takes them.
        """
        net_b = np.asarray(net_b, dtype=float)
        net_no_battery_b = np.asarray(net_no_battery_b, dtype=float)
        if net_b.ndim != 1 or net_b.shape != net_no_battery_b.shape:
            raise ValueError(
                f"net and no-battery net must both be [B], got {net_b.shape}, "
                f"{net_no_battery_b.shape}"
            )
        unusable = np.ndim(window_label) or (
            isinstance(window_label, float) and not math.isfinite(window_label)
        )
        if self.labelled_windows != (window_label is not None) or unusable:
            raise ValueError(
                f"window_label: expected {'one label' if self.labelled_windows else 'None'} "
                f"(labelled_windows={self.labelled_windows}), got {window_label!r}"
            )
        if self.with_export_price != (export_price_per_kwh is not None):
            raise ValueError(
                f"export_price_per_kwh: expected {'a value' if self.with_export_price else 'None'}"
                f" (with_export_price={self.with_export_price}), got {export_price_per_kwh!r}"
            )
        export = None if export_price_per_kwh is None else float(export_price_per_kwh)
        price, carbon = float(price), float(carbon)
        self._run.update(net_b, price, carbon, window_label, export)
        self._no_battery.update(net_no_battery_b, price, carbon, window_label, export)

    def result(self):
        """The KPI dict of ``district_kpis`` over the steps fed so far."""
        if self.steps == 0:
            raise ValueError("no steps yet")
        return normalised_kpis(self._run.raw(), self._no_battery.raw())
