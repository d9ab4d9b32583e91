"""The battery at control steps other than 1 hour (ems_sim.battery's module docstring).

CityLearn 1.8.0's Battery stores ``seconds_per_time_step`` but never reads it, so it is the
reference at other steps only once its per-step quantities are expressed for the step: a rating of
P x step (kWh per step) and a standby loss of 1 - (1 - loss) ** step per step. The rest is checked
against hand-computed cases and properties.
"""

import math

import numpy as np
import pytest
from citylearn.energy_model import Battery as CityLearnBattery
from hypothesis import given, settings
from hypothesis import strategies as st

from ems_sim.battery import Battery

CAP, POWER = 6.4, 5.0


def _citylearn(seconds, nominal_power=POWER, loss=0.0, capacity_loss=1e-5):
    return CityLearnBattery(
        capacity=CAP,
        nominal_power=nominal_power,
        capacity_loss_coefficient=capacity_loss,
        loss_coefficient=loss,
        efficiency=0.9,
        seconds_per_time_step=seconds,
    )


def _trajectory(battery, requests):
    """(SOC, applied, capacity) after each request, for ours or CityLearn's."""
    rows = []
    for e in requests:
        if isinstance(battery, Battery):
            applied = battery.charge(e)
            rows.append((battery.soc_kwh, applied, battery.capacity_kwh))
        else:
            battery.charge(e)
            battery.next_time_step()
            rows.append((battery.soc[-1], battery.energy_balance[-1], battery.capacity))
    return np.array(rows)


def _requests(seed, n, scale):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.4 * scale, 1.4 * scale, n) * rng.integers(0, 2, n)


@pytest.mark.parametrize("seconds", [900, 1800])
def test_citylearn_ignores_seconds_per_time_step(seconds):
    # Why CityLearn cannot be used as is below 1 hour: the same requests give the same trajectory.
    requests = _requests(0, 300, POWER)
    short = _trajectory(_citylearn(seconds, loss=0.006), requests)
    hourly = _trajectory(_citylearn(3600, loss=0.006), requests)
    assert _citylearn(seconds).seconds_per_time_step == seconds
    np.testing.assert_array_equal(short, hourly)


@pytest.mark.parametrize("loss", [0.0, 0.006])
def test_hourly_step_is_citylearn_bit_for_bit(loss):
    requests = _requests(1, 3000, POWER)
    ours = _trajectory(Battery(CAP, POWER, 0.9, 1e-5, loss, step_hours=1.0), requests)
    np.testing.assert_array_equal(ours, _trajectory(_citylearn(3600, loss=loss), requests))


@pytest.mark.parametrize("seconds", [900, 1800])
@pytest.mark.parametrize("loss", [0.0, 0.006, 0.05])
def test_short_step_is_citylearn_with_per_step_rating_and_loss(seconds, loss):
    h = seconds / 3600
    requests = _requests(seconds, 3000, POWER * h)
    ours = _trajectory(Battery(CAP, POWER, 0.9, 1e-5, loss, step_hours=h), requests)
    ref = _citylearn(seconds, nominal_power=POWER * h, loss=1 - (1 - loss) ** h)
    np.testing.assert_allclose(ours, _trajectory(ref, requests), rtol=0, atol=1e-12)


def _eta(power_fraction):
    # CityLearn's default curve between its 0.3 (0.83) and 0.7 (0.9) breakpoints, square-rooted
    assert 0.3 <= power_fraction <= 0.7
    return math.sqrt(0.83 + (0.9 - 0.83) * (power_fraction - 0.3) / 0.4)


def test_four_quarter_hours_at_constant_power_reach_the_hourly_soc():
    # 2 kW for an hour on a 5 kW battery, no losses, no fade: efficiency at 0.4 of the rating
    hourly = Battery(CAP, POWER, capacity_loss_coefficient=0.0)
    quarter = Battery(CAP, POWER, capacity_loss_coefficient=0.0, step_hours=0.25)
    assert hourly.charge(2.0) == pytest.approx(2.0, abs=1e-15)
    applied = [quarter.charge(0.5) for _ in range(4)]
    assert applied == pytest.approx([0.5] * 4, abs=1e-15)
    assert hourly.soc_kwh == pytest.approx(2.0 * _eta(0.4), abs=1e-15)
    assert quarter.soc_kwh == pytest.approx(2.0 * _eta(0.4), abs=1e-14)
    assert quarter.current_efficiency == pytest.approx(_eta(0.4), abs=1e-15)
    # ... and back: 2 kW of discharge for 30 min as two 15-min steps or one 30-min step
    half = Battery(CAP, POWER, capacity_loss_coefficient=0.0, soc_kwh=3.0, step_hours=0.5)
    quarter = Battery(CAP, POWER, capacity_loss_coefficient=0.0, soc_kwh=3.0, step_hours=0.25)
    assert half.charge(-1.0) == pytest.approx(-1.0, abs=1e-15)
    assert quarter.charge(-0.5) + quarter.charge(-0.5) == pytest.approx(-1.0, abs=1e-15)
    assert half.soc_kwh == pytest.approx(3.0 - 1.0 / _eta(0.4), abs=1e-15)
    assert quarter.soc_kwh == pytest.approx(half.soc_kwh, abs=1e-14)


