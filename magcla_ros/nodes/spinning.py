"""How the graph's nodes start and spin: one graph per domain, the events executor, signals.

At start-up the simulator and each agent look for a node that already plays their part on
their ROS domain (:func:`refuse_if_taken`): two simulators, or two agents for one finger, would
mix two graphs' steps. Then they spin rclpy's C++ events executor until SIGINT/SIGTERM.
"""
from __future__ import annotations

import atexit
import os
import signal
import sys
import time
import traceback
from typing import Callable, Iterable, NoReturn, Sequence

import rclpy
from rclpy.context import Context
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node

from magcla_ros.launcher import environment_domain_id, local_participant_count

SHUTDOWN_POLL_S = 0.1
"""How often the loop looks whether the context was shut down (by a signal)."""
DISCOVERY_WAIT_S = 4.0
"""How long at most a starting node looks for others on its domain (``discovery_wait``).

Fast DDS does not always answer a new participant at once: then it is found at the others'
next periodic announcement, every 3 s (measured here: 0.1 to 3.5 s). A killed process is no
obstacle: a new participant only ever discovers live ones. With discovery on localhost the
look ends sooner, once every participant of the domain has been seen (:func:`seen_whole`).
"""
DISCOVERY_POLL_S = 0.1
DISCOVERY_SETTLE_S = 0.5
"""How long what discovery found must stay as it is once every participant has been seen."""
PARTICIPANT_TOPIC = '/parameter_events'
"""A topic every rclpy node publishes: its writers name the participants (GUID prefixes)."""
GUID_PREFIX_BYTES = 12
UNKNOWN_NAME = '_NODE_NAME_UNKNOWN_'
"""What rmw reports for an endpoint whose node's name has not been discovered yet."""
UNKNOWN_LABEL = 'a node of unknown name'
GRAPH_NODE_NAMES = ('sim_node', 'fault_node', 'recorder_node', 'camera_node', 'agent_node')
"""Node names of a graph (the launchers name the agents ``agent_<finger>``)."""


class DomainTaken(RuntimeError):
    """Another node already plays this node's part on its ROS domain."""


def qualified_name(name: str, namespace: str) -> str:
    """``/namespace/name`` of a node (``UNKNOWN_LABEL`` while rmw does not know it)."""
    if name == UNKNOWN_NAME:
        return UNKNOWN_LABEL
    return f'{namespace.rstrip("/")}/{name}'


def endpoints_of_every_node_seen(node: Node) -> bool:
    """Tell whether discovery has found the readers and writers of every node it knows of.

    Nodes come with ROS's own discovery topic, their endpoints with DDS' endpoint discovery,
    up to seconds later on a loaded machine, and a process's writers and its readers in two
    separate exchanges. Every
    rclpy node has a writer (``/parameter_events``) and readers (its parameter services'
    requests), so a node with a publisher and a service seen has been seen whole, or nearly.
    """
    own = (node.get_name(), node.get_namespace())
    return all(node.get_publisher_names_and_types_by_node(name, namespace)
               and node.get_service_names_and_types_by_node(name, namespace)
               for name, namespace in node.get_node_names_and_namespaces()
               if (name, namespace) != own)


def every_local_participant_seen(node: Node) -> bool:
    """Tell whether ``node`` has discovered every DDS participant of its domain on this machine.

    Only where discovery stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``,
    no static peers): there, each participant binds a port of the domain
    (:func:`~magcla_ros.launcher.local_participant_count`), and each writer of
    :data:`PARTICIPANT_TOPIC` names its participant in its GUID's prefix. Elsewhere (a subnet,
    where another machine's participants cannot be counted) it is never told: False.
    """
    if (os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST'
            or os.environ.get('ROS_STATIC_PEERS', '').strip()):
        return False
    seen = {bytes(info.endpoint_gid[:GUID_PREFIX_BYTES])
            for info in node.get_publishers_info_by_topic(PARTICIPANT_TOPIC)}
    # Equal, not at least: a killed participant lingers in the graph until its lease ends.
    return len(seen) == local_participant_count(node.context.get_domain_id())


