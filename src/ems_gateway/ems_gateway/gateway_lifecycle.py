"""gateway_lifecycle: drive the gateway node's lifecycle from a shell or a systemd unit.

A pip install of ROS 2 has no ``ros2 lifecycle``; this calls the node's standard lifecycle
services, ``<node>/get_state`` and ``<node>/change_state`` (lifecycle_msgs), so it drives any
lifecycle node. Each word is done in order:

    gateway_lifecycle get                      # print the state
    gateway_lifecycle configure activate       # transitions, each must succeed
    gateway_lifecycle active                   # a state: whatever transitions lead there
    gateway_lifecycle unconfigured active      # re-read the site file (deactivate, cleanup, ...)

It waits up to ``--timeout`` seconds for the node's services (the node may still be starting).
Exit status: 0 done; 1 a transition failed (the node's log says why); 2 the node did not answer.
"""

from __future__ import annotations

import argparse
import enum
import os
import sys

from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState


class Step(enum.Enum):
    """A word of the command line: a transition (the value is its label) or ``get``."""

    GET = "get"
    CONFIGURE = "configure"
    ACTIVATE = "activate"
    DEACTIVATE = "deactivate"
    CLEANUP = "cleanup"
    SHUTDOWN = "shutdown"


class Outcome(enum.IntEnum):
    """The exit status."""

    DONE = 0
    FAILED = 1
    NO_ANSWER = 2


# The primary states in order, and the transition from each to the next one up or down.
LADDER = (
    State.PRIMARY_STATE_UNCONFIGURED,
    State.PRIMARY_STATE_INACTIVE,
    State.PRIMARY_STATE_ACTIVE,
)
UP = {
    State.PRIMARY_STATE_UNCONFIGURED: Step.CONFIGURE,
    State.PRIMARY_STATE_INACTIVE: Step.ACTIVATE,
}
DOWN = {State.PRIMARY_STATE_ACTIVE: Step.DEACTIVATE, State.PRIMARY_STATE_INACTIVE: Step.CLEANUP}
TARGETS = {
    "unconfigured": State.PRIMARY_STATE_UNCONFIGURED,
    "inactive": State.PRIMARY_STATE_INACTIVE,
    "active": State.PRIMARY_STATE_ACTIVE,
}


def path(current: int, target: int) -> list[Step]:
    """The transitions from primary state ``current`` to ``target`` (ValueError if none)."""
    if current not in LADDER or target not in LADDER:
        raise ValueError(f"no path from state {current} to {target}")
    steps, state = [], current
    while state != target:
        up = LADDER.index(target) > LADDER.index(state)
        steps.append(UP[state] if up else DOWN[state])
        state = LADDER[LADDER.index(state) + (1 if up else -1)]
    return steps


def parse_word(word: str) -> Step | int:
    """A transition or ``get`` (Step), or a target state (its id)."""
    if word in TARGETS:
        return TARGETS[word]
    try:
        return Step(word)
    except ValueError:
        choices = ", ".join([s.value for s in Step] + list(TARGETS))
        raise argparse.ArgumentTypeError(f"{word!r}: expected one of {choices}") from None


class LifecycleClient:
    """The two services of one lifecycle node, called synchronously with a timeout."""

    def __init__(self, node_name: str, timeout_s: float):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, args=[])
        self.node = rclpy.create_node(f"gateway_lifecycle_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.timeout_s = timeout_s
        self.target = node_name
        self.get_client = self.node.create_client(GetState, f"{node_name}/get_state")
        self.change_client = self.node.create_client(ChangeState, f"{node_name}/change_state")

    def close(self) -> None:
        """Shut the client's executor, node and context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

    def _call(self, client, request):
        if not client.wait_for_service(timeout_sec=self.timeout_s):
            return None
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=self.timeout_s)
        return future.result() if future.done() else None

    def state(self) -> State | None:
        """The node's current lifecycle state; None when it did not answer."""
        response = self._call(self.get_client, GetState.Request())
        return None if response is None else response.current_state

    def change(self, step: Step) -> bool | None:
        """Whether the transition succeeded; None when the node did not answer."""
        response = self._call(
            self.change_client, ChangeState.Request(transition=Transition(label=step.value))
        )
        return None if response is None else response.success


def run(client: LifecycleClient, words: list[Step | int], out=sys.stdout) -> Outcome:
    """Carry out each word in order, reporting to ``out``; stop at the first that fails."""
    for word in words:
        state = client.state()
        if state is None:
            print(f"{client.target}: no answer within {client.timeout_s:g} s", file=out)
            return Outcome.NO_ANSWER
        if word is Step.GET:
            print(f"{client.target}: {state.label}", file=out)
            continue
        try:
            steps = [word] if isinstance(word, Step) else path(state.id, word)
        except ValueError:
            print(f"{client.target}: {state.label}: cannot leave this state", file=out)
            return Outcome.FAILED
        for step in steps:
            done = client.change(step)
            if done is None:
                print(
                    f"{client.target}: {step.value}: no answer within {client.timeout_s:g} s",
                    file=out,
                )
                return Outcome.NO_ANSWER
            after = client.state()
            label = after.label if after is not None else "?"
            if not done:
                print(f"{client.target}: {step.value} failed, now {label}", file=out)
                return Outcome.FAILED
            print(f"{client.target}: {step.value}: {label}", file=out)
    return Outcome.DONE


def main(argv=None) -> int:
    """Command line entry point; returns the exit status."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n", 2)[2],
    )
    p.add_argument(
        "words",
        nargs="+",
        type=parse_word,
        metavar="WORD",
        help="get | configure | activate | deactivate | cleanup | shutdown | "
        "unconfigured | inactive | active",
    )
    p.add_argument("--node", default="/gateway", help="the lifecycle node (default /gateway)")
    p.add_argument(
        "--timeout", type=float, default=30.0, help="seconds to wait for each answer (default 30)"
    )
    args = p.parse_args(argv)
    client = LifecycleClient(args.node, args.timeout)
    try:
        return int(run(client, args.words))
    finally:
        client.close()


if __name__ == "__main__":
    sys.exit(main())
