"""``magcla topic list|echo|hz|pub``: ``ros2 topic`` for a running graph, without ros2cli.

The same arguments as ros2cli's, so the docs' commands for a Jazzy install work with ``magcla``
in place of ``ros2``::

    magcla topic list -t
    magcla topic info -v /faults/active
    magcla topic echo /faults/active --once
    magcla topic hz /agents/observation
    magcla topic pub --once /fault std_msgs/msg/String "{data: thumb}"

Each takes ``--domain-id`` (default ``$ROS_DOMAIN_ID``, else 0), as every graph command does
(:mod:`magcla_ros.commands.graph_client`). The logic is :mod:`magcla_ros.nodes.introspection`.
"""
from __future__ import annotations

import argparse
import time
from typing import Any, Callable

from magcla_ros.commands.common_args import count_argument
from magcla_ros.commands.graph_client import (
    DISCOVERY_S, CommandFailed, add_discovery_arguments, add_domain_argument, add_list_parser,
    add_type_and_find_parsers, command_node, discovered, graph_domain, positive_float,
    reports_failure, spin_until, types_of, unknown)


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla topic`` and its actions."""
    parser = subparsers.add_parser(
        name, help='list, echo, measure or publish topics of a running graph (ros2 topic)',
        description='ros2 topic list|info|type|find|echo|hz|pub for a running graph, with '
                    'ros2cli\'s arguments.')
    actions = parser.add_subparsers(dest='topic_command', metavar='ACTION')
    actions.required = True

    add_list_parser(actions, 'topics', run_list)

    info = actions.add_parser('info', help="a topic's type and its publishers and subscribers")
    info.add_argument('topic')
    info.add_argument('-v', '--verbose', action='store_true',
                      help='each endpoint: node, type hash, GID and QoS')
    add_discovery_arguments(info)
    info.set_defaults(run=run_info)

    add_type_and_find_parsers(actions, 'topic', 'msg', 'sensor_msgs/msg/JointState',
                              lambda node: node.get_topic_names_and_types())

    echo = actions.add_parser('echo', help='print the messages of a topic as YAML')
    echo.add_argument('topic')
    echo.add_argument('type', nargs='?',
                      help='message type (default: the one its publishers offer)')
    echo.add_argument('--once', action='store_true', help='print one message and exit')
    echo.add_argument('--count', type=count_argument(1),
                      help='print this many messages and exit')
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
    pub.add_argument('--times', '-t', type=count_argument(1),
                     help='publish this many times and exit')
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


@reports_failure('topic list')
def run_list(args: argparse.Namespace) -> int:
    """Print every topic on the domain."""
    from magcla_ros.nodes.introspection import topic_lines

    found = discovered(args, 'topic_list', lambda node: sorted(node.get_topic_names_and_types()))
    for line in topic_lines(found, args.show_types):
        print(line)
    return 0


def by_gid(endpoints: list[Any]) -> list[Any]:
    """Sort ``TopicEndpointInfo``s by their GID: one order, however rmw lists them."""
    return sorted(endpoints, key=lambda info: list(info.endpoint_gid))


@reports_failure('topic info')
def run_info(args: argparse.Namespace) -> int:
    """Print ``ros2 topic info [-v]``: the type, how many publish and subscribe, and who."""
    from magcla_ros.nodes.introspection import topic_info_lines

    domain = graph_domain(args)

    def endpoints(node: Any) -> tuple[list[str] | None, list[Any], list[Any]]:
        return (types_of(node.get_topic_names_and_types(), args.topic),
                by_gid(node.get_publishers_info_by_topic(args.topic)),
                by_gid(node.get_subscriptions_info_by_topic(args.topic)))

    types, publishers, subscriptions = discovered(args, 'topic_info', endpoints,
                                                  lambda answer: answer[0] is not None)
    if types is None:
        raise unknown('topic', args.topic, domain)
    for line in topic_info_lines(types, publishers, subscriptions, args.verbose):
        print(line)
    return 0


def subscribe(node: Any, executor: Any, topic: str, type_name: str | None,
              timeout: float | None, on_message: Callable[[Any], None]) -> Any:
    """Subscribe to ``topic`` with the type named, else its publishers', and a matching QoS.

    Waits for a publisher to be discovered: up to ``timeout`` (None: forever) when no type is
    named, else at most :data:`DISCOVERY_S`. The topic's name can be known from a subscriber
    before any publisher is, and the QoS has to come from the publishers: a latched topic
    (``/faults/active``) gives its last value only to a transient-local reader.
    :class:`CommandFailed` for an unknown type (code 2) or when no publisher came (code 1).
    """
    from magcla_ros.bag.msgdefs import interface_class
    from magcla_ros.nodes.introspection import subscription_qos

    try:
        message_type = interface_class(type_name) if type_name else None
    except LookupError as error:
        raise CommandFailed(error) from None
    publishers: list[Any] = []

    def publisher_found() -> bool:
        publishers[:] = node.get_publishers_info_by_topic(topic)
        return bool(publishers)

    wait = min(DISCOVERY_S, timeout or DISCOVERY_S) if message_type else timeout
    if not spin_until(executor, publisher_found, wait) and message_type is None:
        raise CommandFailed(f'no publisher of {topic} came in {timeout:g} s; name the type '
                            'to subscribe before one exists', 1)
    if message_type is None:
        offered = sorted({info.topic_type for info in publishers})
        if len(offered) > 1:
            raise CommandFailed(f'{topic} is published with several types '
                                f'({", ".join(offered)}); name one')
        try:
            message_type = interface_class(offered[0])
        except LookupError as error:
            raise CommandFailed(error) from None
    return node.create_subscription(message_type, topic, on_message,
                                    subscription_qos(publishers))


def no_message(topic: str, timeout: float, domain: int) -> CommandFailed:
    """Say that nothing came to ``echo`` or ``hz`` within ``--timeout``."""
    return CommandFailed(f'no message on {topic} in {timeout:g} s (ROS_DOMAIN_ID={domain})', 1)


@reports_failure('topic echo')
def run_echo(args: argparse.Namespace) -> int:
    """Print each message of the topic as YAML until ``--count`` or Ctrl-C."""
    from magcla_ros.nodes.introspection import format_message

    if args.truncate_length < 0:
        raise CommandFailed(f'--truncate-length must be 0 or more, got {args.truncate_length}')
    domain = graph_domain(args)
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
                    raise no_message(args.topic, args.timeout, domain)
                executor.spin_once(timeout_sec=0.05)
        except KeyboardInterrupt:
            pass  # Ctrl-C is how an echo without --count ends
    return 0


@reports_failure('topic hz')
def run_hz(args: argparse.Namespace) -> int:
    """Print the topic's rate once a second until ``--duration`` or Ctrl-C."""
    from magcla_ros.nodes.introspection import RateMeter, format_rate

    try:
        meter = RateMeter(args.window)
    except ValueError as error:
        raise CommandFailed(error) from None
    domain = graph_domain(args)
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
                    raise no_message(args.topic, args.timeout, domain)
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
        except KeyboardInterrupt:
            pass
    if args.duration is not None and meter.statistics() is None:
        raise CommandFailed(f'fewer than 2 messages on {args.topic} in {args.duration:g} s', 1)
    return 0


@reports_failure('topic pub')
def run_pub(args: argparse.Namespace) -> int:
    """Publish the message: once, ``--times`` times, or at ``--rate`` until Ctrl-C."""
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from magcla_ros.nodes.introspection import fill_message, interface_class, parse_values

    if not 0 <= args.wait < float('inf'):
        raise CommandFailed(f'--wait must be 0 or more seconds, got {args.wait}')
    try:
        message = fill_message(interface_class(args.type)(), parse_values(args.values))
    except (LookupError, ValueError) as error:  # MessageValueError names the field
        raise CommandFailed(error) from None
    domain = graph_domain(args)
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
                raise CommandFailed(f'no subscriber of {args.topic} came in {args.wait:g} s '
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
