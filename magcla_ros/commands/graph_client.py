"""What the commands that talk to a running graph share (topic, service, node, param, bag).

Each of ``topic``, ``service``, ``node``, ``param`` and ``bag record|replay`` takes
``--domain-id`` (default ``$ROS_DOMAIN_ID``, else 0), joins that domain as a node of its own in
an rclpy context of its own, keeps discovery on localhost unless
``ROS_AUTOMATIC_DISCOVERY_RANGE`` says otherwise, and says why it stopped in one line,
``magcla topic echo: why``: exit code 2 for bad input, 1 for nothing to talk to.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import sys
import time
from typing import Any, Callable, Iterator, TypeVar

from magcla_ros.launcher import domain_id_argument, environment_domain_id, \
    keep_discovery_local

DISCOVERY_S = 2.0
"""How long ``list`` (and a topic's type lookup) waits for the graph to be discovered."""

DISCOVERY_TIMEOUT_S = 10.0
"""How long discovery may go on while what it finds still changes (:func:`discovered`)."""
SETTLED_S = 2.0
"""What discovery finds is taken as complete when it has not changed for this long.

Unless every participant has been seen (discovery on localhost,
``spinning.every_local_participant_seen``): then ``DISCOVERY_SETTLE_S`` does.
"""

Run = Callable[[argparse.Namespace], int]
Snapshot = TypeVar('Snapshot')


class CommandFailed(Exception):
    """Why a command cannot go on, and its exit code (2: bad input, 1: nothing answered)."""

    def __init__(self, message: object, code: int = 2) -> None:
        super().__init__(str(message))
        self.code = code


def reports_failure(command: str) -> Callable[[Run], Run]:
    """Turn a :class:`CommandFailed` out of ``run`` into ``magcla <command>: why`` and its code."""
    def decorate(run: Run) -> Run:
        @functools.wraps(run)
        def run_reporting(args: argparse.Namespace) -> int:
            try:
                return run(args)
            except CommandFailed as failure:
                print(f'magcla {command}: {failure}', file=sys.stderr)
                return failure.code
        return run_reporting
    return decorate


def add_domain_argument(parser: argparse.ArgumentParser) -> None:
    """``--domain-id``, as every graph command takes it."""
    parser.add_argument('--domain-id', type=domain_id_argument,
                        help='ROS_DOMAIN_ID of the graph (default: $ROS_DOMAIN_ID or 0)')


def graph_domain(args: argparse.Namespace) -> int:
    """Return ``--domain-id``, else ``$ROS_DOMAIN_ID``, else 0.

    A ``$ROS_DOMAIN_ID`` that is not an id is a :class:`CommandFailed` naming the variable.
    """
    if args.domain_id is not None:
        return args.domain_id
    try:
        return environment_domain_id() or 0
    except ValueError as error:
        raise CommandFailed(error) from None


def positive_float(text: str) -> float:
    """Read a finite number above 0 (an argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a number, got {text!r}') from None
    if not 0 < value < float('inf'):
        raise argparse.ArgumentTypeError(f'must be above 0, got {text}')
    return value


def add_discovery_arguments(parser: argparse.ArgumentParser) -> None:
    """``--wait S`` and ``--timeout S`` of discovery (:func:`discovered`) and ``--domain-id``."""
    parser.add_argument('--wait', type=positive_float, default=DISCOVERY_S,
                        help=f'seconds of discovery at least (default: {DISCOVERY_S:g})')
    parser.add_argument('--timeout', type=positive_float, default=DISCOVERY_TIMEOUT_S,
                        help='seconds of discovery at most, while what it finds still changes '
                             f'(default: {DISCOVERY_TIMEOUT_S:g})')
    add_domain_argument(parser)


def add_list_parser(actions: Any, what: str, run: Run, show_types: bool = True) -> None:
    """Register ``list [-t] [--wait S] [--domain-id N]`` for ``what`` (topics, services, nodes)."""
    listing = actions.add_parser('list', help=f'the {what} on the domain')
    if show_types:
        listing.add_argument('-t', '--show-types', action='store_true', help='with their types')
    add_discovery_arguments(listing)
    listing.set_defaults(run=run)


@contextlib.contextmanager
def command_node(name: str, domain: int) -> Iterator[tuple[Any, Any]]:
    """Yield an rclpy node and executor on ``domain``, in a context of their own."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    keep_discovery_local()
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        # No /rosout writer of its own. Its parameter services stay: without them this rmw
        # showed it no other node's services (`service list` leaves its own out instead).
        node = rclpy.create_node(name, context=context, enable_rosout=False)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            yield node, executor
        finally:
            executor.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def spin_until(executor: Any, done: Callable[[], bool], timeout: float | None) -> bool:
    """Spin until ``done()`` or ``timeout`` seconds (None: forever); whether it is done."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while not done():
        if deadline is not None and time.monotonic() >= deadline:
            return False
        executor.spin_once(timeout_sec=0.05)
    return True


def discovered(args: argparse.Namespace, command: str, look: Callable[[Any], Snapshot],
               known: Callable[[Snapshot], bool] = lambda _: True) -> Snapshot:
    """Return ``look(node)`` once discovery on the graph's domain has settled.

    That is after ``--wait`` seconds at least, once every node's endpoints have been seen
    (``spinning.endpoints_of_every_node_seen``), ``look``'s answer has not changed for
    :data:`SETTLED_S` (``DISCOVERY_SETTLE_S`` once every participant here has been seen:
    ``spinning.every_local_participant_seen``) and ``known(answer)`` holds (the topic or node
    asked about is there); or after ``--timeout`` seconds. On this machine, with a graph
    running, a fixed 2 s found as few as 2 of the 6 agents' subscriptions of
    ``/agents/observation`` (docs/graph.md).
    ``look`` is called often and must not raise; ``command`` names this command's node
    (``magcla_node_info``).
    """
    domain = graph_domain(args)
    with command_node(f'magcla_{command}', domain) as (node, executor):
        from magcla_ros.nodes.spinning import (
            DISCOVERY_SETTLE_S, endpoints_of_every_node_seen, every_local_participant_seen)

        def settled(unchanged: float) -> bool:
            return unchanged >= SETTLED_S or (
                unchanged >= DISCOVERY_SETTLE_S and every_local_participant_seen(node))

        started = changed = time.monotonic()
        answer = look(node)
        deadline = started + max(args.wait, args.timeout)
        while True:
            now = time.monotonic()
            # known() last: when it is asked, only what it waits for holds the answer back.
            if now >= deadline or (now - started >= args.wait and settled(now - changed)
                                   and endpoints_of_every_node_seen(node) and known(answer)):
                return answer
            executor.spin_once(timeout_sec=0.05)
            latest = look(node)
            if latest != answer:
                answer, changed = latest, time.monotonic()


def types_of(names_and_types: list[tuple[str, list[str]]], name: str) -> list[str] | None:
    """Return the types ``name`` has in a names-and-types listing, None while it is not in it."""
    for listed, types in names_and_types:
        if listed == name:
            return list(types)
    return None


def unknown(noun: str, name: str, domain: int) -> CommandFailed:
    """Say that discovery did not find the topic or service ``name`` (code 1, as ros2cli)."""
    return CommandFailed(f'unknown {noun} {name} (ROS_DOMAIN_ID={domain})', 1)


def print_types(args: argparse.Namespace, command: str, noun: str, name: str,
                names_and_types: Callable[[Any], list[tuple[str, list[str]]]]) -> int:
    """Print the types of the topic or service ``name`` (each, where it has several).

    :class:`CommandFailed` (code 1) when discovery did not find it, as ``ros2 topic type``.
    """
    domain = graph_domain(args)
    types = discovered(args, command, lambda node: types_of(names_and_types(node), name),
                       lambda answer: answer is not None)
    if types is None:
        raise unknown(noun, name, domain)
    for type_name in types:
        print(type_name)
    return 0


def names_of_type(args: argparse.Namespace, command: str, kind: str,
                  names_and_types: Callable[[Any], list[tuple[str, list[str]]]]) -> list[str]:
    """Return the names (topics, services) whose types include ``args.type``, sorted."""
    from magcla_ros.bag.msgdefs import full_type_name, MessageDefinitionError

    try:
        wanted = full_type_name(args.type, kind)
    except MessageDefinitionError as error:
        raise CommandFailed(error) from None
    return discovered(args, command, lambda node: sorted(
        name for name, types in names_and_types(node) if wanted in types))


def add_type_and_find_parsers(actions: Any, noun: str, kind: str, example: str,
                              names_and_types: Callable[[Any], list[tuple[str, list[str]]]]
                              ) -> None:
    """Register ``type NAME`` and ``find TYPE`` of ``noun`` (topic, service), as ros2cli has them.

    ``kind`` is the interface kind of its types (``msg``, ``srv``), ``example`` one for the
    help, ``names_and_types(node)`` what the graph offers (``node.get_topic_names_and_types``,
    ``node.get_service_names_and_types``).
    """
    @reports_failure(f'{noun} type')
    def run_type(args: argparse.Namespace) -> int:
        return print_types(args, f'{noun}_type', noun, getattr(args, noun), names_and_types)

    @reports_failure(f'{noun} find')
    def run_find(args: argparse.Namespace) -> int:
        for name in names_of_type(args, f'{noun}_find', kind, names_and_types):
            print(name)
        return 0

    type_ = actions.add_parser('type', help=f"a {noun}'s type")
    type_.add_argument(noun)
    add_discovery_arguments(type_)
    type_.set_defaults(run=run_type)
    find = actions.add_parser('find', help=f'the {noun}s of a type')
    find.add_argument('type', help=f'e.g. {example}')
    add_discovery_arguments(find)
    find.set_defaults(run=run_find)
