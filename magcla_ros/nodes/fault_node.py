"""fault_node: takes fault requests on ``/fault``, keeps the fault set and publishes it latched.

``ros2 topic pub --once /fault std_msgs/msg/String "{data: thumb}"`` (or ``magcla fault thumb``)
disables the thumb; ``index,middle`` disables two fingers; ``none`` clears. An unknown name, an
empty request (only blanks or commas: ``none`` clears, nothing else does) and one longer than
``MAX_REQUEST_CHARS`` are refused with a warning and change nothing; duplicates collapse
(``thumb,thumb`` is ``thumb``). The ``schedule`` parameter (``'30:thumb;60:none'``)
disables fingers from a given step of every episode.

Design (one direction): this node decides *what* is disabled; ``sim_node`` applies it. The
latched ``/faults/active`` message carries the requested set and the schedule; the simulator
computes ``requested | schedule(step)`` at every step itself, so a scheduled fault lands on
exactly its step (also in lockstep, where timing over the network would race), and forces those
fingers open (``HandPartition.apply_faults``) before MuJoCo sees the command. ``message`` of the
latched status is the set active at the current step, kept current from ``/episode/status``,
for people and late joiners (``ros2 topic echo /faults/active``).

Parameters: ``task`` (for the hand's agent names), ``faults`` (initial set, ``none``),
``schedule`` (``''``).
"""
from __future__ import annotations

from typing import NoReturn

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from std_msgs.msg import String

from magcla_ros.core.env.fault_schedule import (
    format_fault_schedule, format_faults, parse_fault_schedule, scheduled_faults)
from magcla_ros.core.env.hand import HandPartition, partition_from_model
from magcla_ros.core.env.tasks import load_hand_model
from magcla_ros.nodes import conversions, spinning, topics

MAX_REQUEST_CHARS = 256
"""A /fault request longer than this is refused unread (every finger, spelled out, is 36)."""
SHOWN_CHARS = 200
"""How much of a refused request (and of the reason) a warning repeats."""


def parse_request(text: str, partition: HandPartition) -> frozenset[str]:
    """Parse a ``/fault`` request; ``ValueError`` with a short reason if it is refused.

    ``none`` clears; an empty request does not (a publisher's default ``''`` is no request).
    """
    if len(text) > MAX_REQUEST_CHARS:
        raise ValueError(f'{len(text)} characters, more than any fault set '
                         f'(at most {MAX_REQUEST_CHARS})')
    if not any(item.strip() for item in text.split(',')):
        raise ValueError("empty request; name fingers, or send 'none' to clear")
    return partition.parse_faults(text)


def shorten(text: str) -> str:
    """``text`` cut to ``SHOWN_CHARS`` characters: a warning stays one short line."""
    if len(text) <= SHOWN_CHARS:
        return text
    return f'{text[:SHOWN_CHARS]}... ({len(text)} characters)'


class FaultNode(Node):
    """Keeps the requested fault set and the schedule; publishes them latched."""

    def __init__(self) -> None:
        super().__init__('fault_node')
        task = self.declare_parameter('task', 'block').value
        initial = self.declare_parameter('faults', 'none').value
        schedule_text = self.declare_parameter('schedule', '').value
        self.partition = partition_from_model(load_hand_model(task))
        # Bad parameters are a start-up error: better than running a test without its fault.
        self.requested = self.partition.parse_faults(initial)
        self.schedule = parse_fault_schedule(schedule_text, self.partition)
        self.step = 0
        self.state_publisher = self.create_publisher(
            DiagnosticStatus, topics.FAULT_STATE, topics.LATCHED_QOS)
        self.create_subscription(String, topics.FAULT_INPUT, self.on_fault,
                                 topics.FAULT_INPUT_QOS)
        if self.schedule:
            # Only a schedule makes the active set depend on the step; without one, every
            # step's status message would cost this process CPU for nothing (docs/graph.md).
            self.create_subscription(DiagnosticArray, topics.EPISODE_STATUS, self.on_status,
                                     topics.STEP_QOS)
        self.published_active: frozenset[str] | None = None
        self.publish_state(force=True)
        self.get_logger().info(
            f'faults: {format_faults(self.requested, self.partition)}; schedule: '
            f'{format_fault_schedule(self.schedule) or "none"}')

    def active(self) -> frozenset[str]:
        """Return the fault set at the current episode step."""
        return self.requested | scheduled_faults(self.schedule, self.step)

    def publish_state(self, force: bool = False) -> None:
        """Publish the latched state if the active set changed (or ``force``)."""
        active = self.active()
        if not force and active == self.published_active:
            return
        self.published_active = active
        self.state_publisher.publish(conversions.fault_state_message(
            self.requested, self.schedule, active, self.partition))

    def on_fault(self, message: String) -> None:
        """Take a request on ``/fault``: a finger, a comma list or ``none``."""
        try:
            requested = parse_request(message.data, self.partition)
        except ValueError as error:
            self.get_logger().warning(
                f'ignored /fault {shorten(repr(message.data))}: {shorten(str(error))}')
            return
        self.requested = requested
        self.get_logger().info(
            f'fault set now {format_faults(requested, self.partition)}')
        self.publish_state(force=True)

    def on_status(self, message: DiagnosticArray) -> None:
        """Follow the episode step, so the published active set includes the schedule."""
        if not self.schedule:
            return
        try:
            values = conversions.episode_status_values(message)
            step = int(values['step'])
        except (conversions.MessageError, KeyError, TypeError, ValueError, OverflowError,
                RecursionError):
            # OverflowError: a step of 'Infinity'; RecursionError: deeply nested JSON.
            self.get_logger().warning('malformed /episode/status ignored',
                                      throttle_duration_sec=5.0)
            return
        before = self.active()
        self.step = step
        if self.active() != before:
            self.get_logger().info(
                f'schedule: step {step}: '
                f'{format_faults(self.active(), self.partition)} disabled')
        self.publish_state()


def main(args: list[str] | None = None) -> NoReturn:
    """Run the fault node until SIGINT/SIGTERM, then end the process (spinning.exit_after)."""
    spinning.exit_after(lambda: spinning.run_node('fault_node', FaultNode, (ValueError,), args))


if __name__ == '__main__':
    main()
