"""The safety envelope between any plan and the battery, and the plan watchdog. Pure core (no ROS).

Every setpoint the gateway writes comes out of :func:`apply_envelope`, in this order:

1. no valid plan (watchdog expired, or a non-finite request) -> the safe setpoint;
2. the battery's power limits;
3. the SOC bounds, using the *measured* SOC: charging stops short of ``soc_max_kwh`` and
   discharging short of ``soc_min_kwh`` over the next ``lookahead_h`` hours (conservatively:
   charge counted without losses, discharge divided by the efficiency);
4. the ramp-rate limit from the previous setpoint — unless a hard limit (2, 3) needs a faster
   change: hard limits always win, so the output is inside them whatever the input.

Powers in kW, building side: +charge, -discharge.
"""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class Limits:
    """A battery's hard limits and the envelope's settings (kW, kWh, kW/s)."""

    max_charge_kw: float
    max_discharge_kw: float
    soc_min_kwh: float
    soc_max_kwh: float
    ramp_kw_per_s: float = math.inf
    efficiency: float = 0.9  # used to project discharge: SOC falls by P / efficiency
    safe_kw: float = 0.0

    def __post_init__(self):
        for name in ("max_charge_kw", "max_discharge_kw", "ramp_kw_per_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.soc_min_kwh <= self.soc_max_kwh:
            raise ValueError(
                f"soc_min_kwh, soc_max_kwh: need 0 <= min <= max, got {self.soc_min_kwh}, "
                f"{self.soc_max_kwh}"
            )
        if not 0 < self.efficiency <= 1:
            raise ValueError(f"efficiency: must be in (0, 1], got {self.efficiency}")
        if not math.isfinite(self.safe_kw):
            raise ValueError(f"safe_kw: must be finite, got {self.safe_kw}")


@dataclasses.dataclass(frozen=True)
class Decision:
    """What the envelope decided: the setpoint to write and each intervention, with its reason."""

    setpoint_kw: float
    interventions: tuple[
        tuple[str, str], ...
    ]  # (kind, reason): watchdog, invalid_request, power_limit, soc_max, soc_min, ramp

    @property
    def kinds(self) -> tuple[str, ...]:
        """The kinds of the interventions, in order."""
        return tuple(k for k, _ in self.interventions)


def hard_band(soc_kwh: float, lookahead_h: float, limits: Limits) -> tuple[float, float]:
    """[lo, hi] kW allowed by the power limits and the SOC bounds; always contains 0."""
    hi, lo = limits.max_charge_kw, -limits.max_discharge_kw
    if not math.isfinite(soc_kwh):
        return 0.0, 0.0
    if lookahead_h > 0:
        hi = min(hi, max(0.0, (limits.soc_max_kwh - soc_kwh) / lookahead_h))
        lo = max(lo, -max(0.0, (soc_kwh - limits.soc_min_kwh) * limits.efficiency / lookahead_h))
    else:
        hi = hi if soc_kwh < limits.soc_max_kwh else 0.0
        lo = lo if soc_kwh > limits.soc_min_kwh else 0.0
    return lo, hi


def apply_envelope(
    request_kw: float,
    soc_kwh: float,
    previous_kw: float,
    dt_s: float,
    lookahead_h: float,
    limits: Limits,
    watchdog: str | None = None,
) -> Decision:
    """The setpoint to write for ``request_kw`` (the plan's power now); ``watchdog``: why there is
    no valid plan.
    """
    notes = []
    target = request_kw
    if watchdog is not None:
        target = limits.safe_kw
        notes.append(("watchdog", watchdog))
    elif not math.isfinite(request_kw):
        target = limits.safe_kw
        notes.append(
            (
                "invalid_request",
                f"request {request_kw} kW is not finite: safe setpoint {limits.safe_kw:g} kW",
            )
        )
    if target > limits.max_charge_kw:
        notes.append(
            (
                "power_limit",
                f"request {target:.3f} kW above the charge limit {limits.max_charge_kw:g} kW",
            )
        )
    elif target < -limits.max_discharge_kw:
        notes.append(
            (
                "power_limit",
                f"request {target:.3f} kW below the discharge limit "
                f"-{limits.max_discharge_kw:g} kW",
            )
        )
    target = min(max(target, -limits.max_discharge_kw), limits.max_charge_kw)
    lo, hi = hard_band(soc_kwh, lookahead_h, limits)
    if target > hi:
        notes.append(
            (
                "soc_max",
                f"SOC {soc_kwh:.3f} kWh near the upper bound {limits.soc_max_kwh:.3f} kWh: "
                f"charge {target:.3f} -> {hi:.3f} kW",
            )
        )
    elif target < lo:
        notes.append(
            (
                "soc_min",
                f"SOC {soc_kwh:.3f} kWh near the lower bound {limits.soc_min_kwh:.3f} kWh: "
                f"discharge {target:.3f} -> {lo:.3f} kW",
            )
        )
    target = min(max(target, lo), hi)
    out = target
    if math.isfinite(limits.ramp_kw_per_s) and math.isfinite(previous_kw):
        step = limits.ramp_kw_per_s * max(0.0, dt_s)
        ramped = min(max(target, previous_kw - step), previous_kw + step)
        out = min(max(ramped, lo), hi)
        if ramped != target:
            why = (
                f"ramp {limits.ramp_kw_per_s:g} kW/s: {previous_kw:.3f} -> {out:.3f} kW "
                f"(target {target:.3f} kW)"
            )
            if out != ramped:
                why += ", faster than the ramp where a hard limit requires it"
            notes.append(("ramp", why))
    return Decision(float(out), tuple(notes))


class Watchdog:
    """Expires when no valid plan has covered the current hour for ``timeout_s`` (of the given
    clock).
    """

    def __init__(self, timeout_s: float, now_s: float):
        if not timeout_s > 0:
            raise ValueError(f"watchdog_timeout_s: must be > 0, got {timeout_s}")
        self.timeout_s = timeout_s
        self.last_covered_s = now_s

    def check(self, now_s: float, covered: bool) -> str | None:
        """None while a plan covers now or within the timeout; else the reason."""
        if covered:
            self.last_covered_s = now_s
            return None
        gap = now_s - self.last_covered_s
        if gap <= self.timeout_s:
            return None
        return (
            f"no valid plan covering now for {gap:.1f} s (limit {self.timeout_s:g} s): "
            "safe setpoint"
        )
