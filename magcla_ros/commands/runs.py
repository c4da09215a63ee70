"""``magcla runs``: where the training runs stand, and how long they have left."""
from __future__ import annotations

import argparse
import sys
from typing import Any


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla runs``."""
    parser = subparsers.add_parser(
        name, help='list training runs: epoch, validation, pace and time left',
        description='For each run folder: its configuration, epochs done of its schedule, '
                    'the latest and best validation success, the median seconds per epoch '
                    'over its last 20 epochs, the training time left at that pace, its '
                    'sessions (starts and resumes, with the latest precision) and when it '
                    'last wrote progress.csv. Reads only the folders\' text files: safe '
                    'beside a run that is training.')
    parser.add_argument('runs', nargs='*',
                        help='run folders (default: every run folder under runs/)')
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Print the table."""
    from magcla_ros.core.evaluation.run_status import find_runs, read_status, status_table

    folders = args.runs or find_runs('runs')
    if not folders:
        print('magcla runs: no run folders under runs/ (name some, or train one with '
              'magcla train --run-dir runs/NAME)', file=sys.stderr)
        return 2
    try:
        statuses = [read_status(folder) for folder in folders]
    except ValueError as error:
        print(f'magcla runs: {error}', file=sys.stderr)
        return 2
    print(status_table(statuses), end='')
    return 0
