"""``magcla loop``: collect through the graph, train on every bag so far, export, test, repeat.

Round ``r`` (0-based), all under ``--work-dir``:

1. collect ``--episodes`` episodes through the ROS 2 graph with the current policy plus
   ``--noise`` into ``bags/``, on training seeds drawn for the round (:func:`round_seed`). The
   current policy of round 0 is ``--init-run``'s (exported to ``models/init``), else
   ``--model``, else an untrained learner; of round ``r > 0`` round ``r - 1``'s;
2. train a new run on *all* bags in ``bags/`` (offline: the replay buffer holds only recorded
   episodes; validation runs the deterministic policy in sim), ``runs/round<r>/``, starting
   from (:func:`start_of_round`):

   - ``--continue`` (the default with ``--init-run``): round 0 from ``--init-run``'s
     checkpoint (from scratch without it), round ``r > 0`` from round ``r - 1``'s final
     checkpoint: the learner goes on learning round after round (a warm start, see
     :mod:`magcla_ros.core.training.warm_start`); round ``r`` trains with seed
     ``--train-seed + r``;
   - ``--fresh`` (the default without ``--init-run``): every round from the same point:
     ``--init-run``'s checkpoint, or from scratch; every round with seed ``--train-seed``;

3. export ``models/round<r>/``: the policy of the next round's collection;
4. with ``--test-trials N`` (default 100, 0: off) evaluate it in this process on the fixed
   test set (the first N trials, deterministic, healthy hand;
   :func:`~magcla_ros.core.evaluation.evaluate.run_test_set`).

``--init-run RUN`` first copies RUN's checkpoint and run.json to ``runs/init/`` (read once, so
a run still training there is no problem; ``snapshot.json`` says from where and when) and
exports its policy to ``models/init``; with a test set its score is the first row of
``loop.csv`` (``round`` = ``init``). The task, algorithm, replay, network sizes and
normalizer clipping of the rounds' training are the source's (a warm start needs them equal).

``--resume`` goes on with a loop that was stopped or killed, with the settings it was started
with (``loop.json``; only ``--rounds``, ``--quiet`` and ``--domain-id`` may be given anew, so
``--rounds`` can also extend a finished loop): rounds with a row in ``loop.csv`` are done; a
round whose collection had finished (``loop.json`` names its bag) is not collected again and
its training resumes from the run's last checkpoint; a bag in ``bags/`` that no finished
collection wrote and that was not there when the loop started (a killed collection's) is moved
to ``bags/incomplete/``, kept but not trained on, and the round is collected again.

``loop.csv`` gets one row per round: recorded episodes so far, the success rate of the round's
(noisy) collected episodes, their mean final rotation error, the trained policy's validation
success, its test success and mean final rotation error, the times, where training started
from and the exported model. Training options are ``magcla train``'s preset and ``--set``.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np

from magcla_ros.commands.common_args import add_start_domain_argument, count_argument

LOOP_FIELDS = ('round', 'bag_episodes', 'collect_success', 'collect_rotation_error_deg',
               'validation_success', 'test_success', 'test_mean_final_rotation_error_deg',
               'collect_s', 'train_s', 'test_s', 'started_from', 'model')
SCRATCH = 'scratch'
"""``started_from`` of a round trained from a fresh initialization."""
LOOP_STATE = 'loop.json'
"""The loop's settings, the bags it started with and each finished collection (``--resume``)."""
ANEW_ON_RESUME = ('work_dir', 'resume', 'rounds', 'quiet', 'domain_id')
"""The options a resumed loop takes from its command line; the rest come from loop.json."""
INCOMPLETE = 'incomplete'
"""Folder under ``bags/`` for the bags of killed collections."""


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla loop``."""
    from magcla_ros.commands.collect import add_collect_arguments
    from magcla_ros.core.evaluation.evaluate import DEFAULT_TEST_TRIALS

    parser = subparsers.add_parser(
        name, help='iterate: collect through the graph, train on all bags, export, test',
        description='Rounds of: collect --episodes with the current policy plus --noise '
                    'through the ROS 2 graph, train on every bag so far (continuing from the '
                    'previous round with --continue), export the policy, evaluate it on the '
                    'fixed test set.')
    parser.add_argument('--rounds', type=count_argument(1), default=3)
    parser.add_argument('--work-dir', required=True,
                        help='folder for bags/, runs/, models/ and loop.csv')
    add_collect_arguments(parser)
    add_start_domain_argument(parser)
    parser.add_argument('--init-run', metavar='RUN_DIR',
                        help='start from this training run: round 0 collects with its policy '
                             'and trains from its checkpoint (its task, algorithm and network '
                             'sizes); excludes --model')
    start = parser.add_mutually_exclusive_group()
    start.add_argument('--continue', dest='continue_rounds', action='store_true', default=None,
                       help='round r > 0 trains from round r-1\'s final checkpoint (default '
                            'with --init-run)')
    start.add_argument('--fresh', dest='continue_rounds', action='store_false',
                       help='every round trains from the same start: --init-run\'s checkpoint, '
                            'else from scratch (default without --init-run)')
    parser.add_argument('--test-trials', type=count_argument(0), default=DEFAULT_TEST_TRIALS,
                        help='evaluate every exported policy on this many trials of the fixed '
                             'test set, healthy hand (0: no test)')
    parser.add_argument('--preset', default='smoke', help='train preset (config/train.yaml)')
    parser.add_argument('--epochs', type=int, help='training epochs per round')
    parser.add_argument('--cycles', type=int, help='cycles per epoch')
    parser.add_argument('--batches', type=int, help='updates per cycle')
    parser.add_argument('--validation-trials', type=int)
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='any TrainConfig field (YAML value), repeatable')
    parser.add_argument('--train-seed', type=int, default=0,
                        help='seed of the training runs (--continue: round r uses this + r)')
    parser.add_argument('--resume', action='store_true',
                        help='go on with the loop in --work-dir with its own settings '
                             '(loop.json); --rounds may extend it')
    parser.set_defaults(run=run)
    return parser


def round_seed(loop_seed: int, round_index: int, episodes: int) -> int:
    """First env seed of a round's collection: a training seed, different every round."""
    from magcla_ros.core.evaluation.evaluate import TRAINING_SEED_SPACE

    state = np.random.SeedSequence((loop_seed, 7, round_index)).generate_state(1, np.uint64)
    return int(state[0] % (TRAINING_SEED_SPACE - episodes))


