"""``magcla interface show|list|package|packages``: ``ros2 interface``, without ros2cli.

What to write for ``magcla topic pub`` or ``magcla service call``::

    magcla interface show std_srvs/srv/SetBool
    magcla interface show geometry_msgs/msg/PoseStamped --no-comments
    magcla interface list -s

It reads the installed definitions (``share/<pkg>/msg|srv|action/``), as ros2cli does, and
prints them as it does (:func:`magcla_ros.bag.msgdefs.definition_lines`); no graph is needed.
"""
from __future__ import annotations

import argparse
import sys
from typing import Any

from magcla_ros.commands.graph_client import CommandFailed, reports_failure

HEADINGS = {'msg': 'Messages', 'srv': 'Services', 'action': 'Actions'}


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla interface`` and its actions."""
    parser = subparsers.add_parser(
        name, help='show the installed message and service definitions (ros2 interface)',
        description='ros2 interface show|list|package|packages, with ros2cli\'s arguments.')
    actions = parser.add_subparsers(dest='interface_command', metavar='ACTION')
    actions.required = True

    show = actions.add_parser('show', help='a definition, with the fields of its field types')
    show.add_argument('type', help="e.g. std_srvs/srv/SetBool; '-' reads it from stdin")
    comments = show.add_mutually_exclusive_group()
    comments.add_argument('--all-comments', action='store_true',
                          help='the nested definitions\' comments too')
    comments.add_argument('--no-comments', action='store_true',
                          help='no comments and no blank lines')
    show.set_defaults(run=run_show)

    listing = actions.add_parser('list', help='every installed interface, by kind')
    listing.add_argument('-m', '--only-msgs', action='store_true', help='messages only')
    listing.add_argument('-s', '--only-srvs', action='store_true', help='services only')
    listing.add_argument('-a', '--only-actions', action='store_true', help='actions only')
    listing.set_defaults(run=run_list)

    package = actions.add_parser('package', help="a package's interfaces")
    package.add_argument('package_name', help='e.g. std_srvs')
    package.set_defaults(run=run_package)

    packages = actions.add_parser('packages', help='the packages that have interfaces')
    packages.set_defaults(run=run_packages)
    return parser


@reports_failure('interface show')
def run_show(args: argparse.Namespace) -> int:
    """Print the definition, nested types expanded one tab deeper."""
    from magcla_ros.bag.msgdefs import definition_lines, MessageDefinitionError

    type_name = sys.stdin.readline().strip() if args.type == '-' else args.type
    try:
        lines = definition_lines(type_name, comments=not args.no_comments,
                                 nested_comments=args.all_comments)
    except (MessageDefinitionError, OSError) as error:
        raise CommandFailed(error) from None
    for line in lines:
        print(line)
    return 0


def run_list(args: argparse.Namespace) -> int:
    """Print the installed interfaces under a heading per kind."""
    from magcla_ros.bag.msgdefs import installed_interfaces

    wanted = {kind for kind, only in (('msg', args.only_msgs), ('srv', args.only_srvs),
                                      ('action', args.only_actions)) if only}
    for kind, names in installed_interfaces().items():
        if wanted and kind not in wanted:
            continue
        print(f'{HEADINGS[kind]}:')
        for name in names:
            print(f'    {name}')
    return 0


@reports_failure('interface package')
def run_package(args: argparse.Namespace) -> int:
    """Print one package's interfaces, sorted."""
    from magcla_ros.bag.msgdefs import installed_interfaces

    names = sorted(name for names in installed_interfaces().values() for name in names
                   if name.split('/', 1)[0] == args.package_name)
    if not names:
        raise CommandFailed(f'no interfaces of a package {args.package_name!r} are installed', 1)
    for name in names:
        print(name)
    return 0


def run_packages(args: argparse.Namespace) -> int:
    """Print the packages that have interfaces, sorted."""
    from magcla_ros.bag.msgdefs import installed_interfaces

    for package in sorted({name.split('/', 1)[0] for names in installed_interfaces().values()
                           for name in names}):
        print(package)
    return 0
