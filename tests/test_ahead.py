"""The forecaster's step gate: each step's measured inputs once, in order, from the observation or
the community's announcement a step ahead (ems_forecaster.ahead)."""

from hypothesis import given, settings
from hypothesis import strategies as st

from ems_forecaster.ahead import StepGate


def test_the_first_copy_of_a_step_is_taken_and_the_second_ignored():
    gate = StepGate()
    assert gate.offer(1, "obs 1", announced=False) == ["obs 1"]
    assert gate.offer(2, "ann 2", announced=True) == ["ann 2"]
    assert gate.offer(2, "obs 2", announced=False) == []  # the same step again
    assert gate.offer(3, "ann 3", announced=True) == ["ann 3"]
    assert gate.last == 3


def test_an_announcement_that_overtakes_its_predecessor_waits_for_it():
    gate = StepGate()
    assert gate.offer(2, "ann 2", announced=True) == []  # nothing taken yet: hold it
    assert gate.offer(1, "obs 1", announced=False) == ["obs 1", "ann 2"]
    assert gate.offer(2, "obs 2", announced=False) == []
    assert gate.offer(4, "ann 4", announced=True) == []  # step 3 is missing
    assert gate.offer(3, "obs 3", announced=False) == ["obs 3", "ann 4"]


def test_only_an_observation_behind_the_copy_in_flight_goes_backwards():
    gate = StepGate()
    assert not gate.behind(5)  # nothing taken yet
    gate.offer(1, "obs 1", announced=False)
    gate.offer(2, "ann 2", announced=True)
    assert not gate.behind(1) and not gate.behind(2)  # late copies of steps taken, as expected
    gate.offer(3, "ann 3", announced=True)
    assert gate.behind(1) and not gate.behind(2)


def test_an_observation_with_a_gap_is_taken_and_drops_a_stale_announcement():
    gate = StepGate()
    gate.offer(1, "obs 1", announced=False)
    assert gate.offer(4, "ann 4", announced=True) == []
    assert gate.offer(5, "obs 5", announced=False) == ["obs 5"]  # a restart's gap
    assert gate.offer(4, "obs 4", announced=False) == []
    assert gate.offer(6, "obs 6", announced=False) == ["obs 6"]  # the held one is gone


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 30), st.randoms(use_true_random=False))
def test_any_interleaving_of_the_two_topics_takes_every_step_once_in_order(n, rnd):
    """Each topic delivers in its own order, but the two interleave anyhow (an announcement may
    even overtake the observation published before it): every step is taken, once, in order."""
    obs_q = [(k, False) for k in range(1, n + 1)]
    ann_q = [(k, True) for k in range(2, n + 1)]
    gate, taken = StepGate(), []
    while obs_q or ann_q:
        q = obs_q if (obs_q and (not ann_q or rnd.random() < 0.5)) else ann_q
        step, announced = q.pop(0)
        taken += gate.offer(step, (step, announced), announced)
    assert [s for s, _ in taken] == list(range(1, n + 1))
