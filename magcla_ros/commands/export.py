"""``magcla export``: the policy of a run's latest checkpoint, while it trains or after."""
from __future__ import annotations

import argparse
import sys
from typing import Any


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla export``."""
    parser = subparsers.add_parser(
        name, help="export the policy of a run's latest checkpoint (a run still training, "
                   'or one stopped early)',
        description="Write the policy of a run's checkpoint as a model folder, the same files "
                    'and manifest the trainer exports at the end of a run, with the epoch '
                    'and the checkpoint\'s SHA-256 in the manifest. The run folder is only '
                    'read: a run that is training goes on undisturbed. The model folder is '
                    'replaced if it holds an earlier export, and refused if it holds anything '
                    'else.')
    parser.add_argument('run_dir', metavar='RUN',
                        help='run folder (runs/<name>) or its checkpoint.safetensors')
    parser.add_argument('model', help='model folder to write, for example models/<name>-e120')
    parser.set_defaults(run=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Export, then say what was exported and how to evaluate it."""
    from magcla_ros.core.files.checkpoint import CheckpointError
    from magcla_ros.core.files.run_files import RUN_FILE
    from magcla_ros.core.learning.policy import export_target_problem, PolicyError
    from magcla_ros.core.training.warm_start import (export_checkpoint_policy,
                                                     init_checkpoint_path, read_init_source)

    checkpoint = init_checkpoint_path(args.run_dir)
    if not checkpoint.is_file():
        print(f'magcla export: {args.run_dir}: '
              + ('no checkpoint yet (a run writes its first at the end of epoch 1)'
                 if (checkpoint.parent / RUN_FILE).is_file()
                 else 'not a run folder (no run.json, no checkpoint.safetensors)'),
              file=sys.stderr)
        return 2
    problem = export_target_problem(args.model)
    if problem:  # before the checkpoint is read
        print(f'magcla export: {problem}', file=sys.stderr)
        return 2
    try:
        source = read_init_source(checkpoint)
        model = export_checkpoint_policy(source, args.model)
    except (CheckpointError, PolicyError) as error:
        print(f'magcla export: {error}', file=sys.stderr)
        return 2
    epochs = (source.run.get('config') or {}).get('epochs')
    validation = source.metadata.get('validation_success')
    print(f'{model}: the policy of {source.checkpoint} at epoch {source.epoch}'
          + (f' of {epochs}' if epochs else '')
          + f' ({source.updates} updates; '
          + ('no validation yet' if validation is None
             else f'latest validation success {validation:.2f}')
          + f'; checkpoint sha256 {source.sha256[:12]})')
    print(f'evaluate it: magcla eval {model} --trials 100 --malfunction all')
    return 0
