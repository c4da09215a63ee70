"""``magcla node list``: ``ros2 node list`` for a running graph, without ros2cli."""
from __future__ import annotations

import argparse
import sys
from typing import Any

from magcla_ros.commands.topic import (
    DISCOVERY_S, add_domain_argument, command_node, graph_domain, positive_float, spin_until)


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla node``."""
    parser = subparsers.add_parser(
        name, help='list the nodes of a running graph (ros2 node list)',
        description='ros2 node list for a running graph.')
    actions = parser.add_subparsers(dest='node_command', metavar='ACTION')
    actions.required = True
    listing = actions.add_parser('list', help='the nodes on the domain')
    listing.add_argument('--wait', type=positive_float, default=DISCOVERY_S,
                         help=f'seconds of discovery before listing (default: {DISCOVERY_S})')
    add_domain_argument(listing)
    listing.set_defaults(run=run_list)
    return parser


def node_paths(names_and_namespaces: list[tuple[str, str]], own: str) -> list[str]:
    """``/namespace/name`` of each node but this command's own, sorted, once each."""
    from magcla_ros.nodes.spinning import qualified_name

    return sorted({qualified_name(name, namespace) for name, namespace in names_and_namespaces
                   if name != own})


def run_list(args: argparse.Namespace) -> int:
    """Print every node on the domain, after ``--wait`` seconds of discovery."""
    try:
        domain = graph_domain(args)
    except ValueError as error:
        print(f'magcla node list: {error}', file=sys.stderr)
        return 2
    with command_node('magcla_node_list', domain) as (node, executor):
        spin_until(executor, lambda: False, args.wait)
        found = node_paths(node.get_node_names_and_namespaces(), node.get_name())
    for path in found:
        print(path)
    return 0
