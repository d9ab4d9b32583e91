"""CityLearn 2022 district KPIs (docs/design.md section 5), batch and online.

The quantities are those of CityLearn 1.8.0's ``cost_function.CostFunction`` applied to district
series, as the 2022 challenge (CityLearn 1.3.6) scored a district:

- cost: sum_h max(0, p_h * sum_b E_bh)        (clipped at district level)
- carbon: sum_h sum_b max(0, e_h * E_bh)      (clipped per building)
- ramping: sum_{h>=1} |E_h - E_{h-1}|          on the district series E_h = sum_b E_bh
- one_minus_load_factor: mean over 730-hour blocks (block = floor(h / 730), h counted from the
  first hour given; the last block may be partial and weighs as much as a full one) of
  1 - block mean / block max, on the district series

Each is divided by the same quantity of the run without batteries; grid = mean(ramping,
one_minus_load_factor), score = mean(cost, carbon, grid), score_no_switching = mean(cost, carbon).
A ratio whose no-battery quantity is 0 (e.g. ramping after a single hour) is NaN: it is undefined.
The un-normalised values are returned too, as ``<name>_raw`` and ``<name>_no_battery``.
"""

import math

import numpy as np

LOAD_FACTOR_WINDOW = 730
KPI_NAMES = ("cost", "carbon", "ramping", "one_minus_load_factor")


def _one_minus_load_factor(block_mean, block_max):
    """1 - mean/max with numpy's (= pandas', = CityLearn's) semantics for a zero block max."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 - np.divide(block_mean, block_max)


def _raw_kpis(net, price, carbon, window):
    district = net.sum(axis=1)
    starts = np.arange(0, len(district), window)
    block_mean = np.add.reduceat(district, starts) / np.diff(np.append(starts, len(district)))
    block_max = np.maximum.reduceat(district, starts)
    return {
        "cost": float(np.maximum(0.0, price * district).sum()),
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


def district_kpis(net_kwh, net_no_battery_kwh, price, carbon, window=LOAD_FACTOR_WINDOW):
    """District KPIs of a run.

    net_kwh, net_no_battery_kwh: [T, B] net consumption per hour and building, with and without
    batteries; price, carbon: [T] price per kWh and carbon intensity (kg/kWh) of each hour.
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
    if price.shape != (net.shape[0],) or carbon.shape != (net.shape[0],):
        raise ValueError(
            f"price and carbon must be [T={net.shape[0]}], got {price.shape}, {carbon.shape}"
        )
    return normalised_kpis(
        _raw_kpis(net, price, carbon, window), _raw_kpis(base, price, carbon, window)
    )


class _RawAccumulator:
    """Running raw KPIs of one net-consumption series: O(B) per hour, O(1) memory."""

    def __init__(self, window):
        self.window = window
        self.hours = 0
        self.cost = 0.0
        self.carbon = 0.0
        self.ramping = 0.0
        self.previous = None  # district net consumption of the previous hour
        self.closed_blocks_sum = 0.0  # sum of 1 - LF over completed blocks
        self.closed_blocks = 0
        self.block_sum = 0.0  # current (partial) block
        self.block_max = -math.inf

    def update(self, net_b, price, carbon):
        district = float(np.sum(net_b))
        self.cost += max(0.0, price * district)
        self.carbon += float(np.maximum(0.0, carbon * net_b).sum())
        if self.previous is not None:
            self.ramping += abs(district - self.previous)
        self.previous = district
        self.block_sum += district
        self.block_max = max(self.block_max, district)
        self.hours += 1
        if self.hours % self.window == 0:
            self.closed_blocks_sum += self._open_block_value()
            self.closed_blocks += 1
            self.block_sum, self.block_max = 0.0, -math.inf

    def _open_block_value(self):
        n = self.hours % self.window or self.window
        return float(_one_minus_load_factor(self.block_sum / n, self.block_max))

    def raw(self):
        total, blocks = self.closed_blocks_sum, self.closed_blocks
        if self.hours % self.window:
            total, blocks = total + self._open_block_value(), blocks + 1
        return {
            "cost": self.cost,
            "carbon": self.carbon,
            "ramping": self.ramping,
            "one_minus_load_factor": total / blocks,
        }


class KpiTracker:
    """District KPIs of all hours fed so far, one hour at a time (O(B) per update).

    ``result()`` equals ``district_kpis`` on the same prefix up to floating-point summation order.
    """

    def __init__(self, window=LOAD_FACTOR_WINDOW):
        self._run = _RawAccumulator(window)
        self._no_battery = _RawAccumulator(window)

    @property
    def hours(self):
        """Hours fed so far."""
        return self._run.hours

    def update(self, net_b, net_no_battery_b, price, carbon):
        """Add one hour: net consumption per building [B] with and without batteries, price,
        carbon.
        """
        net_b = np.asarray(net_b, dtype=float)
        net_no_battery_b = np.asarray(net_no_battery_b, dtype=float)
        if net_b.ndim != 1 or net_b.shape != net_no_battery_b.shape:
            raise ValueError(
                f"net and no-battery net must both be [B], got {net_b.shape}, "
                f"{net_no_battery_b.shape}"
            )
        self._run.update(net_b, float(price), float(carbon))
        self._no_battery.update(net_no_battery_b, float(price), float(carbon))

    def result(self):
        """The KPI dict of ``district_kpis`` over the hours fed so far."""
        if self.hours == 0:
            raise ValueError("no hours yet")
        return normalised_kpis(self._run.raw(), self._no_battery.raw())
