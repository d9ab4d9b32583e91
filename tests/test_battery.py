"""The battery port against CityLearn 1.8.0's own energy_model.Battery."""

import numpy as np
import pytest
from citylearn.energy_model import Battery as CityLearnBattery
from hypothesis import given, settings
from hypothesis import strategies as st

from ems_sim.battery import Battery


def _run_both(requests, capacity=6.4, power=5.0, loss=0.0):
    ref = CityLearnBattery(
        capacity=capacity,
        nominal_power=power,
        capacity_loss_coefficient=1e-5,
        loss_coefficient=loss,
        efficiency=0.9,
    )
    ours = Battery(capacity, power, 0.9, 1e-5, loss)
    rows = []
    for e in requests:
        ref.charge(e)
        ref.next_time_step()
        applied = ours.charge(e)
        rows.append(
            (
                ref.soc[-1],
                ours.soc_kwh,
                ref.energy_balance[-1],
                applied,
                ref.capacity,
                ours.capacity_kwh,
            )
        )
    return np.array(rows)


@pytest.mark.parametrize("seed", range(5))
def test_random_actions_match_citylearn(seed):
    rng = np.random.default_rng(seed)
    requests = rng.uniform(-7, 7, size=2000) * rng.integers(0, 2, size=2000)
    rows = _run_both(requests)
    np.testing.assert_allclose(rows[:, 1], rows[:, 0], rtol=0, atol=1e-12)  # SOC
    np.testing.assert_allclose(rows[:, 3], rows[:, 2], rtol=0, atol=1e-12)  # applied energy
    np.testing.assert_allclose(rows[:, 5], rows[:, 4], rtol=0, atol=1e-12)  # faded capacity


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-6, 6, allow_nan=False), min_size=1, max_size=60),
    st.sampled_from([0.0, 0.006]),
)
def test_property_matches_citylearn(requests, loss):
    rows = _run_both(requests, loss=loss)
    np.testing.assert_allclose(rows[:, 1], rows[:, 0], atol=1e-12)
    np.testing.assert_allclose(rows[:, 3], rows[:, 2], atol=1e-12)


def test_power_limited_near_full_charge():
    b = Battery(6.4, 5.0)
    for _ in range(5):
        b.charge(5.0)
    assert b.soc_kwh > 0.8 * 6.4
    assert b.max_power_kw() < 2.0  # the capacity-power curve, not the 5 kW rating
    assert b.soc_kwh <= b.capacity_kwh < 6.4


def test_rejects_bad_spec():
    with pytest.raises(ValueError, match="capacity_kwh"):
        Battery(0.0, 5.0)