def start_of_round(round_index: int, continue_rounds: bool, init: pathlib.Path | None,
                   runs: pathlib.Path) -> pathlib.Path | None:
    """Return the run folder round ``round_index`` trains from; None: from scratch."""
    if continue_rounds and round_index > 0:
        return runs / f'round{round_index - 1}'
    return init


def snapshot_run(source: str | pathlib.Path, destination: pathlib.Path) -> Any:
    """Copy a run's checkpoint (read once) and run.json to ``destination``; return it read.

    The source may go on training (its checkpoint is replaced atomically every epoch): the
    copy is one complete version, and the rounds and ``models/init`` all use that one.
    """
    from magcla_ros.core.files.atomic_files import atomic_write_bytes, atomic_write_json
    from magcla_ros.core.files.checkpoint import CheckpointError
    from magcla_ros.core.files.run_files import CHECKPOINT_FILE, RUN_FILE
    from magcla_ros.core.training.warm_start import (init_checkpoint_path, read_init_source,
                                                     SNAPSHOT_FILE)

    checkpoint = init_checkpoint_path(source)
    try:
        data = checkpoint.read_bytes()
        run_text = (checkpoint.parent / RUN_FILE).read_text()
    except OSError as error:
        raise CheckpointError(f'--init-run {source}: {error}') from error
    atomic_write_bytes(destination / CHECKPOINT_FILE, data)
    atomic_write_bytes(destination / RUN_FILE, run_text.encode())
    init = read_init_source(destination)
    atomic_write_json(destination / SNAPSHOT_FILE, {
        'source': str(checkpoint.resolve()), 'sha256': init.sha256, 'epoch': init.epoch,
        'copied': time.strftime('%Y-%m-%d %H:%M:%S %Z')})
    return init


