"""CityLearn 1.8.0's electrical battery, re-stated as a small state machine.

Same physics as ``citylearn.energy_model.Battery`` (power-dependent efficiency curve, SOC-dependent
power limit, capacity fade, standby loss) and the same order of operations, so a sequence of
requested energies gives the same SOC, applied energy and capacity as CityLearn itself; the test
suite checks this against the real class. Energies are building side: +charge, -discharge, kWh.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# CityLearn 1.8.0 defaults: [x, y] breakpoints.
POWER_EFFICIENCY_CURVE = ((0.0, 0.83), (0.3, 0.83), (0.7, 0.9), (0.8, 0.9), (1.0, 0.85))
CAPACITY_POWER_CURVE = ((0.0, 1.0), (0.8, 1.0), (1.0, 0.2))
EFFICIENCY_SCALING = 0.5


def _curve(points, x: float) -> float:
    """Piecewise-linear lookup the way CityLearn does it.

    It extrapolates past the last breakpoint.
    """
    xs = [p[0] for p in points]
    ys = [p[1] for p in points]
    idx = max(0, int(np.argmax(x <= np.asarray(xs))) - 1)
    return ys[idx] + (ys[idx + 1] - ys[idx]) * (x - xs[idx]) / (xs[idx + 1] - xs[idx])


@dataclasses.dataclass
class Battery:
    """One building's battery.

    ``charge`` applies a request and returns the energy really applied.
    """

    capacity_kwh: float
    nominal_power_kw: float
    efficiency: float = 0.9
    capacity_loss_coefficient: float = 1e-5
    loss_coefficient: float = 0.0
    soc_kwh: float = 0.0

    def __post_init__(self):
        if not self.capacity_kwh > 0 or not self.nominal_power_kw > 0:
            raise ValueError("capacity_kwh and nominal_power_kw must be > 0")
        self.initial_capacity_kwh = self.capacity_kwh
        # CityLearn bases the power limit on the capacity before the latest fade step.
        self._previous_capacity_kwh = self.capacity_kwh
        self.current_efficiency = self.efficiency

    def max_power_kw(self) -> float:
        """Charge/discharge limit at the current SOC (capacity-power curve)."""
        soc_init = self.soc_kwh * (1.0 - self.loss_coefficient)
        return self.nominal_power_kw * _curve(
            CAPACITY_POWER_CURVE, soc_init / self._previous_capacity_kwh
        )

    def charge(self, energy_kwh: float) -> float:
        """Apply a requested building-side energy for one hour.

        Returns the energy actually applied.
        """
        energy = float(energy_kwh)
        limit = self.max_power_kw()
        energy = min(energy, limit) if energy >= 0 else max(-limit, energy)
        eta = (
            _curve(POWER_EFFICIENCY_CURVE, abs(energy) / self.nominal_power_kw)
            ** EFFICIENCY_SCALING
        )
        self.current_efficiency = eta

        soc_init = self.soc_kwh * (1.0 - self.loss_coefficient)
        if energy >= 0:
            soc = min(soc_init + energy * eta, self.capacity_kwh)
        else:
            soc = max(0.0, soc_init + energy / eta)
        balance = soc - self.soc_kwh * (1.0 - self.loss_coefficient)
        applied = balance / eta if balance >= 0 else balance * eta
        self.soc_kwh = soc

        fade = (
            self.capacity_loss_coefficient
            * self.initial_capacity_kwh
            * abs(applied)
            / (2 * self.capacity_kwh)
        )
        self._previous_capacity_kwh = self.capacity_kwh
        self.capacity_kwh = self.capacity_kwh - fade
        return applied
