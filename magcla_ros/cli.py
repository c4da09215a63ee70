"""The ``magcla`` command: everything a user does by hand, one subcommand per job.

Each subcommand lives in ``magcla_ros/commands/<name>.py`` and provides ``add_parser``
(register its arguments) and ``run`` (do the work). Heavy imports (torch, MuJoCo, rclpy) happen
inside ``run`` so that ``magcla --help`` is instant.
"""
from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from typing import Sequence

# Subcommand name -> module under magcla_ros.commands, in the order --help lists them.
COMMANDS: dict[str, str] = {
    'demo': 'demo',
    'train': 'train',
    'eval': 'evaluate',
    'compare': 'compare',
    'plot': 'plot',
    'runs': 'runs',
    'export': 'export',
    'launch': 'launch',
    'fault': 'fault',
    'collect': 'collect',
    'loop': 'loop',
    'bag': 'bag',
    'topic': 'topic',
    'service': 'service',
    'node': 'node',
    'param': 'param',
    'interface': 'interface',
    'render': 'render',
}


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog='magcla',
        description='MAGCLA+SHER multi-agent in-hand manipulation: train, evaluate, run the '
                    'ROS 2 graph, inject faults.')
    subparsers = parser.add_subparsers(dest='command', metavar='COMMAND')
    subparsers.required = True
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f'magcla_ros.commands.{module_name}')
        module.add_parser(subparsers, name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``magcla`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print('interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`magcla topic echo ... | head`): stop quietly, as a command
        # killed by SIGPIPE does. Python flushes stdout again at exit, into /dev/null now.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except OSError as error:
        # A full disk, a folder that cannot be written, a file gone meanwhile: the user's
        # machine, not a bug, so one line rather than a traceback.
        print(f'magcla {args.command}: {error}', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
