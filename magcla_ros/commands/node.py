"""``magcla node list``: ``ros2 node list`` for a running graph, without ros2cli."""
from __future__ import annotations

import argparse
from typing import Any

from magcla_ros.commands.graph_client import add_list_parser, discovered, reports_failure


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla node``."""
    parser = subparsers.add_parser(
        name, help='list the nodes of a running graph (ros2 node list)',
        description='ros2 node list for a running graph.')
    actions = parser.add_subparsers(dest='node_command', metavar='ACTION')
    actions.required = True
    add_list_parser(actions, 'nodes', run_list, show_types=False)
    return parser


def node_paths(names_and_namespaces: list[tuple[str, str]], own: str) -> list[str]:
    """``/namespace/name`` of each node but this command's own, sorted, once each."""
    from magcla_ros.nodes.spinning import qualified_name

    return sorted({qualified_name(name, namespace) for name, namespace in names_and_namespaces
                   if name != own})


@reports_failure('node list')
def run_list(args: argparse.Namespace) -> int:
    """Print every node on the domain, after ``--wait`` seconds of discovery."""
    for path in discovered(args, 'node', lambda node: node_paths(
            node.get_node_names_and_namespaces(), node.get_name())):
        print(path)
    return 0