def _train_overrides(args: argparse.Namespace, task: str, init: Any) -> dict[str, Any]:
    from magcla_ros.commands.train import set_overrides
    from magcla_ros.core.training.warm_start import INIT_STRUCTURE

    overrides: dict[str, Any] = {'task': task, 'seed': args.train_seed, 'algo': args.algo}
    if init is not None:
        # What the source's weights mean; --set may still change it (the trainer refuses then).
        source = init.run.get('config') or {}
        overrides.update({key: source[key] for key in INIT_STRUCTURE if key in source})
        overrides['replay'] = init.run.get('replay', source.get('replay', 'sher'))
    for flag, field in (('epochs', 'epochs'), ('cycles', 'cycles_per_epoch'),
                        ('batches', 'batches_per_cycle'),
                        ('validation_trials', 'validation_trials')):
        if getattr(args, flag) is not None:
            overrides[field] = getattr(args, flag)
    overrides.update(set_overrides(args.set, 'loop'))
    return overrides


def evaluate_on_test_set(model: str | pathlib.Path, trials: int) -> dict[str, str]:
    """Evaluate an exported policy on the test set; loop.csv's test columns."""
    from magcla_ros.bag.report import rotation_error_degrees
    from magcla_ros.core.evaluation.evaluate import run_test_set

    if trials <= 0:
        return {'test_success': '', 'test_mean_final_rotation_error_deg': '', 'test_s': ''}
    started = time.perf_counter()
    results = run_test_set(model, trials)
    errors = [rotation_error_degrees(r.final_achieved_goal, r.final_desired_goal)
              for r in results]
    return {'test_success': f'{np.mean([r.success for r in results]):.3f}',
            'test_mean_final_rotation_error_deg': f'{np.mean(errors):.1f}',
            'test_s': f'{time.perf_counter() - started:.0f}'}


