"""``magcla node list|info``: ``ros2 node`` for a running graph, without ros2cli."""
from __future__ import annotations

import argparse
from typing import Any

from magcla_ros.commands.graph_client import (
    add_discovery_arguments, add_list_parser, CommandFailed, discovered, graph_domain,
    reports_failure)


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla node``."""
    parser = subparsers.add_parser(
        name, help='list the nodes of a running graph, or what one offers (ros2 node)',
        description='ros2 node list|info for a running graph.')
    actions = parser.add_subparsers(dest='node_command', metavar='ACTION')
    actions.required = True
    add_list_parser(actions, 'nodes', run_list, show_types=False)
    info = actions.add_parser('info', help="a node's topics and services")
    info.add_argument('node', help='e.g. /sim_node or /agent_thumb (magcla node list)')
    add_discovery_arguments(info)
    info.set_defaults(run=run_info)
    return parser


def node_paths(names_and_namespaces: list[tuple[str, str]], own: str) -> list[str]:
    """``/namespace/name`` of each node but this command's own, sorted, once each."""
    from magcla_ros.nodes.spinning import qualified_name

    return sorted({qualified_name(name, namespace) for name, namespace in names_and_namespaces
                   if name != own})


@reports_failure('node list')
def run_list(args: argparse.Namespace) -> int:
    """Print every node on the domain, after ``--wait`` seconds of discovery."""
    for path in discovered(args, 'node_list', lambda node: node_paths(
            node.get_node_names_and_namespaces(), node.get_name())):
        print(path)
    return 0


def split_node_path(path: str) -> tuple[str, str]:
    """``/magcla/sim_node`` -> (``sim_node``, ``/magcla``); ``sim_node`` -> (it, ``/``)."""
    namespace, _, name = ('/' + path.strip('/')).rpartition('/')
    return name, namespace or '/'


@reports_failure('node info')
def run_info(args: argparse.Namespace) -> int:
    """Print ``ros2 node info``: the node's subscribers, publishers, service servers, clients."""
    from magcla_ros.nodes.introspection import node_info_lines
    from magcla_ros.nodes.spinning import qualified_name

    name, namespace = split_node_path(args.node)
    path = qualified_name(name, namespace)
    domain = graph_domain(args)

    def sections(node: Any) -> dict[str, Any] | None:
        from rclpy.action import (
            get_action_client_names_and_types_by_node, get_action_server_names_and_types_by_node)

        if (name, namespace) not in node.get_node_names_and_namespaces():
            return None
        return {section: sorted(names_and_types) for section, names_and_types in (
            ('Subscribers', node.get_subscriber_names_and_types_by_node(name, namespace)),
            ('Publishers', node.get_publisher_names_and_types_by_node(name, namespace)),
            ('Service Servers', node.get_service_names_and_types_by_node(name, namespace)),
            ('Service Clients', node.get_client_names_and_types_by_node(name, namespace)),
            ('Action Servers', get_action_server_names_and_types_by_node(node, name, namespace)),
            ('Action Clients', get_action_client_names_and_types_by_node(node, name, namespace)))}

    found = discovered(args, 'node_info', sections, lambda answer: answer is not None)
    if found is None:
        raise CommandFailed(f'unknown node {path} (ROS_DOMAIN_ID={domain})', 1)
    for line in node_info_lines(path, found):
        print(line)
    return 0