def seen_whole(node: Node) -> bool:
    """Tell whether every participant of the domain here, and every node's endpoints, are seen."""
    return every_local_participant_seen(node) and endpoints_of_every_node_seen(node)


def wait_for_discovery(found: Callable[[], list[str]], started: float, wait: float,
                       complete: Callable[[], bool] = lambda: False) -> list[str]:
    """Poll ``found`` until it names something or ``wait`` s have passed since ``started``.

    Something found before its node's name is known is waited for (within ``wait``) until
    it has one. The wait ends sooner, with what ``found`` says then, once ``complete()`` (all
    there is has been discovered: :func:`seen_whole`) has held for ``DISCOVERY_SETTLE_S``.
    """
    complete_since = None
    while True:
        holders = found()
        now = time.monotonic()
        if now >= started + wait or (
                holders and not any(UNKNOWN_LABEL in h for h in holders)):
            return holders
        if not complete():
            complete_since = None
        elif complete_since is None:
            complete_since = now
        elif now - complete_since >= DISCOVERY_SETTLE_S:
            return found()
        time.sleep(DISCOVERY_POLL_S)


def refuse_if_taken(node: Node, part: str, topic: str, started: float, wait: float,
                    unique_name: bool = False) -> None:
    """Raise DomainTaken if another node publishes ``topic`` (or, ``unique_name``, has ours).

    Call before creating the node's own publishers; ``started`` is when the node (and with it
    the discovery) was created, so the wait overlaps whatever the node loaded meanwhile. A
    ``wait`` of 0 skips the check. ``part`` says what the node is, for the message.
    """
    if wait <= 0:
        return
    own = (node.get_name(), node.get_namespace())

    def holders() -> list[str]:
        found = sorted({f'{qualified_name(i.node_name, i.node_namespace)} publishes {topic}'
                        for i in node.get_publishers_info_by_topic(topic)})
        if unique_name and node.get_node_names_and_namespaces().count(own) > 1:
            found.append(f'another node is named {node.get_fully_qualified_name()}')
        return found

    taken = wait_for_discovery(holders, started, wait, lambda: seen_whole(node))
    if taken:
        raise DomainTaken(
            f'{part} is already running on ROS_DOMAIN_ID={node.context.get_domain_id()} '
            f'({"; ".join(taken)}): one graph per domain. Stop it, or start this one with '
            'another ROS_DOMAIN_ID')


def graph_nodes(node: Node, topics_published: Iterable[str] = ()) -> list[str]:
    """Names of the graph nodes on ``node``'s domain: by name, or publishing one of the topics.

    ``node`` itself is left out.
    """
    own = node.get_fully_qualified_name()
    found = {qualified_name(name, namespace)
             for name, namespace in node.get_node_names_and_namespaces()
             if name in GRAPH_NODE_NAMES or name.startswith('agent_')}
    for topic in topics_published:
        found.update(qualified_name(i.node_name, i.node_namespace)
                     for i in node.get_publishers_info_by_topic(topic))
    found.discard(own)
    return sorted(found)


def graph_nodes_on_domain(domain_id: int, wait: float = DISCOVERY_WAIT_S) -> list[str]:
    """Look at ``domain_id`` for up to ``wait`` s (less once found): its graph nodes' names.

    For a supervisor (``magcla launch``) before it starts anything; a short-lived node of
    its own, in its own context. Once one is found, the others get ``DISCOVERY_SETTLE_S``
    to show up too (they usually come together), for a complete message. The look ends
    sooner when every participant of the domain here has been seen (:func:`seen_whole`).
    """
    from magcla_ros.nodes import topics

    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        node = rclpy.create_node('magcla_domain_check', context=context)
        started = time.monotonic()

        def found() -> list[str]:
            return graph_nodes(node, (topics.OBSERVATION,))

        if not wait_for_discovery(found, started, wait, lambda: seen_whole(node)):
            return []
        time.sleep(DISCOVERY_SETTLE_S)
        return found()
    finally:
        rclpy.try_shutdown(context=context)