def _append_row(path: pathlib.Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with open(path, 'a', newline='') as stream:
        writer = csv.DictWriter(stream, fieldnames=LOOP_FIELDS, lineterminator='\n')
        if new:
            writer.writeheader()
        writer.writerow(row)


def loop_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Return the options that define a loop (what ``--resume`` keeps), JSON values only."""
    return {key: value for key, value in sorted(vars(args).items())
            if key not in ANEW_ON_RESUME
            and isinstance(value, (str, int, float, bool, list, type(None)))}


def _loop_defaults() -> dict[str, Any]:
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(), 'loop')
    return loop_settings(parser.parse_args(['loop', '--work-dir', '.']))


def resumed_args(args: argparse.Namespace, saved: dict[str, Any]) -> argparse.Namespace:
    """``args`` with the saved loop's settings; ValueError if the command line changes one."""
    defaults = _loop_defaults()
    for key, value in loop_settings(args).items():
        if key in saved and value != saved[key] and value != defaults.get(key):
            raise ValueError(f'--{key.replace("_", "-")} {value!r}: a resumed loop keeps the '
                             f'settings it was started with ({saved[key]!r}); leave it out')
    resumed = argparse.Namespace(**vars(args))
    for key, value in saved.items():
        setattr(resumed, key, value)
    return resumed


def set_aside_incomplete_bags(bags: pathlib.Path, state: dict[str, Any]) -> list[pathlib.Path]:
    """Move the bags of killed collections to ``bags/incomplete/``; return their new paths."""
    known = set(state['bags_at_start']) | {r['bag'] for r in state['collected'].values()}
    moved = []
    for bag in sorted(bags.glob('*.mcap')):
        if bag.name not in known:
            target = bags / INCOMPLETE / bag.name
            target.parent.mkdir(parents=True, exist_ok=True)
            bag.replace(target)
            moved.append(target)
    return moved


def _read_rows(path: pathlib.Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline='') as stream:
        return list(csv.DictReader(stream))


def _say_test(name: str, row: dict[str, Any], trials: int) -> None:
    if row['test_success']:
        print(f'{name}: test success {row["test_success"]} on {trials} trials, mean final '
              f'rotation error {row["test_mean_final_rotation_error_deg"]} deg '
              f'({row["test_s"]} s)', flush=True)


def run(args: argparse.Namespace) -> int:
    """Run the rounds; print one line per round and the table."""
    from magcla_ros.bag.report import rotation_error_degrees
    from magcla_ros.commands.collect import collect, options_from_args
    from magcla_ros.commands.train import load_recorded
    from magcla_ros.core.files.atomic_files import atomic_write_json
    from magcla_ros.core.files.checkpoint import CheckpointError
    from magcla_ros.core.files.config import ConfigError
    from magcla_ros.core.files.run_files import CHECKPOINT_FILE
    from magcla_ros.core.learning.policy import PolicyError, read_manifest
    from magcla_ros.core.learning.train_config import load_train_config
    from magcla_ros.core.training.loop import train
    from magcla_ros.core.training.warm_start import (check_init_source, export_checkpoint_policy,
                                                     read_init_source)

    work = pathlib.Path(args.work_dir)
    bags, runs, models = work / 'bags', work / 'runs', work / 'models'
    table, state_path = work / 'loop.csv', work / LOOP_STATE
    if args.resume:
        if not state_path.exists():
            print(f'magcla loop: nothing to resume in {work} (no {LOOP_STATE})',
                  file=sys.stderr)
            return 2
        state = json.loads(state_path.read_text())
        try:
            args = resumed_args(args, state['settings'])
        except ValueError as error:
            print(f'magcla loop: {error}', file=sys.stderr)
            return 2
    elif (state_path.exists() or table.exists() or any(runs.glob('round*'))
          or (runs / 'init').exists()):
        print(f'magcla loop: {work} already holds a loop; go on with it with --resume or '
              'choose a new --work-dir', file=sys.stderr)
        return 2
    else:
        state = {'settings': loop_settings(args),
                 'bags_at_start': sorted(b.name for b in bags.glob('*.mcap')), 'collected': {}}
    if args.init_run and args.model:
        print('magcla loop: --init-run and --model exclude each other (round 0 collects with '
              "the init run's policy)", file=sys.stderr)
        return 2
    continue_rounds = (args.continue_rounds if args.continue_rounds is not None
                       else args.init_run is not None)
    model = args.model
    try:
        init, init_dir = None, None
        rows = _read_rows(table)
        done = {int(r['round']): r for r in rows if r['round'] != 'init'}
        if args.init_run:
            init_dir = runs / 'init'
            # Resumed: the snapshot taken at the start (the source may have trained on since).
            snapshot_taken = args.resume and (init_dir / CHECKPOINT_FILE).exists()
            init = read_init_source(init_dir if snapshot_taken else args.init_run)
            if args.task and args.task != init.run.get('task'):
                raise ConfigError(f'--task {args.task}: the init run is a '
                                  f'{init.run.get("task")} run')
        task = args.task or (init.run.get('task') if init is not None else
                             read_manifest(model)['task'] if model else 'block')
        loop_seed = args.seed if args.seed is not None else 0
        overrides = _train_overrides(args, task, init)
        config = load_train_config(args.preset, overrides)  # bad options fail before any round
        if init is not None:
            check_init_source(init, config)
        # Every option is valid: from here on the work dir holds this loop (--resume).
        if not args.resume:
            atomic_write_json(state_path, state)
        if init is not None:
            if not snapshot_taken:
                init = snapshot_run(args.init_run, init_dir)
                check_init_source(init, config)
            model = str(export_checkpoint_policy(init, models / 'init'))
            print(f'init: {args.init_run} at epoch {init.epoch} ({init.updates} updates, '
                  f'sha256 {init.sha256[:12]}) -> {init_dir}, {model}', flush=True)
        if args.resume:
            moved = set_aside_incomplete_bags(bags, state)
            print(f'resuming {work}: {len(done)} round(s) done'
                  + ''.join(f'; {b.name} (a killed collection\'s) moved to {b.parent}'
                            for b in moved), flush=True)
        if init is not None and not any(r['round'] == 'init' for r in rows):
            row = {'round': 'init', 'bag_episodes': 0, 'collect_s': '', 'train_s': '',
                   'started_from': init.manifest().get('copied_from') or str(init.checkpoint),
                   'model': model, **evaluate_on_test_set(model, args.test_trials)}
            _append_row(table, row)
            _say_test('init', row, args.test_trials)
        for round_index in range(args.rounds):
            if round_index in done:
                model = done[round_index]['model']
                continue
            collected = state['collected'].get(str(round_index))
            if collected is None:
                options = options_from_args(args)
                options.model, options.task, options.bag_dir = model, task, str(bags)
                options.seed = round_seed(loop_seed, round_index, args.episodes)
                result = collect(options, output=io.StringIO() if args.quiet else sys.stdout)
                used = result.report.used
                errors = [rotation_error_degrees(r.obs[-1, 54:61], r.goal) for r in used]
                collected = {'bag': result.bag.name, 'episodes': len(result.episodes),
                             'used': len(used), 'success': result.success_rate,
                             'rotation_error_deg': float(np.mean(errors)) if errors else None,
                             'wall_time_s': result.wall_time_s}
                # From here on a killed loop trains this round on this bag when resumed.
                state['collected'][str(round_index)] = collected
                atomic_write_json(state_path, state)
                print(f'round {round_index}: collected {collected["episodes"]} episodes in '
                      f'{collected["wall_time_s"]:.0f} s, success {collected["success"]:.2f}, '
                      f'{collected["used"]} whole in {collected["bag"]}', flush=True)
            else:
                print(f'round {round_index}: collected before ({collected["bag"]}); '
                      'training it', flush=True)
            recorded = load_recorded(sorted(bags.glob('*.mcap')), task)
            start = start_of_round(round_index, continue_rounds, init_dir, runs)
            seed = args.train_seed + round_index if continue_rounds else args.train_seed
            started = time.perf_counter()
            config = load_train_config(args.preset, {**overrides, 'seed': seed})
            run_dir = runs / f'round{round_index}'
            result = train(config, run_dir, resume=run_dir.exists(),
                           export_dir=models / f'round{round_index}', preset=args.preset,
                           progress_bar=not args.quiet, recorded=recorded, collect=False,
                           init_from=start)
            train_s = time.perf_counter() - started
            model = str(result.export_dir)
            error = collected['rotation_error_deg']
            row = {
                'round': round_index, 'bag_episodes': recorded.episodes.n_episodes,
                'collect_success': f'{collected["success"]:.3f}',
                'collect_rotation_error_deg': '' if error is None else f'{error:.1f}',
                'validation_success': '' if result.validation_success is None
                else f'{result.validation_success:.3f}',
                'collect_s': f'{collected["wall_time_s"]:.0f}', 'train_s': f'{train_s:.0f}',
                'started_from': SCRATCH if start is None else str(start / CHECKPOINT_FILE),
                'model': model,
            }
            print(f'round {round_index}: trained on {row["bag_episodes"]} recorded episodes '
                  f'from {row["started_from"]} ({result.updates} updates, {train_s:.0f} s), '
                  f'validation success {row["validation_success"] or "-"} -> {model}',
                  flush=True)
            row.update(evaluate_on_test_set(model, args.test_trials))
            _say_test(f'round {round_index}', row, args.test_trials)
            _append_row(table, row)
    except (ConfigError, CheckpointError, PolicyError) as error:
        print(f'magcla loop: {error}', file=sys.stderr)
        return 2
    if table.exists():
        print(table.read_text(), end='')
    return 0
