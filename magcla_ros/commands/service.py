"""``magcla service list|call``: ``ros2 service`` for a running graph, without ros2cli.

As ros2cli takes them, so the docs' commands work with ``magcla`` in place of ``ros2``::

    magcla service list -t
    magcla service call /sim/pause std_srvs/srv/SetBool "{data: true}"
    magcla service call /sim/step std_srvs/srv/Trigger

The request is YAML checked field by field (:func:`magcla_ros.nodes.introspection.fill_message`)
before anything is sent; the response is printed as YAML.
"""
from __future__ import annotations

import argparse
import time
from typing import Any, Callable

from magcla_ros.commands.graph_client import (
    CommandFailed, add_domain_argument, add_list_parser, add_type_and_find_parsers, command_node,
    discovered, graph_domain, positive_float, reports_failure, spin_until)


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla service`` and its actions."""
    parser = subparsers.add_parser(
        name, help='list or call the services of a running graph (ros2 service)',
        description='ros2 service list|type|find|call for a running graph (sim_node offers '
                    '/sim/reset, /sim/pause and /sim/step).')
    actions = parser.add_subparsers(dest='service_command', metavar='ACTION')
    actions.required = True

    add_list_parser(actions, 'services', run_list)

    add_type_and_find_parsers(actions, 'service', 'srv', 'std_srvs/srv/Trigger',
                              lambda node: node.get_service_names_and_types())

    call = actions.add_parser('call', help='call a service with a YAML request')
    call.add_argument('service')
    call.add_argument('type', help='service type, e.g. std_srvs/srv/SetBool')
    call.add_argument('values', nargs='?', default='',
                      help='the request as YAML, e.g. "{data: true}" (default: all defaults)')
    call.add_argument('--timeout', type=positive_float, default=10.0,
                      help='seconds to wait for the service and for its answer (default: 10)')
    add_domain_argument(call)
    call.set_defaults(run=run_call)
    return parser


@reports_failure('service list')
def run_list(args: argparse.Namespace) -> int:
    """Print every service on the domain but this command's own."""
    from magcla_ros.nodes.introspection import topic_lines

    def services(node: Any) -> list[tuple[str, list[str]]]:
        own = {name for name, _ in node.get_service_names_and_types_by_node(
            node.get_name(), node.get_namespace())}
        return sorted((name, types) for name, types in node.get_service_names_and_types()
                      if name not in own)

    for line in topic_lines(discovered(args, 'service_list', services), args.show_types):
        print(line)
    return 0


class ServiceUnavailable(RuntimeError):
    """No such service came, or it did not answer, within the timeout."""


def call_service(node: Any, executor: Any, service_type: Any, service: str, request: Any,
                 timeout: float, before_sending: Callable[[], None] = lambda: None) -> Any:
    """Call ``service`` once it is there; its response, or :class:`ServiceUnavailable`."""
    client = node.create_client(service_type, service)
    try:
        deadline = time.monotonic() + timeout
        if not spin_until(executor, client.service_is_ready, timeout):
            raise ServiceUnavailable(f'no service {service} came in {timeout:g} s')
        before_sending()
        future = client.call_async(request)
        if not spin_until(executor, future.done, max(0.0, deadline - time.monotonic())):
            raise ServiceUnavailable(f'{service} did not answer in {timeout:g} s')
        return future.result()
    finally:
        node.destroy_client(client)


@reports_failure('service call')
def run_call(args: argparse.Namespace) -> int:
    """Send the request once the service is there; print the response."""
    from magcla_ros.nodes.introspection import (
        fill_message, format_message, interface_class, parse_values)

    try:
        service_type = interface_class(args.type, 'srv')
        request = fill_message(service_type.Request(), parse_values(args.values))
    except (LookupError, ValueError) as error:  # MessageValueError names the field
        raise CommandFailed(error) from None
    domain = graph_domain(args)
    with command_node('magcla_service_call', domain) as (node, executor):
        try:
            response = call_service(
                node, executor, service_type, args.service, request, args.timeout,
                lambda: print(f'requester: making request: {request!r}', flush=True))
        except ServiceUnavailable as error:
            raise CommandFailed(f'{error} (ROS_DOMAIN_ID={domain})', 1) from None
    print('\nresponse:')
    print(format_message(response))
    return 0
