"""What the clock owners (the community node, the bag player) share: a condition to wait on for
the graph's answers, a stop request from SIGTERM/SIGINT, and a main() that spins the executor in
a thread while the node's own loop runs the hours."""
from __future__ import annotations

import signal
import threading
import time

import rclpy
from rclpy.executors import SingleThreadedExecutor


class LockStep:
    def init_lockstep(self) -> None:
        self.cv = threading.Condition()
        self.stop_requested = False

    def request_stop(self, *_) -> None:
        self.stop_requested = True
        with self.cv:
            self.cv.notify_all()

    def wait_for(self, predicate, timeout_s: float) -> bool:
        """Wait (wall time) until predicate() holds, a stop is requested or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        with self.cv:
            while not predicate() and not self.stop_requested:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cv.wait(min(left, 0.5))
            return predicate()


def pace(hour_started: float, rate: float) -> None:
    """Hold an hour until 1/rate s of wall time have passed since it started (rate 0: no pacing)."""
    if rate > 0:
        time.sleep(max(0.0, 1.0 / rate - (time.monotonic() - hour_started)))


def run_clock_owner(node_class, args=None) -> None:
    """init, spin callbacks in a thread, run the node's hours, finish (close its bag), shut down."""
    rclpy.init(args=args)
    node = node_class()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinning = threading.Event()
    spinning.set()

    def spin():
        while spinning.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    signal.signal(signal.SIGTERM, node.request_stop)
    signal.signal(signal.SIGINT, node.request_stop)
    try:
        node.run()
    finally:
        spinning.clear()
        spinner.join()
        node.finish()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
