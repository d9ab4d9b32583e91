"""The ROS contract: every EMS topic's name, message type and QoS (docs/design.md section 3).

Names here are the topics' *bag names* ("/ems/plan"): what bags, readers and the live view call
them. Nodes create their endpoints under the *relative* name ("ems/plan"), so a node started in
namespace /site_a talks on /site_a/ems/plan and two sites share one DDS domain without crosstalk;
``/clock`` is remapped into the namespace the same way (``graph.py`` passes ``-r /clock:=clock``).

QoS: reliable, keep-last ``depth`` (100) for every writer and for readers that need every message
(the metrics node, bag recorders), so a reader that lags the lock-step loses nothing. The forecast
and the plan are also *latest values*: their writers are transient-local, and the readers that act
on them (the optimiser, the community, the gateway) subscribe with ``latest_qos()``, depth 1 (2
for the forecast, which may come a step early), so a node that (re)joins gets the current one at
once and never a backlog of stale ones.

Scenario fans travel with ``SCENARIO_BITS`` significant bits (`fan_precision`): the forecaster
rounds every scenario value once, when it issues a fan of N > 1, so the live graph, the in-process
run and a replay all plan from the same numbers. The wire type stays float64, but the dropped
bits are zeros, so the bag's zstd chunks shrink to about a third (docs/design.md section 3). A
point forecast keeps full precision, and so does a fan that is only the point repeated (the
oracle's `perfect` scenarios): repeats compress by themselves.
"""

from __future__ import annotations

import array
import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Topic:
    """One EMS topic."""

    name: str  # the bag name, absolute and namespace-free: "/ems/plan"
    msg_type: str  # "ems_msgs/msg/BatteryPlan"
    latched: bool  # transient-local: a (re)joining reader gets the newest at once
    depth: int = 100
    latest_depth: int = 1  # what a reader of the newest value only keeps (``latest_qos``)

    @property
    def relative(self) -> str:
        """The name a node creates its endpoint under (resolved in the node's namespace)."""
        return self.name.lstrip("/")

    def qos(self):
        """The rclpy QoS profile every publisher and subscriber of this topic uses."""
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        durability = (
            DurabilityPolicy.TRANSIENT_LOCAL if self.latched else DurabilityPolicy.VOLATILE
        )
        return QoSProfile(
            depth=self.depth, reliability=ReliabilityPolicy.RELIABLE, durability=durability
        )

    def latest_qos(self):
        """The QoS of a reader that acts on the newest value only (depth ``latest_depth``)."""
        if not self.latched:
            raise ValueError(f"{self.name}: a stream, not a latest value")
        qos = self.qos()
        qos.depth = self.latest_depth
        return qos

    def msg_class(self):
        """The rclpy message class."""
        import importlib

        package, _, name = self.msg_type.split("/")
        return getattr(importlib.import_module(f"{package}.msg"), name)


CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", False, 10)
OBSERVATION = Topic("/ems/observation", "ems_msgs/msg/CommunityObservation", False)
# A simulating community's announcement of an observation's measured inputs (load, solar,
# weather), one step ahead of the observation itself (docs/design.md section 4): a
# CommunityObservation with only step, stamp, building_ids and those fields filled. Not recorded:
# the observation that follows carries the same values.
MEASUREMENT = Topic("/ems/measurement", "ems_msgs/msg/CommunityObservation", False)
# With the announcement, forecast k + 1 can reach the optimiser before it has planned hour k:
# its acting reader keeps two, so that forecast k is not overwritten unread.
FORECAST = Topic("/ems/forecast", "ems_msgs/msg/ScenarioForecast", True, latest_depth=2)
PLAN = Topic("/ems/plan", "ems_msgs/msg/BatteryPlan", True)
METRICS = Topic("/ems/metrics", "ems_msgs/msg/MetricsReport", False)
GATEWAY_EVENT = Topic("/ems/gateway/event", "ems_msgs/msg/GatewayEvent", False)

# CommunityObservation's measured per-building fields of hour k-1 and state at k, [B] each: what
# the community and the gateway both fill from their own sources.
MEASURED_FIELDS = (
    "non_shiftable_load_kwh",
    "solar_generation_kwh",
    "battery_energy_kwh",
    "net_consumption_kwh",
    "soc_kwh",
    "capacity_kwh",
    "nominal_power_kw",
)

# Significant bits kept of each scenario value (of float64's 53). 13 leave a relative error of at
# most 2**-13 (1.2e-4), three orders of magnitude below a forecast's own error.
SCENARIO_BITS = 13


def fan_precision(values, bits: int = SCENARIO_BITS) -> np.ndarray:
    """``values`` (finite) rounded to ``bits`` significant bits, half away from zero: the form in
    which a scenario fan travels. The result is float64 with its low 53 - bits bits zero (for a
    subnormal value, below 2.3e-308, that is within 2**(-1021 - bits) absolute, not relative).
    """
    if not 1 <= bits <= 53:
        raise ValueError(f"bits: expected 1..53, got {bits}")
    a = np.ascontiguousarray(values, dtype=np.float64)
    if bits == 53:
        return a.copy()
    drop = np.uint64(53 - bits)
    # Adding half a unit of the last kept place to the magnitude's bit pattern rounds it; a carry
    # out of the mantissa moves into the exponent, as it should.
    u = (a.view(np.uint64) + (np.uint64(1) << (drop - np.uint64(1)))) >> drop << drop
    return u.view(np.float64)


def float64_field(values) -> array.array:
    """``values`` as a ``float64[]`` message field takes them: an ``array.array('d')`` filled by
    one copy of the bytes. A list would make the generated setter check every element in Python,
    which for a fan of 1,000 buildings costs more than serialising it.
    """
    field = array.array("d")
    field.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return field


TOPICS = {
    t.name: t for t in (CLOCK, OBSERVATION, MEASUREMENT, FORECAST, PLAN, METRICS, GATEWAY_EVENT)
}
SIM_TOPICS = (CLOCK.name, OBSERVATION.name, FORECAST.name, PLAN.name, METRICS.name)


def topic(name: str) -> Topic:
    """The topic of a bag name, or ValueError naming the known ones."""
    try:
        return TOPICS[name]
    except KeyError:
        raise ValueError(f"topic: unknown {name!r}; known: {', '.join(TOPICS)}") from None


def publisher(node, name: str, **kwargs):
    """A publisher of the topic ``name`` on ``node``, under its relative name and QoS."""
    t = topic(name)
    return node.create_publisher(t.msg_class(), t.relative, t.qos(), **kwargs)


def subscription(node, name: str, callback, raw: bool = False, latest: bool = False, **kwargs):
    """A subscription to the topic ``name`` on ``node``, under its relative name and QoS;
    ``latest``: the newest value only (a latched topic's acting reader).
    """
    t = topic(name)
    qos = t.latest_qos() if latest else t.qos()
    return node.create_subscription(t.msg_class(), t.relative, callback, qos, raw=raw, **kwargs)
