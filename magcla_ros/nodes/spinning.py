"""How the graph's nodes spin: rclpy's C++ events executor, stopped by SIGINT/SIGTERM."""
from __future__ import annotations

import sys
from typing import Callable, Sequence

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException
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


def run_node(name: str, make_node: Callable[[], Node],
             setup_errors: tuple[type[Exception], ...] = (ValueError,),
             args: Sequence[str] | None = None) -> int:
    """Run a node's whole life: init, build, spin until SIGINT/SIGTERM, shut down.

    Returns the process exit code: 0 after a normal stop, 2 when building the node raised one
    of ``setup_errors`` (a bad parameter or model) or a parameter of the wrong type
    (``-p faults:=3``), printed as one line without a traceback.
    """
    setup_errors = (*setup_errors, ParameterException)
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        spin_until_shutdown(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except setup_errors as error:
        print(f'{name}: {error}', file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
