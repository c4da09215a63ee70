"""``magcla loop``: collect through the graph, train on every bag so far, export, repeat.

Round ``r`` (0-based), all under ``--work-dir``:

1. collect ``--episodes`` episodes through the ROS 2 graph with the current policy plus
   ``--noise`` (round 0: ``--model``, else an untrained learner) into ``bags/``, on training
   seeds drawn for the round (:func:`round_seed`);
2. train a fresh run on *all* bags in ``bags/`` (offline: the replay buffer holds only recorded
   episodes; validation runs the deterministic policy in sim), ``runs/round<r>/``;
3. export ``models/round<r>/``: the policy of the next round's collection.

``loop.csv`` gets one row per round: recorded episodes so far, the success rate of the round's
(noisy) collected episodes, their mean final rotation error, the trained policy's validation
success, and the times. Training options are ``magcla train``'s preset and ``--set``.
"""
from __future__ import annotations

import argparse
import csv
import io
import pathlib
import sys
import time
from typing import Any

import numpy as np

LOOP_FIELDS = ('round', 'bag_episodes', 'collect_success', 'collect_rotation_error_deg',
               'validation_success', 'collect_s', 'train_s', 'model')


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla loop``."""
    from magcla_ros.commands.collect import add_collect_arguments

    parser = subparsers.add_parser(
        name, help='iterate: collect through the graph, train on all bags, export',
        description='Rounds of: collect --episodes with the current policy plus --noise '
                    'through the ROS 2 graph, train on every bag so far, export the policy.')
    parser.add_argument('--rounds', type=int, default=3)
    parser.add_argument('--work-dir', required=True,
                        help='folder for bags/, runs/, models/ and loop.csv')
    add_collect_arguments(parser)
    parser.add_argument('--preset', default='smoke', help='train preset (config/train.yaml)')
    parser.add_argument('--epochs', type=int, help='training epochs per round')
    parser.add_argument('--cycles', type=int, help='cycles per epoch')
    parser.add_argument('--batches', type=int, help='updates per cycle')
    parser.add_argument('--validation-trials', type=int)
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='any TrainConfig field (YAML value), repeatable')
    parser.add_argument('--train-seed', type=int, default=0, help='seed of every training run')
    parser.set_defaults(run=run)
    return parser


def round_seed(loop_seed: int, round_index: int, episodes: int) -> int:
    """First env seed of a round's collection: a training seed, different every round."""
    from magcla_ros.core.evaluate import TRAINING_SEED_SPACE

    state = np.random.SeedSequence((loop_seed, 7, round_index)).generate_state(1, np.uint64)
    return int(state[0] % (TRAINING_SEED_SPACE - episodes))


def _train_overrides(args: argparse.Namespace, task: str) -> dict[str, Any]:
    from magcla_ros.commands.train import set_overrides

    overrides: dict[str, Any] = {'task': task, 'seed': args.train_seed, 'algo': args.algo}
    for flag, field in (('epochs', 'epochs'), ('cycles', 'cycles_per_epoch'),
                        ('batches', 'batches_per_cycle'),
                        ('validation_trials', 'validation_trials')):
        if getattr(args, flag) is not None:
            overrides[field] = getattr(args, flag)
    overrides.update(set_overrides(args.set, 'loop'))
    return overrides


def _append_row(path: pathlib.Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with open(path, 'a', newline='') as stream:
        writer = csv.DictWriter(stream, fieldnames=LOOP_FIELDS, lineterminator='\n')
        if new:
            writer.writeheader()
        writer.writerow(row)


def run(args: argparse.Namespace) -> int:
    """Run the rounds; print one line per round and the table."""
    from magcla_ros.bag.report import rotation_error_degrees
    from magcla_ros.commands.collect import collect, options_from_args
    from magcla_ros.commands.train import load_recorded
    from magcla_ros.core.checkpoint import CheckpointError
    from magcla_ros.core.config import ConfigError
    from magcla_ros.core.policy import PolicyError, read_manifest
    from magcla_ros.core.train_config import load_train_config
    from magcla_ros.core.trainer import train

    work = pathlib.Path(args.work_dir)
    bags, runs, models = work / 'bags', work / 'runs', work / 'models'
    table = work / 'loop.csv'
    if table.exists() or any(runs.glob('round*')):
        print(f'magcla loop: {work} already holds a loop; choose a new --work-dir',
              file=sys.stderr)
        return 2
    model = args.model
    try:
        task = args.task or (read_manifest(model)['task'] if model else 'block')
        loop_seed = args.seed if args.seed is not None else 0
        overrides = _train_overrides(args, task)
        load_train_config(args.preset, overrides)  # a bad option fails before any round
        for round_index in range(args.rounds):
            options = options_from_args(args)
            options.model, options.task, options.bag_dir = model, task, str(bags)
            options.seed = round_seed(loop_seed, round_index, args.episodes)
            collected = collect(options, output=io.StringIO() if args.quiet else sys.stdout)
            used = collected.report.used
            errors = [rotation_error_degrees(r.obs[-1, 54:61], r.goal) for r in used]
            print(f'round {round_index}: collected {len(collected.episodes)} episodes in '
                  f'{collected.wall_time_s:.0f} s, success {collected.success_rate:.2f}, '
                  f'{len(used)} whole in {collected.bag.name}', flush=True)
            recorded = load_recorded(sorted(bags.glob('*.mcap')), task)
            started = time.perf_counter()
            config = load_train_config(args.preset, overrides)
            result = train(config, runs / f'round{round_index}',
                           export_dir=models / f'round{round_index}', preset=args.preset,
                           progress_bar=not args.quiet, recorded=recorded, collect=False)
            train_s = time.perf_counter() - started
            model = str(result.export_dir)
            row = {
                'round': round_index, 'bag_episodes': recorded.episodes.n_episodes,
                'collect_success': f'{collected.success_rate:.3f}',
                'collect_rotation_error_deg': f'{np.mean(errors):.1f}' if errors else '',
                'validation_success': '' if result.validation_success is None
                else f'{result.validation_success:.3f}',
                'collect_s': f'{collected.wall_time_s:.0f}', 'train_s': f'{train_s:.0f}',
                'model': model,
            }
            _append_row(table, row)
            print(f'round {round_index}: trained on {row["bag_episodes"]} recorded episodes '
                  f'({result.updates} updates, {train_s:.0f} s), validation success '
                  f'{row["validation_success"] or "-"} -> {model}', flush=True)
    except (ConfigError, CheckpointError, PolicyError) as error:
        print(f'magcla loop: {error}', file=sys.stderr)
        return 2
    print(table.read_text(), end='')
    return 0
