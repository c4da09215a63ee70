"""The options several ``magcla`` commands share: one definition and one help text each.

The commands that start a ROS 2 graph (``launch``, ``demo``, ``collect``, ``loop``) take the
same domain and fault options, and every command that runs something a number of times
(episodes, rounds, trials, workers, messages) refuses a count below its least as a usage
error while the command line is read, rather than each command checking it after parsing. The
commands that join a running graph have their own ``--domain-id`` (:mod:`.graph_client`).
"""
from __future__ import annotations

import argparse
from typing import Callable

from magcla_ros.launcher import domain_id_argument


def count_argument(least: int) -> Callable[[str], int]:
    """Return an argparse ``type``: a whole number of at least ``least`` (``--episodes 0``)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{text!r} is not a whole number') from None
        if value < least:
            raise argparse.ArgumentTypeError(f'must be at least {least}, got {value}')
        return value

    return parse


def add_start_domain_argument(parser: argparse.ArgumentParser) -> None:
    """``--domain-id`` of a command that starts a graph: the domain it starts it on."""
    parser.add_argument('--domain-id', type=domain_id_argument,
                        help='ROS_DOMAIN_ID of the graph (default: $ROS_DOMAIN_ID, else a free '
                             'one)')


def add_fault_arguments(parser: argparse.ArgumentParser) -> None:
    """``--faults`` and ``--fault-schedule``: the fingers the graph's fault node disables."""
    parser.add_argument('--faults', help='fingers disabled from the start, e.g. thumb')
    parser.add_argument('--fault-schedule', metavar='STEP:FAULTS[;...]',
                        help="disable fingers from a step of every episode, e.g. '30:thumb'")
