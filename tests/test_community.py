"""Community core and plan book: the record, the first uncontrolled hour, fallbacks, bad input."""

import numpy as np
import pytest

from ems_core.plans import Plan, PlanBook
from ems_sim.community import TIMESERIES_COLUMNS, Community
from ems_sim.dataset import DatasetError, load_phase


@pytest.fixture(scope="module")
def phase3():
    return load_phase("3")


def test_dataset_phase3(phase3):
    assert phase3.building_ids == tuple(f"Building_{i}" for i in range(11, 18))
    assert phase3.n_steps == 8760
    assert all(b.capacity_kwh == 6.4 and b.nominal_power_kw == 5.0 for b in phase3.batteries)
    assert np.all(phase3.solar_generation_kwh >= 0)


def test_dataset_errors_name_the_field():
    with pytest.raises(DatasetError, match="phase"):
        load_phase("9")
    with pytest.raises(DatasetError, match="buildings: Building_4 not in phase 3"):
        load_phase("3", ["11", "4"])


def test_first_hour_applies_nothing_and_record_is_consistent(phase3):
    com = Community(phase3.select(["Building_11", "Building_12"]), start=10, hours=5)
    applied0 = com.apply(10, np.array([3.0, -2.0]))
    assert np.all(applied0 == 0)
    for k in range(11, 15):
        obs = com.observation(k)
        assert obs.step == k and obs.price_per_kwh.shape == (24,)
        com.apply(k, np.array([2.0, 1.0]))
    assert com.finished and com.observation(15).done
    ts = com.timeseries()
    assert list(ts.columns) == list(TIMESERIES_COLUMNS) and len(ts) == 10
    b11 = ts[ts.building_id == "Building_11"]
    np.testing.assert_allclose(
        b11.net_consumption_kwh,
        b11.non_shiftable_load_kwh - b11.solar_generation_kwh + b11.battery_energy_kwh,
    )
    assert b11.soc_kwh.iloc[-1] > 0
    obs = com.observation(15)
    np.testing.assert_allclose(obs.soc_kwh, ts.groupby("building_id").soc_kwh.last().to_numpy())


def test_the_measured_inputs_are_known_a_step_ahead_and_are_the_observations(phase3):
    """What the node announces a step ahead (load, solar, weather of hour k) is what observation
    k + 1 then carries, whatever the batteries did in between; outside the run it is refused."""
    com = Community(phase3.select(["Building_11", "Building_12"]), start=10, hours=5)
    com.apply(10, np.zeros(2))
    for k in range(11, 15):
        ahead = com.measured(k + 1)  # before hour k's energy is applied
        com.apply(k, np.array([2.0, -1.0]))
        obs = com.observation(k + 1)
        for announced, observed in zip(
            ahead, (obs.non_shiftable_load_kwh, obs.solar_generation_kwh, obs.exogenous_values)
        ):
            np.testing.assert_array_equal(announced, observed)
    for step in (10, 16):
        with pytest.raises(ValueError, match="step"):
            com.measured(step)


def test_apply_rejects_bad_requests(phase3):
    com = Community(phase3, hours=3)
    with pytest.raises(ValueError, match="request_kwh"):
        com.apply(0, np.zeros(3))
    with pytest.raises(ValueError, match="request_kwh"):
        com.apply(0, np.full(7, np.nan))
    with pytest.raises(ValueError, match="step"):
        com.apply(1, np.zeros(7))


def test_plan_book_commitment_and_fallbacks():
    book = PlanBook(2)
    energy, why = book.energy_for(5)
    assert np.all(energy == 0) and why.startswith("fallback")
    book.add(Plan(5, 2, np.arange(8.0).reshape(2, 4)))
    assert book.energy_for(5)[1] == "plan" and list(book.energy_for(6)[0]) == [1.0, 5.0]
    energy, why = book.energy_for(7)  # past commitment, still inside the horizon
    assert list(energy) == [2.0, 6.0] and "past its commitment" in why
    assert book.energy_for(9)[1].startswith("fallback: no plan")
    with pytest.raises(ValueError, match="energy_kwh"):
        book.add(Plan(7, 1, np.full((2, 4), np.nan)))


