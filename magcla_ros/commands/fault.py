"""``magcla fault thumb`` / ``magcla fault index,middle`` / ``magcla fault none``.

Publishes the request on ``/fault`` (std_msgs/String) of a running graph, as
``ros2 topic pub --once /fault std_msgs/msg/String "{data: thumb}"`` does (which, with its
default QoS, reliable and volatile, works as well: fault_node's subscription is volatile), and
waits until fault_node's latched ``/faults/active`` confirms it, publishing again until then.
"""
from __future__ import annotations

import argparse
import time
from typing import Any

from magcla_ros.commands.graph_client import (
    CommandFailed, add_domain_argument, command_node, graph_domain, positive_float,
    reports_failure)


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla fault``."""
    parser = subparsers.add_parser(
        name, help='disable fingers of a running graph (or clear with none)',
        description='Publish a fault request on /fault: a finger (wrist, thumb, index, '
                    'middle, ring, little), a comma list, or none to clear.')
    parser.add_argument('faults', help="e.g. thumb, 'index,middle' or none")
    add_domain_argument(parser)
    parser.add_argument('--timeout', type=positive_float, default=10.0,
                        help='seconds to wait for fault_node (default: 10)')
    parser.set_defaults(run=run)
    return parser


@reports_failure('fault')
def run(args: argparse.Namespace) -> int:
    """Validate the names, publish once, wait for the acknowledgement."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from std_msgs.msg import String

    from magcla_ros.core.env.fault_schedule import format_faults
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.nodes import topics
    from magcla_ros.nodes.fault_node import parse_request

    partition = partition_from_model(load_hand_model('block'))
    try:
        # The rules fault_node applies: an empty request is refused, 'none' clears.
        faults = parse_request(args.faults, partition)
    except ValueError as error:
        raise CommandFailed(error) from None
    domain = graph_domain(args)
    text = format_faults(faults, partition)
    confirmed: list[str] = []

    def on_state(message: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in message.values}
        if values.get('requested') == text:
            confirmed.append(message.message)

    with command_node('magcla_fault', domain) as (node, executor):
        publisher = node.create_publisher(String, topics.FAULT_INPUT, topics.LATCHED_QOS)
        # The end-to-end check: fault_node's latched state names the request.
        node.create_subscription(DiagnosticStatus, topics.FAULT_STATE, on_state,
                                 topics.LATCHED_QOS)
        deadline = time.monotonic() + args.timeout
        next_publish = 0.0
        while not confirmed:
            now = time.monotonic()
            if now > deadline:
                raise CommandFailed(f'no fault_node answered on ROS_DOMAIN_ID={domain}', 1)
            # Publish only once fault_node subscribes, and again until it confirms: another
            # subscriber (the recorder) may have matched first.
            fault_node_listens = any(info.node_name == 'fault_node' for info in
                                     node.get_subscriptions_info_by_topic(topics.FAULT_INPUT))
            if fault_node_listens and now >= next_publish:
                publisher.publish(String(data=text))
                next_publish = now + 0.5
            executor.spin_once(timeout_sec=0.05)
    print(f'fault request sent: {text} (active now: {confirmed[-1]})', flush=True)
    return 0
