"""The ROS contract (ems_core.contract): latest-value semantics for the forecast and the plan,
relative names under a namespace, one QoS per topic."""

import math
import time

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ems_core.contract import (
    CLOCK,
    FORECAST,
    OBSERVATION,
    PLAN,
    SCENARIO_BITS,
    TOPICS,
    fan_precision,
    float64_field,
    publisher,
    subscription,
)


def spin_until(executor, predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    return predicate()


def test_a_node_that_joins_late_gets_only_the_newest_plan(ros_context):
    """Five plans published, then a reader joins: it gets the newest one, not a backlog."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from ems_msgs.msg import BatteryPlan

    writer = rclpy.create_node("planner", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(writer)
    pub = publisher(writer, PLAN.name)
    for origin in range(5):
        pub.publish(BatteryPlan(origin_step=origin))
    late = rclpy.create_node("late", context=ros_context)
    executor.add_node(late)
    got, everything = [], []
    subscription(late, PLAN.name, lambda m: got.append(m.origin_step), latest=True)
    subscription(
        late, PLAN.name, lambda m: everything.append(m.origin_step)
    )  # a recorder's reader
    # let the backlog land before anything is taken from the readers' queues: a callback run
    # while it is still arriving (a loaded machine) would take an older plan first
    deadline = time.monotonic() + 10.0
    while pub.get_subscription_count() < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    assert spin_until(executor, lambda: got and len(everything) == 5)
    spin_until(executor, lambda: False, 0.5)  # anything else on its way
    assert got == [4]
    assert everything == [0, 1, 2, 3, 4]
    executor.shutdown()


def test_endpoints_live_in_the_node_namespace(ros_context):
    import rclpy

    node = rclpy.create_node("community", namespace="/site_a", context=ros_context)
    publisher(node, OBSERVATION.name)
    subscription(node, FORECAST.name, lambda m: None, latest=True)
    names = {name for name, _ in node.get_topic_names_and_types()}
    assert {"/site_a/ems/observation", "/site_a/ems/forecast"} <= names
    assert "/ems/observation" not in names


def test_every_topic_has_one_qos_and_only_latched_ones_a_latest_reader():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    for t in TOPICS.values():
        qos = t.qos()
        assert qos.reliability == ReliabilityPolicy.RELIABLE
        assert (qos.durability == DurabilityPolicy.TRANSIENT_LOCAL) == t.latched
        if t.latched:
            # the forecast may come a step early (the lookahead): its acting reader keeps two
            assert t.latest_qos().depth == (2 if t is FORECAST else 1)
            assert t.latest_qos().durability == qos.durability
        else:
            with pytest.raises(ValueError, match=t.name):
                t.latest_qos()
    assert CLOCK.qos().depth == 10


# --- the precision a scenario fan travels with -------------------------------------------------

# normal floats and zero (a subnormal's bits are not significant bits: see fan_precision)
finite = st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=False, width=64)


def _significant_bits(x: float) -> int:
    """The number of significant bits of x's mantissa (0 for zero)."""
    if x == 0.0:
        return 0
    mantissa, _ = math.frexp(abs(x))  # in [0.5, 1)
    numerator = mantissa.as_integer_ratio()[0]
    return numerator.bit_length()


@given(
    hnp.arrays(np.float64, st.integers(1, 50), elements=finite.filter(lambda v: abs(v) < 1e300))
)
@settings(max_examples=200, deadline=None, database=None)
def test_a_fan_keeps_13_significant_bits_within_half_a_unit(values):
    rounded = fan_precision(values)
    assert SCENARIO_BITS == 13 and rounded.dtype == np.float64 and rounded.shape == values.shape
    # within half a unit of the 13th bit: relative error <= 2**-13 (exactly, not approximately)
    err = np.abs(rounded - values)
    assert np.all(err <= np.abs(values) * 2.0**-13)
    assert all(_significant_bits(v) <= 13 for v in rounded.tolist())
    assert np.array_equal(np.sign(rounded), np.sign(values))  # sign and zero kept
    assert np.array_equal(fan_precision(rounded), rounded)  # idempotent
    order = np.argsort(values, kind="stable")
    assert np.all(np.diff(rounded[order]) >= 0)  # order kept (never crossed)


def test_fan_precision_rounds_half_away_from_zero_and_carries_into_the_exponent():
    one_ulp = 2.0**-12  # the 13th significant bit of a value in [1, 2)
    assert fan_precision(np.array([1 + one_ulp / 2]))[0] == 1 + one_ulp  # a half rounds up
    assert fan_precision(np.array([-(1 + one_ulp / 2)]))[0] == -(1 + one_ulp)
    assert fan_precision(np.array([1 + one_ulp / 2 - 2**-40]))[0] == 1.0
    assert fan_precision(np.array([np.nextafter(2.0, 0.0)]))[0] == 2.0  # carry: 1.11..1 -> 2
    assert fan_precision(np.array([3.14159265358979]), bits=53)[0] == 3.14159265358979
    with pytest.raises(ValueError, match="bits"):
        fan_precision(np.ones(2), bits=0)


def test_a_fan_at_its_precision_takes_about_a_third_of_the_bag(tmp_path):
    """75 scenarios x 7 buildings x 24 leads, noisy like a real fan: written by the run's own
    recorder (MCAP, zstd chunks), the rounded fan takes well under half the full one."""
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message

    from ems_forecaster.forecaster_node import forecast_msg
    from ems_forecaster.service import IssuedForecast
    from ems_sim.bag import BagRecorder

    rng = np.random.default_rng(0)
    point = rng.uniform(-5.0, 15.0, (7, 24))

    def stored(name, transform):
        bag = BagRecorder(tmp_path / name, topics=[FORECAST.name])
        for k in range(10):
            fan = transform(point * (1 + 0.2 * rng.standard_normal((75, 7, 24))))
            fc = IssuedForecast(k, k + 1, point, fan, np.full(75, 1 / 75), "test")
            bag.write(
                FORECAST.name, k, serialize_message(forecast_msg(fc, list("abcdefg"), Time()))
            )
        bag.close()
        return sum(f.stat().st_size for f in (tmp_path / name).glob("*.mcap"))

    full, rounded = stored("full", lambda f: f), stored("fan", fan_precision)
    assert rounded < 0.45 * full, (rounded, full)


@given(
    hnp.arrays(
        st.sampled_from([np.float64, np.float32, np.int64]),
        hnp.array_shapes(max_dims=3, max_side=6),
    ),
    st.booleans(),
)
@settings(max_examples=100, deadline=None, database=None)
def test_a_field_from_float64_field_serialises_as_the_list_of_its_values(values, transposed):
    """The fast setter path changes nothing a reader sees: the same values, bit for bit, as a list
    of floats after a round trip through CDR, for any dtype, shape or memory order (NaN,
    infinities and -0.0 included). (Whole CDR buffers are not compared: padding bytes are not
    guaranteed.)"""
    from rclpy.serialization import deserialize_message, serialize_message

    from ems_msgs.msg import ScenarioForecast

    a = values.T if transposed else values
    fast, slow = ScenarioForecast(), ScenarioForecast()
    fast.scenarios = float64_field(a.ravel())
    slow.scenarios = [float(v) for v in a.ravel()]
    got, want = (
        np.asarray(deserialize_message(serialize_message(m), ScenarioForecast).scenarios)
        for m in (fast, slow)
    )
    assert got.dtype == want.dtype == np.float64
    assert got.tobytes() == want.tobytes()


def test_float64_field_keeps_nan_infinities_and_signed_zero():
    field = float64_field(np.array([np.nan, np.inf, -np.inf, -0.0, 1e-310]))
    assert math.isnan(field[0]) and field[1:3].tolist() == [math.inf, -math.inf]
    assert math.copysign(1.0, field[3]) == -1.0 and field[4] == 1e-310