def test_plan_book_says_why_a_replan_hour_lacks_its_plan():
    book = PlanBook(1)
    book.add(Plan(5, 1, np.ones((1, 3))))
    assert book.energy_with_reason(5, True, "optimal", 30.0)[1] == "plan"
    assert book.energy_with_reason(6, False, None, 30.0)[1].endswith("past its commitment")
    assert book.energy_with_reason(6, True, None, 2.5)[1].endswith("(no plan within 2.5 s)")
    assert book.energy_with_reason(6, True, "Infeasible", 2.5)[1].endswith(
        "(optimiser: Infeasible)"
    )


def test_the_control_loop_waits_on_the_runs_schedule_and_not_for_plans_that_cannot_come():
    """A resumed community (hour 1047 of a run that started at 1000, v_O = 3): the re-plan hours
    stay 1001 + 3n (1049, 1052, ...); until it holds a plan every hour waits; a held plan for a
    later hour means the optimiser planned the re-simulated hours already, so they wait for
    nothing."""
    from ems_core.schedule import ReplanSchedule
    from ems_sim.community import Community
    from ems_sim.dataset import load_phase
    from ems_sim.loop import ControlLoop

    com = Community(load_phase("3", ["11", "12"]), 1047, 30)
    loop = ControlLoop(com, ReplanSchedule.for_run(1000, 3), 0.5, resumed=True)
    assert [k for k in range(1047, 1056) if loop.needs_plan(k)] == [1049, 1052, 1055]
    assert loop.awaits(1048, False) and loop.awaits(1049, False)  # nothing held yet
    assert not loop.awaits(1049, True)
    assert loop.take_plan(1052, 3, 4, "optimal", com.data.building_ids, [0.5] * 8) == "optimal"
    assert not loop.awaits(1048, False) and not loop.awaits(1049, False)  # 1052's plan is held
    assert loop.awaits(1052, False) and loop.awaits(1055, False)
    assert loop.apply(1047, None) == "fallback: resumed after a restart, no battery energy"
    assert loop.apply(1048, None) == "fallback: no plan covers this hour, 0 kWh"
    assert loop.take_plan(1053, 3, 2, "optimal", ["x", "y"], [0.0] * 4).startswith(
        "rejected plan: building_ids"
    )
    assert loop.apply(1049, "rejected plan: building_ids: x").endswith(
        "(rejected plan: building_ids: x)"
    )


def test_a_resumed_community_waits_past_a_stale_plan_until_it_applies_a_fresh_one():
    """The latched plan can reach a restarted community after older plans of the optimiser's
    history: holding only a plan whose commitment ended, a hour inside the run's commitment waits
    for the fresh one; once a plan was applied, hours wait as in any run."""
    from ems_core.schedule import ReplanSchedule
    from ems_sim.community import Community
    from ems_sim.dataset import load_phase
    from ems_sim.loop import ControlLoop

    com = Community(load_phase("3", ["11", "12"]), 1043, 30)
    loop = ControlLoop(com, ReplanSchedule.for_run(1000, 3), 0.5, resumed=True)
    ids = com.data.building_ids
    assert [k for k in range(1043, 1048) if loop.needs_plan(k)] == [1043, 1046]
    assert loop.take_plan(1031, 3, 24, "optimal", ids, [0.1] * 48) == "optimal"
    assert loop.awaits(1044, False)  # 1031's commitment ended at 1033: stale
    assert loop.take_plan(1043, 3, 24, "optimal", ids, [0.2] * 48) == "optimal"
    assert not loop.awaits(1044, False)  # 1043 commits 1043-1045
    assert loop.apply(1043, None).startswith("fallback: resumed")
    assert loop.apply(1044, None) == "plan"
    assert loop.awaits(1046, False)  # a re-plan hour waits for its plan, as in any run
    assert loop.take_plan(1046, 1, 24, "optimal", ids, [0.3] * 48) == "optimal"
    assert not loop.awaits(1048, False)  # 1046's commitment ends at 1046, but caught up
    not_resumed = ControlLoop(
        Community(load_phase("3", ["11", "12"]), 1043, 30), ReplanSchedule.for_run(1000, 3), 0.5
    )
    assert not not_resumed.awaits(1044, False)
