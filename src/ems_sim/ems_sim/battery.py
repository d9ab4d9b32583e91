"""CityLearn 1.8.0's electrical battery, re-stated as a small state machine.

Same physics as ``citylearn.energy_model.Battery`` (power-dependent efficiency curve, SOC-dependent
power limit, capacity fade, standby loss) and the same order of operations, so a sequence of
requested energies gives the same SOC, applied energy and capacity as CityLearn itself; the test
suite checks this against the real class. Energies are building side: +charge, -discharge, kWh.

Control step: one ``charge`` call lasts ``step_hours`` (default 1). CityLearn 1.8.0 stores
``seconds_per_time_step`` but its battery never reads it (it caps a kWh request at the kW rating,
reads the efficiency curve at kWh/kW and applies the "hourly" ``loss_coefficient`` once per call),
which is only right for 1-hour steps. Here the cap of a step is rating x capacity-power curve x
step_hours; the efficiency curve, a property of the converter, is read at the power |E| /
step_hours / rating; and ``loss_coefficient`` stays a per-hour rate that compounds, a step keeping
(1 - loss) ** step_hours of the SOC, so four 15-min steps at rest lose what one hour does. The fade
is per kWh of throughput (a fraction of capacity per full cycle): slicing the throughput into
shorter steps does not change it, so it takes no step factor. At step_hours = 1 every expression is
CityLearn's bit for bit (x 1.0 and / 1.0 are exact; the standby factor is 1 - loss, not a power).
"""

from __future__ import annotations

import dataclasses
import math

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

    ``charge`` applies a request for one step of ``step_hours`` and returns the energy really
    applied. ``loss_coefficient`` is the standby loss per hour, whatever the step.
    """

    capacity_kwh: float
    nominal_power_kw: float
    efficiency: float = 0.9
    capacity_loss_coefficient: float = 1e-5
    loss_coefficient: float = 0.0
    soc_kwh: float = 0.0
    step_hours: float = 1.0

    def __post_init__(self):
        if not self.capacity_kwh > 0 or not self.nominal_power_kw > 0:
            raise ValueError("capacity_kwh and nominal_power_kw must be > 0")
        if not (self.step_hours > 0 and math.isfinite(self.step_hours)):
            raise ValueError(f"step_hours must be finite and > 0, got {self.step_hours}")
        self.initial_capacity_kwh = self.capacity_kwh
        # CityLearn bases the power limit on the capacity before the latest fade step.
        self._previous_capacity_kwh = self.capacity_kwh
        self.current_efficiency = self.efficiency

    def standby_retention(self) -> float:
        """Fraction of the SOC kept over one step: (1 - loss per hour) ** step_hours."""
        if self.step_hours == 1.0:
            return 1.0 - self.loss_coefficient  # CityLearn's expression, bit for bit
        return (1.0 - self.loss_coefficient) ** self.step_hours

    def max_power_kw(self) -> float:
        """Charge/discharge power limit at the current SOC (capacity-power curve)."""
        soc_init = self.soc_kwh * self.standby_retention()
        return self.nominal_power_kw * _curve(
            CAPACITY_POWER_CURVE, soc_init / self._previous_capacity_kwh
        )

    def max_energy_kwh(self) -> float:
        """Charge/discharge energy limit of the next step: the power limit times the step."""
        return self.max_power_kw() * self.step_hours

    def charge(self, energy_kwh: float) -> float:
        """Apply a requested building-side energy (kWh) over one step.

        Returns the energy actually applied.
        """
        energy = float(energy_kwh)
        limit = self.max_energy_kwh()
        energy = min(energy, limit) if energy >= 0 else max(-limit, energy)
        power_fraction = abs(energy) / self.step_hours / self.nominal_power_kw
        eta = _curve(POWER_EFFICIENCY_CURVE, power_fraction) ** EFFICIENCY_SCALING
        self.current_efficiency = eta

        retention = self.standby_retention()
        soc_init = self.soc_kwh * retention
        if energy >= 0:
            soc = min(soc_init + energy * eta, self.capacity_kwh)
        else:
            soc = max(0.0, soc_init + energy / eta)
        balance = soc - self.soc_kwh * retention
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
