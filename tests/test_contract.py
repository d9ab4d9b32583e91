"""The ROS contract (ems_core.contract): latest-value semantics for the forecast and the plan,
relative names under a namespace, one QoS per topic."""

import time

import pytest

from ems_core.contract import CLOCK, FORECAST, OBSERVATION, PLAN, TOPICS, publisher, subscription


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
            assert t.latest_qos().depth == 1 and t.latest_qos().durability == qos.durability
        else:
            with pytest.raises(ValueError, match=t.name):
                t.latest_qos()
    assert CLOCK.qos().depth == 10
