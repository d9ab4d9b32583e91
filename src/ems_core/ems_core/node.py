"""How every EMS node process runs: one ``spin`` for callback nodes, one ``run_clock_owner`` for
nodes with a loop of their own (the community, the bag player, the gateway).

Both leave SIGINT/SIGTERM to us (``rclpy.init`` installs no handlers), so a stop always runs the
node's own shutdown path — closing its bag, leaving batteries safe — instead of an exception
raised wherever the interpreter happens to be.
"""

from __future__ import annotations

import signal
import threading


def _init(args):
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)


def spin(node_class, args=None) -> int:
    """init, build the node, spin until SIGINT/SIGTERM, destroy, shut down; the exit code.

    A node may define ``on_spin_start() -> bool`` (e.g. a lifecycle node's autostart; False ends
    the process with 1), ``finished`` (a threading.Event that ends the spin), ``failed`` (exit 1)
    and ``on_spin_stop()`` (leave devices safe before the node is destroyed).
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    _init(args)
    node = node_class()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    finished = getattr(node, "finished", threading.Event())
    started = False
    try:
        started = getattr(node, "on_spin_start", lambda: True)()
        while started and not stop.is_set() and not finished.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        getattr(node, "on_spin_stop", lambda: None)()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0 if started and not getattr(node, "failed", False) else 1


def run_clock_owner(node_class, args=None) -> None:
    """init, spin callbacks in a thread, run the node's own loop (``node.run()``), then
    ``node.finish()`` (close its bag), shut down. SIGTERM/SIGINT call ``node.request_stop``.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    _init(args)
    node = node_class()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinning = threading.Event()
    spinning.set()

    def spin_callbacks():
        while spinning.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin_callbacks, daemon=True)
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


def join_when_matched(node, latched: str, on_message, join, latest: bool = False) -> None:
    """Subscribe to the latched topic ``latched``; call ``join()`` once, when its first publisher
    matches (a matched event, not a polling loop): a node that must not miss any of a peer's
    messages enters the lock-step only when that peer is in view.
    """
    from rclpy.event_handler import SubscriptionEventCallbacks

    from .contract import subscription

    joined = threading.Event()

    def matched(status) -> None:
        if status.current_count >= 1 and not joined.is_set():
            joined.set()
            join()

    subscription(
        node,
        latched,
        on_message,
        latest=latest,
        event_callbacks=SubscriptionEventCallbacks(matched=matched),
    )
