"""``magcla eval``: a model on the fixed test set, with the malfunction tests (Table I)."""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from magcla_ros.commands.common_args import count_argument


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla eval``."""
    parser = subparsers.add_parser(
        name, help='evaluate models on the fixed test set and the malfunction tests',
        description='Run each model on the fixed test set (seeds 2**31 + i) without faults and '
                    'with one agent disabled at a time (its actuators held open); print the '
                    "paper's Table I; write JSON for `magcla compare`.")
    parser.add_argument('models', nargs='+', help='exported model folders (models/<name>)')
    parser.add_argument('--trials', type=int, default=100, help='test trials (default 100)')
    parser.add_argument('--malfunction', default='all',
                        help="'all' (each agent in turn), 'none', or a comma list: thumb,index")
    parser.add_argument('--malfunction-at', type=int, default=0, metavar='STEP',
                        help='each malfunction starts at this step, the finger breaking while '
                             'the object moves (default 0: the whole episode, as the paper)')
    parser.add_argument('--workers', type=count_argument(1), default=1,
                        help='processes running trials in parallel (results do not depend on it)')
    parser.add_argument('--json', metavar='FILE', help='write the results as JSON')
    parser.add_argument('--markdown', metavar='FILE', help='write Table I as markdown')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Evaluate every model, print the table, write the files asked for."""
    from magcla_ros.core.evaluation.evaluate import check_request, evaluate_model, table_markdown
    from magcla_ros.core.files.atomic_files import atomic_write_text, output_options_problem
    from magcla_ros.core.learning.policy import PolicyError

    problem = output_options_problem({'--json': args.json, '--markdown': args.markdown})
    if problem:  # before the trials, not after them
        print(f'magcla eval: {problem}', file=sys.stderr)
        return 2
    try:  # every model, before the first one's trials
        for model in args.models:
            check_request(model, args.trials, args.malfunction_at)
    except (PolicyError, ValueError) as error:
        print(f'magcla eval: {error}', file=sys.stderr)
        return 2
    results = []
    for model in args.models:
        bar = None
        if not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(desc=str(model), unit='trial', file=sys.stderr, dynamic_ncols=True)
        try:
            results.append(evaluate_model(model, args.trials, args.malfunction, args.workers,
                                          progress=bar.update if bar is not None else None,
                                          malfunction_at=args.malfunction_at))
        except (PolicyError, ValueError) as error:
            if bar is not None:  # closed first, so the message gets a line of its own
                bar.close()
            print(f'magcla eval: {error}', file=sys.stderr)
            return 2
        if bar is not None:
            bar.close()
    table = table_markdown(results)
    print(table, end='')
    if args.json:
        payload = results[0] if len(results) == 1 else results
        atomic_write_text(args.json, json.dumps(payload, indent=2) + '\n')
    if args.markdown:
        atomic_write_text(args.markdown, table)
    return 0
