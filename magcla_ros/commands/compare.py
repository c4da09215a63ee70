"""``magcla compare``: significance of the differences between evaluated configurations.

Reads the JSON files ``magcla eval --json`` writes and prints the paper's Table II: N-1
chi-squared two-tailed p-values between every pair of configurations of a task, for
generalizability (test-set successes vs failures) and adaptability (the average finger
performance reduction as a proportion of the trials); see ``magcla_ros.core.evaluation.stats``.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla compare``."""
    parser = subparsers.add_parser(
        name, help='N-1 chi-squared tests between evaluated configurations (Table II)',
        description='Table II from `magcla eval --json` outputs: p-values between every pair '
                    'of configurations (labelled algorithm+replay from the manifests). Several '
                    'models of one configuration: the one with the best test success rate '
                    'counts, as in the paper, unless --per-seed or --per-model.')
    parser.add_argument('results', nargs='+', help='eval JSON files')
    rows = parser.add_mutually_exclusive_group()
    rows.add_argument('--per-seed', dest='by', action='store_const', const='seed',
                      default='configuration',
                      help='a row per seed of a configuration, not its best seed')
    rows.add_argument('--per-model', dest='by', action='store_const', const='model',
                      help='a row per model, labelled with its path: variants of one '
                           'configuration, such as an ablation')
    parser.add_argument('--json', metavar='FILE', help='write the p-values as JSON')
    parser.add_argument('--markdown', metavar='FILE', help='write the table as markdown')
    parser.set_defaults(run=run)
    return parser


def load_results(paths: list[str]) -> list[dict[str, Any]]:
    """Every evaluation result in the files (a file holds one result or a list)."""
    from magcla_ros.core.evaluation.evaluate import EVAL_FORMAT

    results = []
    for path in paths:
        try:
            with open(path) as stream:
                data = json.load(stream)
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f'{path}: cannot read eval results: {error}') from None
        for result in data if isinstance(data, list) else [data]:
            if not isinstance(result, dict) or result.get('format') != EVAL_FORMAT:
                raise ValueError(f'{path}: not a `magcla eval --json` output')
            problem = _eval_result_problem(result)
            if problem:
                raise ValueError(f'{path}: a damaged `magcla eval --json` output: {problem}')
            results.append(result)
    return results


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _eval_result_problem(result: dict[str, Any]) -> str | None:
    """Say what the tests read from one result and is missing or ill-typed, or None."""
    for key in ('label', 'task'):
        if not isinstance(result.get(key), str):
            return f'{key!r} is not a string'
    malfunctions = result.get('malfunctions')
    if not isinstance(malfunctions, dict) or not isinstance(malfunctions.get('none'), dict):
        return "no 'malfunctions' with a 'none' (healthy) entry"
    healthy = malfunctions['none']
    for key in ('successes', 'trials'):
        if not isinstance(healthy.get(key), int) or isinstance(healthy.get(key), bool):
            return f'malfunctions.none.{key} is not an integer'
    if not 0 <= healthy['successes'] <= healthy['trials'] or healthy['trials'] < 1:
        return (f"malfunctions.none: {healthy['successes']} successes of "
                f"{healthy['trials']} trials")
    if not _is_number(healthy.get('sr')):
        return 'malfunctions.none.sr is not a number'
    rd = result.get('average_rd')
    if rd is not None and not _is_number(rd):
        return 'average_rd is neither a number nor null'
    return None


def run(args: argparse.Namespace) -> int:
    """Print Table II; write the files asked for."""
    from magcla_ros.core.evaluation.stats import pairwise_p_values, select_configurations
    from magcla_ros.core.evaluation.stats import table_ii_markdown
    from magcla_ros.core.files.atomic_files import atomic_write_text, output_options_problem

    problem = output_options_problem({'--json': args.json, '--markdown': args.markdown})
    if problem:
        print(f'magcla compare: {problem}', file=sys.stderr)
        return 2
    try:
        results = load_results(args.results)
        rows = select_configurations(results, args.by)
    except ValueError as error:
        print(f'magcla compare: {error}', file=sys.stderr)
        return 2
    alone = [task for task, configurations in rows.items() if len(configurations) < 2]
    for task in alone:
        collapsed = sum(result['task'] == task for result in results) > 1
        hint = (' (the results of one configuration count once, the best of them; --per-seed or '
                '--per-model compares them)' if collapsed else '')
        print(f'magcla compare: nothing to compare on {task}: one row only{hint}',
              file=sys.stderr)
    if len(alone) == len(rows):
        return 2
    table = table_ii_markdown(rows, args.by)
    print(table, end='')
    if args.json:
        out = {}
        for task, configurations in rows.items():
            p_values = pairwise_p_values(configurations)
            out[task] = {kind: [{'a': a, 'b': b, 'p': p} for (a, b), p in pairs.items()]
                         for kind, pairs in p_values.items()}
        atomic_write_text(args.json, json.dumps(out, indent=2) + '\n')
    if args.markdown:
        atomic_write_text(args.markdown, table)
    return 0