def init_rclpy(args: Sequence[str] | None, name: str) -> None:
    """``rclpy.init``, with SIGINT stopping the node only through rclpy, as SIGTERM does.

    A ``$ROS_DOMAIN_ID`` that is no domain id ends the process first, exit code 2, with one
    line naming the node (``name``) and the variable: rcl's RCLError traceback otherwise.

    rclpy's SIGINT handler shuts the context down, which ends the spin loop, and then calls
    the handler it replaced. Python's default handler raises KeyboardInterrupt in the main
    thread wherever it is, also while the events executor is being built or shut down:
    there, an agent started alone (``ros2 run``) and stopped with SIGINT aborted (SIGABRT,
    "Destroying callback manager with callbacks remaining") or exited 130 (2026-12-23:
    1 in about 100 single SIGINTs, 1 in 8 bursts of 30; once in CI). With SIGINT ignored in
    Python before rclpy installs its handler, that handler chains to nothing, as it always
    did in the launcher's children. A SIGINT during ``rclpy.init`` itself (18-37 ms here) is
    lost.
    """
    try:
        environment_domain_id()
    except ValueError as error:
        print(f'{name}: {error}', file=sys.stderr)
        exit_now(2)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    rclpy.init(args=args)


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
            spin_slice(executor, node, SHUTDOWN_POLL_S)
    finally:
        executor.shutdown()


def spin_slice(executor: Executor, node: Node, timeout_sec: float) -> None:
    """Spin ``executor`` once for up to ``timeout_sec``; a stop signal mid-slice is no error.

    When SIGINT/SIGTERM shuts the context down during the slice, rclpy may raise from inside
    it: a callback's publish fails ("publisher's context is invalid"), or the events executor
    raises a pybind11 RuntimeError ("Unable to convert call argument '0' to Python object").
    Either is the stop, not an error; the same exception while the context is still up is.
    """
    try:
        executor.spin_once(timeout_sec=timeout_sec)
    except Exception:  # noqa: B902 - rclpy raises RCLError and RuntimeError, among others
        if node.context.ok():
            raise


def run_node(name: str, make_node: Callable[[], Node],
             setup_errors: tuple[type[Exception], ...] = (ValueError,),
             args: Sequence[str] | None = None) -> int:
    """Run a node's whole life: init, build, spin until SIGINT/SIGTERM, shut down.

    Returns the process exit code: 0 after a normal stop, 2 when building the node raised one
    of ``setup_errors`` (a bad parameter or model), a parameter of the wrong type
    (``-p faults:=3``) or DomainTaken, printed as one line without a traceback. A stop signal
    while the node is being built is a normal stop too: rclpy's handler shuts the context
    down, and the next ``create_publisher`` raises RCLError ("context is invalid"), which
    once gave a traceback and exit 1 when ``magcla launch`` was stopped during start-up.
    """
    setup_errors = (*setup_errors, ParameterException, DomainTaken)
    init_rclpy(args, name)
    node = None
    try:
        node = make_node()
        spin_until_shutdown(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except setup_errors as error:
        if not rclpy.ok():  # the error is the stop's, not the parameter's or the model's
            return 0
        print(f'{name}: {error}', file=sys.stderr)
        return 2
    except Exception:  # noqa: B902 - whatever rclpy raised once its context was gone
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def exit_after(run: Callable[[], int]) -> NoReturn:
    """Run ``run`` (a node's life), then end the process with its exit code (exit_now).

    An exception that escaped it is printed, exit code 1 (130 for KeyboardInterrupt): the
    process ends at once however the node ended.
    """
    try:
        code = run()
    except KeyboardInterrupt:
        code = 130
    except BaseException:  # noqa: B902 - say what happened, then end the process anyway
        traceback.print_exc()
        code = 1
    exit_now(code)


def exit_now(code: int) -> NoReturn:
    """End the process with ``code`` at once, without the interpreter's teardown.

    For a node whose work is done (rclpy shut down, output flushed here, atexit functions
    run): what is left is freeing its modules, which for an agent (torch) took 1.5 to 2 s of
    CPU; six agents stopping together on a loaded machine then missed the launcher's
    ``stop_timeout``.
    """
    # A late stop signal (the supervisor's, after a Ctrl-C) must not turn this into a death.
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, signal.SIG_IGN)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: nothing more to say
            pass
    os._exit(code)
