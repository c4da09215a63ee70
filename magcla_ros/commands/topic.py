"""``magcla topic list|echo|hz|pub``: ``ros2 topic`` for a running graph, without ros2cli.

The same arguments as ros2cli's, so the docs' commands for a Jazzy install work with ``magcla``
in place of ``ros2``::

    magcla topic list -t
    magcla topic echo /faults/active --once
    magcla topic hz /agents/observation
    magcla topic pub --once /fault std_msgs/msg/String "{data: thumb}"

Each takes ``--domain-id`` (default ``$ROS_DOMAIN_ID``, else 0) and keeps discovery on
localhost unless ``ROS_AUTOMATIC_DISCOVERY_RANGE`` says otherwise, as every magcla command
does. The logic is :mod:`magcla_ros.nodes.introspection`.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from typing import Any, Callable, Iterator

from magcla_ros.launcher import domain_id_argument, environment_domain_id

DISCOVERY_S = 2.0
"""How long ``list`` (and a topic's type lookup) waits for the graph to be discovered."""


def add_domain_argument(parser: argparse.ArgumentParser) -> None:
    """``--domain-id``, as the other graph commands take it."""
    parser.add_argument('--domain-id', type=domain_id_argument,
                        help='ROS_DOMAIN_ID of the graph (default: $ROS_DOMAIN_ID or 0)')


def positive_float(text: str) -> float:
    """Read a finite number above 0 (an argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a number, got {text!r}') from None
    if not 0 < value < float('inf'):
        raise argparse.ArgumentTypeError(f'must be above 0, got {text}')
    return value


def positive_int(text: str) -> int:
    """Read an integer of at least 1 (an argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected an integer, got {text!r}') from None
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be at least 1, got {value}')
    return value


def add_list_parser(actions: Any, what: str, run: Callable[[argparse.Namespace], int]) -> None:
    """Register ``list [-t] [--wait S] [--domain-id N]`` for ``what`` (topics, services)."""
    listing = actions.add_parser('list', help=f'the {what} on the domain')
    listing.add_argument('-t', '--show-types', action='store_true', help='with their types')
    listing.add_argument('--wait', type=positive_float, default=DISCOVERY_S,
                         help=f'seconds of discovery before listing (default: {DISCOVERY_S})')
    add_domain_argument(listing)
    listing.set_defaults(run=run)


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla topic`` and its actions."""
    parser = subparsers.add_parser(
        name, help='list, echo, measure or publish topics of a running graph (ros2 topic)',
        description='ros2 topic list|echo|hz|pub for a running graph, with ros2cli\'s '
                    'arguments.')
    actions = parser.add_subparsers(dest='topic_command', metavar='ACTION')
    actions.required = True

    add_list_parser(actions, 'topics', run_list)

    echo = actions.add_parser('echo', help='print the messages of a topic as YAML')
    echo.add_argument('topic')
    echo.add_argument('type', nargs='?',
                      help='message type (default: the one its publishers offer)')
    echo.add_argument('--once', action='store_true', help='print one message and exit')
    echo.add_argument('--count', type=positive_int, help='print this many messages and exit')
    echo.add_argument('--truncate-length', type=int, default=128,
                      help='elements of an array or characters of a string shown (default: '
                           '128; 0 shows all)')
    echo.add_argument('--timeout', type=positive_float,
                      help='give up (exit code 1) when nothing came in this many seconds')
    add_domain_argument(echo)
    echo.set_defaults(run=run_echo)

    hz = actions.add_parser('hz', help='the rate a topic is published at')
    hz.add_argument('topic')
    hz.add_argument('type', nargs='?', help='message type (default: its publishers\')')
    hz.add_argument('--window', '-w', type=int, default=10000,
                    help='messages the statistics cover (default: 10000)')
    hz.add_argument('--duration', type=positive_float,
                    help='stop after this many seconds (default: at Ctrl-C)')
    hz.add_argument('--timeout', type=positive_float,
                    help='give up (exit code 1) when nothing came in this many seconds')
    add_domain_argument(hz)
    hz.set_defaults(run=run_hz)

    pub = actions.add_parser('pub', help='publish a message (YAML values) once or at a rate')
    pub.add_argument('topic')
    pub.add_argument('type', help='message type, e.g. std_msgs/msg/String')
    pub.add_argument('values', nargs='?', default='',
                     help='the fields as YAML, e.g. "{data: thumb}" (default: all defaults)')
    pub.add_argument('--once', '-1', action='store_true',
                     help='publish once (after a subscriber matched) and exit')
    pub.add_argument('--times', '-t', type=positive_int, help='publish this many times and exit')
    pub.add_argument('--rate', '-r', type=positive_float, default=1.0,
                     help='messages per second (default: 1)')
    pub.add_argument('--wait', type=float, default=5.0,
                     help='with --once or --times: seconds to wait for a subscriber (default: '
                          '5; 0 publishes at once)')
    pub.add_argument('--qos-durability', choices=('volatile', 'transient_local'),
                     default='volatile', help='durability (default: volatile)')
    pub.add_argument('--qos-reliability', choices=('reliable', 'best_effort'),
                     default='reliable', help='reliability (default: reliable)')
    add_domain_argument(pub)
    pub.set_defaults(run=run_pub)
    return parser


def graph_domain(args: argparse.Namespace) -> int:
    """Return ``--domain-id``, else ``$ROS_DOMAIN_ID``, else 0 (``ValueError``: bad variable)."""
    if args.domain_id is not None:
        return args.domain_id
    return environment_domain_id() or 0


@contextlib.contextmanager
def command_node(name: str, domain: int) -> Iterator[tuple[Any, Any]]:
    """Yield an rclpy node and executor on ``domain``, in a context of their own."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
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


def _fail(action: str, error: object, code: int = 2) -> int:
    print(f'magcla topic {action}: {error}', file=sys.stderr)
    return code


def print_names(args: argparse.Namespace, command: str,
                names_and_types: Callable[[Any], list[tuple[str, list[str]]]]) -> int:
    """Print ``names_and_types(node)`` (topics or services) after ``--wait`` s of discovery."""
    from magcla_ros.nodes.introspection import topic_lines

    try:
        domain = graph_domain(args)
    except ValueError as error:
        print(f'magcla {command} list: {error}', file=sys.stderr)
        return 2
    with command_node(f'magcla_{command}_list', domain) as (node, executor):
        spin_until(executor, lambda: False, args.wait)
        found = names_and_types(node)
    for line in topic_lines(found, args.show_types):
        print(line)
    return 0


def run_list(args: argparse.Namespace) -> int:
    """Print every topic on the domain."""
    return print_names(args, 'topic', lambda node: node.get_topic_names_and_types())


def subscribe(node: Any, executor: Any, topic: str, type_name: str | None,
              timeout: float | None, on_message: Callable[[Any], None]) -> Any:
    """Subscribe to ``topic`` with the type named, else its publishers', and a matching QoS.

    Waits for a publisher to be discovered: up to ``timeout`` (None: forever) when no type is
    named, else at most :data:`DISCOVERY_S`. The topic's name can be known from a subscriber
    before any publisher is, and the QoS has to come from the publishers: a latched topic
    (``/faults/active``) gives its last value only to a transient-local reader.
    ``LookupError`` for an unknown type, ``TimeoutError`` when no publisher came.
    """
    from magcla_ros.bag.msgdefs import interface_class
    from magcla_ros.nodes.introspection import subscription_qos

    message_type = interface_class(type_name) if type_name else None
    publishers: list[Any] = []

    def discovered() -> bool:
        publishers[:] = node.get_publishers_info_by_topic(topic)
        return bool(publishers)

    wait = min(DISCOVERY_S, timeout or DISCOVERY_S) if message_type else timeout
    if not spin_until(executor, discovered, wait) and message_type is None:
        raise TimeoutError(f'no publisher of {topic} came in {timeout:g} s; name the type '
                           'to subscribe before one exists')
    if message_type is None:
        offered = sorted({info.topic_type for info in publishers})
        if len(offered) > 1:
            raise LookupError(f'{topic} is published with several types '
                              f'({", ".join(offered)}); name one')
        message_type = interface_class(offered[0])
    return node.create_subscription(message_type, topic, on_message,
                                    subscription_qos(publishers))


def run_echo(args: argparse.Namespace) -> int:
    """Print each message of the topic as YAML until ``--count`` or Ctrl-C."""
    from magcla_ros.nodes.introspection import format_message

    if args.truncate_length < 0:
        return _fail('echo', f'--truncate-length must be 0 or more, got {args.truncate_length}')
    try:
        domain = graph_domain(args)
    except ValueError as error:
        return _fail('echo', error)
    wanted = 1 if args.once else args.count
    truncate = args.truncate_length or None
    printed = [0]

    def on_message(message: Any) -> None:
        if wanted is None or printed[0] < wanted:
            print(format_message(message, truncate), flush=True)
            printed[0] += 1

    with command_node('magcla_topic_echo', domain) as (node, executor):
        try:
            started = time.monotonic()  # --timeout covers discovery and the first message
            subscribe(node, executor, args.topic, args.type, args.timeout, on_message)
            while wanted is None or printed[0] < wanted:
                if printed[0] == 0 and args.timeout is not None and \
                        time.monotonic() - started > args.timeout:
                    return _fail('echo', f'no message on {args.topic} in {args.timeout:g} s '
                                 f'(ROS_DOMAIN_ID={domain})', 1)
                executor.spin_once(timeout_sec=0.05)
        except (LookupError, TimeoutError) as error:
            return _fail('echo', error, 1 if isinstance(error, TimeoutError) else 2)
        except KeyboardInterrupt:
            pass  # Ctrl-C is how an echo without --count ends
    return 0


def run_hz(args: argparse.Namespace) -> int:
    """Print the topic's rate once a second until ``--duration`` or Ctrl-C."""
    from magcla_ros.nodes.introspection import RateMeter, format_rate

    try:
        meter = RateMeter(args.window)
        domain = graph_domain(args)
    except ValueError as error:
        return _fail('hz', error)
    with command_node('magcla_topic_hz', domain) as (node, executor):
        try:
            waited_since = time.monotonic()
            subscribe(node, executor, args.topic, args.type, args.timeout,
                      lambda _: meter.add(time.monotonic()))
            started = next_report = time.monotonic()
            reported = 0
            while args.duration is None or time.monotonic() - started < args.duration:
                if not meter.times and args.timeout is not None and \
                        time.monotonic() - waited_since > args.timeout:
                    return _fail('hz', f'no message on {args.topic} in {args.timeout:g} s '
                                 f'(ROS_DOMAIN_ID={domain})', 1)
                executor.spin_once(timeout_sec=0.05)
                if time.monotonic() >= next_report:
                    next_report += 1.0
                    statistics = meter.statistics()
                    if meter.received == reported:
                        if reported:
                            print('no new messages', flush=True)
                    elif statistics is not None:
                        print(format_rate(statistics), flush=True)
                    reported = meter.received
        except (LookupError, TimeoutError) as error:
            return _fail('hz', error, 1 if isinstance(error, TimeoutError) else 2)
        except KeyboardInterrupt:
            pass
    statistics = meter.statistics()
    if args.duration is not None and statistics is None:
        return _fail('hz', f'fewer than 2 messages on {args.topic} in {args.duration:g} s', 1)
    return 0


def run_pub(args: argparse.Namespace) -> int:
    """Publish the message: once, ``--times`` times, or at ``--rate`` until Ctrl-C."""
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from magcla_ros.nodes.introspection import (
        MessageValueError, fill_message, interface_class, parse_values)

    if not 0 <= args.wait < float('inf'):
        return _fail('pub', f'--wait must be 0 or more seconds, got {args.wait}')
    try:
        message = fill_message(interface_class(args.type)(), parse_values(args.values))
        domain = graph_domain(args)
    except (LookupError, MessageValueError, ValueError) as error:
        return _fail('pub', error)
    times = 1 if args.once else args.times
    qos = QoSProfile(
        depth=10,
        reliability={'reliable': ReliabilityPolicy.RELIABLE,
                     'best_effort': ReliabilityPolicy.BEST_EFFORT}[args.qos_reliability],
        durability={'volatile': DurabilityPolicy.VOLATILE,
                    'transient_local': DurabilityPolicy.TRANSIENT_LOCAL}[args.qos_durability])
    with command_node('magcla_topic_pub', domain) as (node, executor):
        publisher = node.create_publisher(type(message), args.topic, qos)
        try:
            if times is not None and args.wait > 0 and not spin_until(
                    executor, lambda: publisher.get_subscription_count() > 0, args.wait):
                return _fail('pub', f'no subscriber of {args.topic} came in {args.wait:g} s '
                             f'(ROS_DOMAIN_ID={domain}); nothing published', 1)
            sent = 0
            while times is None or sent < times:
                publisher.publish(message)
                sent += 1
                print(f'publishing #{sent}: {message!r}', flush=True)
                if times is None or sent < times:
                    spin_until(executor, lambda: False, 1.0 / args.rate)
            if qos.reliability == ReliabilityPolicy.RELIABLE:
                # So the process does not exit before a reliable reader has the message.
                publisher.wait_for_all_acked(Duration(seconds=2.0))
        except KeyboardInterrupt:
            pass
    return 0
