"""What the clock owners (the community node, the bag player) share: a condition to wait on for
the graph's answers, subscriber counts from matched events, and a stop request from SIGTERM/SIGINT
(``ems_core.node.run_clock_owner`` runs them); and, with the gateway, the wait for the last
metrics report before a bag closes (``MetricsDrain``).
"""

from __future__ import annotations

import threading
import time

from ems_core.contract import publisher, topic


class LockStep:
    """Mixin for a clock-owning node: waiting on the graph, subscriber counts, stop requests."""

    def init_lockstep(self) -> None:
        """Set up the condition, the matched counts and the stop flag (call in __init__)."""
        self.cv = threading.Condition()
        self.stop_requested = False
        self.matched: dict[str, int] = {}

    def counted_publisher(self, name: str):
        """A publisher of topic ``name`` whose matched subscribers are counted (matched events)."""
        from rclpy.event_handler import PublisherEventCallbacks

        def on_matched(status) -> None:
            with self.cv:
                self.matched[name] = status.current_count
                self.cv.notify_all()

        return publisher(self, name, event_callbacks=PublisherEventCallbacks(matched=on_matched))

    def counted_subscription(self, name: str, callback):
        """A raw subscription to topic ``name`` whose matched publishers are counted."""
        from rclpy.event_handler import SubscriptionEventCallbacks

        from ems_core.contract import subscription

        def on_matched(status) -> None:
            with self.cv:
                self.matched["<" + name] = status.current_count
                self.cv.notify_all()

        callbacks = SubscriptionEventCallbacks(matched=on_matched)
        return subscription(self, name, callback, raw=True, event_callbacks=callbacks)

    def wait_for_publishers(self, names, timeout_s: float) -> list[str]:
        """Wait until each counted subscription in ``names`` matched every publisher the graph
        knows of on its topic (or the timeout): a recorder that starts before then loses the
        first messages. The topics still short.
        """

        def short():  # the graph's count under the relative name: the node's namespace's topic
            return [
                n
                for n in names
                if self.matched.get("<" + n, 0) < self.count_publishers(topic(n).relative)
            ]

        self.wait_for(lambda: not short(), timeout_s)
        return short()

    def wait_for_subscribers(self, name: str, want: int, timeout_s: float) -> int:
        """Wait until ``want`` subscribers of ``name`` matched (or the timeout); the count."""
        self.wait_for(lambda: self.matched.get(name, 0) >= want, timeout_s)
        return self.matched.get(name, 0)

    def request_stop(self, *_) -> None:
        """Ask the loop to stop and wake any wait (a signal handler)."""
        self.stop_requested = True
        with self.cv:
            self.cv.notify_all()

    def wait_for(self, predicate, timeout_s: float) -> bool:
        """Wait (wall time) until predicate() holds, a stop is requested or the timeout passes."""
        return wait_on(self.cv, predicate, timeout_s, lambda: self.stop_requested)


def wait_on(cv: threading.Condition, predicate, timeout_s: float, stopped=lambda: False) -> bool:
    """Wait on ``cv`` (wall time) until predicate() holds, stopped() does or the timeout passes;
    whether predicate() holds.
    """
    deadline = time.monotonic() + timeout_s
    with cv:
        while not predicate() and not stopped():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            cv.wait(min(left, 0.5))
        return predicate()


class MetricsDrain:
    """The step of the last metrics report heard, so that a bag closes with the report on its
    last observation (the metrics node answers after the observation is recorded).
    """

    def __init__(self, cv: threading.Condition | None = None):
        self.cv = cv or threading.Condition()
        self.step = -1

    def heard(self, raw: bytes) -> None:
        """Note a serialised MetricsReport's step."""
        from rclpy.serialization import deserialize_message

        from ems_msgs.msg import MetricsReport

        with self.cv:
            self.step = int(deserialize_message(raw, MetricsReport).step)
            self.cv.notify_all()

    def wait(self, step: int, timeout_s: float, stopped=lambda: False) -> bool:
        """Wait until the report on observation ``step`` (or a later one) was heard."""
        return wait_on(self.cv, lambda: self.step >= step, timeout_s, stopped)


def pace(hour_started: float, rate: float) -> None:
    """Hold an hour until 1/rate s of wall time have passed since it started.

    Rate 0: no pacing.
    """
    if rate > 0:
        time.sleep(max(0.0, 1.0 / rate - (time.monotonic() - hour_started)))
