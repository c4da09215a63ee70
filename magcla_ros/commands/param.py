"""``magcla param list|get|dump``: ``ros2 param`` for a running graph's nodes, without ros2cli.

For instance which policy an agent loaded, or how many episodes the simulator runs::

    magcla param list /agent_thumb
    magcla param get /agent_thumb model
    magcla param get /sim_node episodes
    magcla param dump /sim_node > sim.yaml

Read only: the nodes read their parameters once, at start-up, so setting one on a running node
would change nothing but the value reported. What ``dump`` writes is a ``--params-file``.
"""
from __future__ import annotations

import argparse
import contextlib
from typing import Any, Callable, Iterator

from magcla_ros.commands.graph_client import (
    CommandFailed, add_domain_argument, command_node, graph_domain, positive_float,
    reports_failure)
from magcla_ros.commands.service import ServiceUnavailable, call_service

NODE_HELP = 'e.g. /sim_node or /agent_thumb (magcla node list)'


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla param`` and its actions."""
    parser = subparsers.add_parser(
        name, help="read the parameters of a running graph's nodes (ros2 param)",
        description='ros2 param list|get|dump for a node of a running graph.')
    actions = parser.add_subparsers(dest='param_command', metavar='ACTION')
    actions.required = True
    listing = actions.add_parser('list', help="a node's parameter names")
    listing.add_argument('node', help=NODE_HELP)
    get = actions.add_parser('get', help="a parameter's value")
    get.add_argument('node', help=NODE_HELP)
    get.add_argument('name', help='e.g. model, episodes, finger')
    dump = actions.add_parser('dump', help="all of a node's parameters as a YAML params file")
    dump.add_argument('node', help=NODE_HELP)
    for action, run in ((listing, run_list), (get, run_get), (dump, run_dump)):
        action.add_argument('--timeout', type=positive_float, default=10.0,
                            help='seconds to wait for the node (default: 10)')
        add_domain_argument(action)
        action.set_defaults(run=run)
    return parser


def node_path(path: str) -> str:
    """``agent_thumb`` or ``/agent_thumb/`` -> ``/agent_thumb``."""
    return '/' + path.strip('/')


def node_service(path: str, service: str) -> str:
    """``/agent_thumb`` + ``get_parameters`` -> ``/agent_thumb/get_parameters``."""
    return f'{node_path(path)}/{service}'


@contextlib.contextmanager
def parameter_services(args: argparse.Namespace) -> Iterator[Callable[[Any, str, Any], Any]]:
    """Yield ``call(service_type, service_name, request)`` for the node's parameter services."""
    domain = graph_domain(args)
    with command_node(f'magcla_param_{args.param_command}', domain) as (node, executor):
        def call(service_type: Any, service_name: str, request: Any) -> Any:
            try:
                return call_service(node, executor, service_type,
                                    node_service(args.node, service_name), request,
                                    args.timeout)
            except ServiceUnavailable as error:
                raise CommandFailed(f'node {args.node} not found ({error}; '
                                    f'ROS_DOMAIN_ID={domain})', 1) from None
        yield call


@reports_failure('param list')
def run_list(args: argparse.Namespace) -> int:
    """Print the node's parameter names, one per line, indented as ``ros2 param list``."""
    from rcl_interfaces.srv import ListParameters

    with parameter_services(args) as call:
        response = call(ListParameters, 'list_parameters', ListParameters.Request())
    print(f'{args.node}:')
    for name in sorted(response.result.names):
        print(f'  {name}')
    return 0


@reports_failure('param get')
def run_get(args: argparse.Namespace) -> int:
    """Print the value as ``ros2 param get`` does (``Integer value is: 20``)."""
    from rcl_interfaces.srv import GetParameters

    from magcla_ros.nodes.introspection import parameter_text

    with parameter_services(args) as call:
        response = call(GetParameters, 'get_parameters', GetParameters.Request(names=[args.name]))
    if not response.values:
        raise CommandFailed(f'{args.node} has no parameter {args.name!r}', 1)
    text = parameter_text(response.values[0])
    print(text)
    return 1 if text == 'Parameter not set.' else 0


@reports_failure('param dump')
def run_dump(args: argparse.Namespace) -> int:
    """Print every parameter of the node as ``ros2 param dump`` does (a params file)."""
    from rcl_interfaces.srv import GetParameters, ListParameters

    from magcla_ros.nodes.introspection import parameters_yaml

    with parameter_services(args) as call:
        names = sorted(call(ListParameters, 'list_parameters',
                            ListParameters.Request()).result.names)
        values = call(GetParameters, 'get_parameters', GetParameters.Request(names=names)).values
    if len(values) != len(names):
        raise CommandFailed(f'{args.node} answered {len(values)} values for {len(names)} '
                            'parameters', 1)
    print(parameters_yaml(node_path(args.node), dict(zip(names, values))), end='')
    return 0
