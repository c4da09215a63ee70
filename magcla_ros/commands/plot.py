"""``magcla plot``: learning curves of run folders, like the paper's Fig. 5."""
from __future__ import annotations

import argparse
import sys
from typing import Any


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla plot``."""
    parser = subparsers.add_parser(
        name, help='plot validation success vs epoch of training runs',
        description='One panel per task, one color per configuration (algorithm + replay), '
                    'the mean over seeds with a min-max band (over the epochs every seed '
                    'has). Runs of one configuration that share a seed, such as a restart '
                    'beside its first attempt, are drawn one by one, labelled with their '
                    'folders.')
    parser.add_argument('runs', nargs='+', help='run folders (runs/*)')
    parser.add_argument('--out', default='curves.png',
                        help='figure to write: .png (default curves.png), .svg or .pdf')
    parser.add_argument('--title', help='figure title')
    parser.add_argument('--label-with', default='',
                        help='comma list of config fields that also split the curves, '
                             'for example precision,threads')
    parser.add_argument('--x', choices=('epoch', 'env_steps'), default='epoch',
                        help='x axis: epoch (default, as the paper) or env_steps (the data '
                             'collected, for runs of different schedules)')
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Write the PNG."""
    from magcla_ros.core.evaluation.plots import plot_learning_curves

    try:
        fields = [f.strip() for f in args.label_with.split(',') if f.strip()]
        path = plot_learning_curves(args.runs, args.out, args.title, fields, args.x)
    except ValueError as error:
        print(f'magcla plot: {error}', file=sys.stderr)
        return 2
    print(f'wrote {path}')
    return 0
