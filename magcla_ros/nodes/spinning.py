"""How the graph's nodes spin: rclpy's C++ events executor, stopped by SIGINT/SIGTERM."""
from __future__ import annotations

from rclpy.executors import Executor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

SHUTDOWN_POLL_S = 0.1
"""How often the loop looks whether the context was shut down (by a signal)."""


def events_executor(node: Node) -> Executor:
    """Return an events executor with ``node`` added."""
    executor = EventsExecutor(context=node.context)
    executor.add_node(node)
    return executor


def spin_until_shutdown(node: Node) -> None:
    """Spin ``node`` until its context is shut down (rclpy's SIGINT/SIGTERM handler does).

    The events executor's ``spin()`` does not return on SIGINT/SIGTERM, so this spins in
    short slices and looks at the context in between.
    """
    executor = events_executor(node)
    try:
        while node.context.ok():
            executor.spin_once(timeout_sec=SHUTDOWN_POLL_S)
    finally:
        executor.shutdown()
