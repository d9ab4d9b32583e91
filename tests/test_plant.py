"""The plant-aware planner: the optimiser's efficiency curve is the simulator's, and at the
re-solve's fixed point the planned SOC trajectory is what CityLearn's battery
does with the plan."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ems_core.schedule import ReplanSchedule
from ems_optimizer.fhc import FhcProblem
from ems_optimizer.planner import EffectiveForecast, Planner, PlanningState
from ems_optimizer.plant import EFFICIENCY_SCALING, POWER_EFFICIENCY_CURVE, one_way_efficiency
from ems_sim import battery

B, H = 2, 6


def test_curve_is_the_simulators():
    assert POWER_EFFICIENCY_CURVE == battery.POWER_EFFICIENCY_CURVE
    assert EFFICIENCY_SCALING == battery.EFFICIENCY_SCALING


@settings(max_examples=200, deadline=None)
@given(st.floats(-5.0, 5.0), st.floats(0.0, 5.0))
def test_efficiency_equals_the_battery_s(energy, soc):
    bat = battery.Battery(capacity_kwh=10.0, nominal_power_kw=5.0, soc_kwh=soc)
    bat.charge(energy)
    assert one_way_efficiency(np.array([[energy]]), np.array([5.0]))[0, 0] == pytest.approx(
        bat.current_efficiency, abs=1e-12
    )


def plan(seed, plant_iterations):
    rng = np.random.default_rng(seed)
    state = PlanningState(
        step=0,
        soc_kwh=np.array([1.0, 3.0]),
        capacity_kwh=np.full(B, 6.4),
        nominal_power_kw=np.full(B, 5.0),
        efficiency=np.full(B, 0.9),
        price_per_kwh=np.array([0.1, 0.1, 0.5, 0.5, 0.2, 0.6]),
        carbon_kg_per_kwh=np.full(H, 0.3),
        previous_district_net_kwh=1.0,
    )
    planner = Planner(
        FhcProblem(B, H, 1, 0.5, solver="piqp"),
        ReplanSchedule(0, 1),
        plant_iterations=plant_iterations,
    )  # starts from the schema's sqrt(0.9)
    planner.on_forecast(EffectiveForecast(0, 1, rng.uniform(0.5, 3.0, (1, B, H)), np.ones(1)))
    return state, planner.on_state(state)


def simulated_soc(state, energy):
    out = np.zeros_like(energy)
    for b in range(B):
        bat = battery.Battery(
            6.4, 5.0, 0.9, capacity_loss_coefficient=0.0, soc_kwh=state.soc_kwh[b]
        )
        for t, e in enumerate(energy[b]):
            bat.charge(e)
            out[b, t] = bat.soc_kwh
    return out


@pytest.mark.parametrize("seed", range(4))
def test_plant_aware_plan_predicts_the_battery(seed):
    state, constant = plan(seed, 0)
    _, aware = plan(seed, 8)
    assert constant.ok and aware.ok
    # The schema's constant sqrt(0.9) misjudges every hour (the plant has 0.911 below 30 % of
    # its rating); the re-solves with the plan's own efficiency don't.
    assert np.abs(simulated_soc(state, constant.energy_kwh) - constant.soc_kwh).max() > 1e-2
    assert np.abs(simulated_soc(state, aware.energy_kwh) - aware.soc_kwh).max() < 1e-6


def test_plant_iterations_must_not_be_negative():
    with pytest.raises(ValueError, match="plant_iterations"):
        Planner(FhcProblem(B, H, 1, 0.5), ReplanSchedule(0, 1), plant_iterations=-1)
