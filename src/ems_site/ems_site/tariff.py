"""Import and export prices of each step from a flat or time-of-use tariff (a series file is
read by the loader).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .format import Tariff


def prices(tariff: Tariff, grid: pd.DatetimeIndex, time_zone: str, holidays=()):
    """(import, export) per kWh at each step of ``grid``; the first matching rule wins.

    Rules match on the step's local start: month, day (1 Monday .. 7 Sunday; a holiday also
    matches 8) and hour 0..23. Where none matches, the tariff's own prices apply.
    """
    n = len(grid)
    imp = np.full(n, tariff.import_per_kwh, float)
    exp = np.full(n, tariff.export_per_kwh, float)
    if tariff.kind != "time_of_use":
        return imp, exp
    local = grid.tz_convert(time_zone)
    month = local.month.to_numpy()
    hour = local.hour.to_numpy()
    day = (local.day_of_week + 1).to_numpy()
    holiday = pd.Index(local.date).isin(pd.Index(pd.to_datetime(list(holidays)).date))
    done = np.zeros(n, bool)
    for rule in tariff.rules:
        days = np.isin(day, rule.days) | (holiday & (8 in rule.days))
        match = ~done & np.isin(month, rule.months) & days & np.isin(hour, rule.hours)
        imp[match] = rule.import_per_kwh
        exp[match] = rule.export_per_kwh
        done |= match
    return imp, exp
