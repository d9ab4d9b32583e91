"""What the optimiser knows of the battery plant beyond the LP: its power-dependent efficiency.

CityLearn's battery (the simulator's, and so the community's) converts at a one-way efficiency
sqrt(curve(|e| / P)) that depends on the hour's energy e against the power rating P: 0.911 up to
30 % of P, rising to 0.949 at 70-80 %, falling to 0.922 at full power. Stored energy e * eta(e) is
neither convex nor concave in e, so no LP holds it exactly; the plant-aware planner instead solves
the LP with a per-hour efficiency and re-solves with the efficiency of the plan it got until the
two agree: at that fixed point the LP's SOC trajectory is the plant's (tests/test_plant.py). On
the full community the iteration often does not settle: the LP's optimum is a vertex that jumps
when an hour's efficiency crosses a kink of the curve, so `Planner` stops after a set number of
re-solves (docs/results.md has what it gains and costs).
"""

from __future__ import annotations

import numpy as np

# CityLearn 1.8.0's power-efficiency curve ([power / P, round-trip efficiency] breakpoints) and
# the exponent that turns it into the one-way efficiency (tests/test_plant.py checks both
# against the simulator's battery).
POWER_EFFICIENCY_CURVE = ((0.0, 0.83), (0.3, 0.83), (0.7, 0.9), (0.8, 0.9), (1.0, 0.85))
EFFICIENCY_SCALING = 0.5


def one_way_efficiency(energy_kwh: np.ndarray, nominal_power_kw: np.ndarray) -> np.ndarray:
    """Eta of each planned hour: energy (B, H) against each battery's rating (B,)."""
    x, y = np.array(POWER_EFFICIENCY_CURVE).T
    ratio = np.abs(np.asarray(energy_kwh, float)) / np.asarray(nominal_power_kw, float)[:, None]
    return np.interp(np.minimum(ratio, 1.0), x, y) ** EFFICIENCY_SCALING