def test_rating_caps_the_energy_of_a_step():
    # 10 kWh asked of an empty 5 kW battery in 15 min: 5 kW x 0.25 h at the full-power efficiency
    b = Battery(CAP, POWER, step_hours=0.25)
    assert b.max_power_kw() == POWER and b.max_energy_kwh() == 1.25
    assert b.charge(10.0) == pytest.approx(1.25, abs=1e-15)
    assert b.soc_kwh == pytest.approx(1.25 * math.sqrt(0.85), abs=1e-15)
    b = Battery(CAP, POWER, soc_kwh=3.0, step_hours=0.25)
    assert b.charge(-10.0) == pytest.approx(-1.25, abs=1e-15)
    assert b.soc_kwh == pytest.approx(3.0 - 1.25 / math.sqrt(0.85), abs=1e-15)


@pytest.mark.parametrize("step_hours,steps", [(0.25, 4), (0.5, 2), (1 / 12, 12), (1.0, 1)])
def test_standby_loss_per_hour_compounds_over_the_steps_of_an_hour(step_hours, steps):
    b = Battery(CAP, POWER, loss_coefficient=0.01, soc_kwh=4.0, step_hours=step_hours)
    for _ in range(steps):
        assert b.charge(0.0) == 0.0
    assert b.soc_kwh == pytest.approx(4.0 * 0.99, rel=1e-14)
    assert b.standby_retention() ** steps == pytest.approx(0.99, rel=1e-14)


def test_standby_loss_while_charging_is_a_geometric_series():
    # soc_n = r * soc_{n-1} + e * eta, r = 0.98 ** 0.25: SOC after n steps in closed form
    r, e = 0.98**0.25, 0.5
    b = Battery(CAP, POWER, 0.9, 0.0, 0.02, soc_kwh=1.0, step_hours=0.25)
    for n in range(1, 9):
        assert b.charge(e) == pytest.approx(e, abs=1e-14)  # applied excludes the standby loss
        expected = r**n * 1.0 + e * _eta(0.4) * (1 - r**n) / (1 - r)
        assert b.soc_kwh == pytest.approx(expected, rel=1e-14)


def test_fade_follows_throughput_not_the_step():
    # The same 2 kWh of throughput as four 15-min steps or one hour: the same fade, to O(fade^2)
    hourly = Battery(CAP, POWER, capacity_loss_coefficient=1e-3)
    quarter = Battery(CAP, POWER, capacity_loss_coefficient=1e-3, step_hours=0.25)
    hourly.charge(2.0)
    for _ in range(4):
        quarter.charge(0.5)
    fade = 1e-3 * CAP * 2.0 / (2 * CAP)  # capacity_loss_coefficient x full cycles (2 kWh / 2C)
    assert CAP - hourly.capacity_kwh == pytest.approx(fade, rel=1e-12)
    assert abs((CAP - quarter.capacity_kwh) - fade) < fade**2 / CAP  # later steps: smaller C


def test_finer_steps_track_the_capacity_power_curve():
    # Full-rating charge from 70 % for an hour: the SOC-dependent cap converges as the step shrinks
    def soc_after_an_hour(step_hours):
        b = Battery(CAP, POWER, soc_kwh=0.7 * CAP, step_hours=step_hours)
        for _ in range(round(1 / step_hours)):
            b.charge(POWER * step_hours)
        return b.soc_kwh

    fine, quarter, hourly = (soc_after_an_hour(h) for h in (1 / 120, 0.25, 1.0))
    assert hourly == pytest.approx(CAP, rel=1e-5)  # one hourly step at 5 kW overshoots to full
    assert fine < quarter < hourly
    assert quarter - fine < 0.1 * (hourly - fine)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(-12, 12, allow_nan=False), min_size=1, max_size=40),
    st.sampled_from([1 / 60, 1 / 12, 0.25, 0.5, 1.0, 2.0]),
    st.sampled_from([0.0, 0.006, 0.05]),
    st.floats(0.0, 1.0),
)
def test_conservation_and_bounds_property(requests, step_hours, loss, soc0):
    b = Battery(CAP, POWER, 0.9, 1e-4, loss, soc_kwh=soc0 * CAP, step_hours=step_hours)
    for request in requests:
        before, bound = b.soc_kwh, b.capacity_kwh
        # CityLearn's order: the SOC is capped before the fade, so it may exceed the faded
        # capacity by the last fade; the next charge trims that off, a discharge may keep it.
        kept = before * (1 - loss) ** step_hours
        trimmed = max(0.0, kept - bound) + 1e-9
        applied = b.charge(request)
        eta = b.current_efficiency
        net = b.soc_kwh - before * (1 - loss) ** step_hours  # SOC change beyond the standby loss
        assert applied == pytest.approx(net / eta if net >= 0 else net * eta, abs=1e-9)
        assert 0.0 <= b.soc_kwh <= max(bound, kept)
        assert abs(applied) <= POWER * step_hours + 1e-9
        assert abs(applied) <= abs(request) + trimmed
        assert applied * request >= 0 or abs(applied) <= trimmed
        assert 0 < b.capacity_kwh <= bound


def test_step_hours_is_validated_and_defaults_to_an_hour():
    assert Battery(CAP, POWER, 0.9, 1e-5, 0.0, 1.0).step_hours == 1.0  # positional use unchanged
    for bad in (0.0, -0.25, math.nan, math.inf):
        with pytest.raises(ValueError, match="step_hours"):
            Battery(CAP, POWER, step_hours=bad)
