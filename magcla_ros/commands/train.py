"""``magcla train``: train one configuration into a run folder, optionally export the policy.

Under ``torchrun`` (``WORLD_SIZE`` set) every process runs this same command as one worker;
this module is the entry ``torchrun`` runs (:func:`main`)::

    torchrun --nproc_per_node 4 -m magcla_ros.commands.train --task block --run-dir runs/b4

From recorded bags (``docs/bags.md``): ``--bags 'bags/*.mcap'`` fills the replay buffer with the
bags' whole episodes and trains on them alone (``--offline``, the default with ``--bags``: no env
episodes; epochs are updates + validation in sim), or together with collected ones
(``--online``). ``--resume`` re-reads the bags listed in run.json and refuses changed files.

Warm start (``docs/training.md``): ``--init-from RUN`` starts a new run whose learner (networks,
targets, Adam states, normalizers) is RUN's last checkpoint instead of a fresh initialization;
counters, replay buffer and seed are the new run's. A source of another task, algorithm,
observation layout or network size is refused.

Fault-aware training (``docs/training.md``): ``--train-faults 0.5`` disables, in half of the
exploration episodes, one finger (``--train-fault-agents``) from a random step on, as the
malfunction tests do; faulted bags (``/fault`` recorded) train the same way.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import pathlib
import signal
import sys
import threading
from typing import Any, Iterator, Sequence

from magcla_ros.core.files.run_files import RUN_FILE

# Command-line flag -> TrainConfig field, for the common overrides.
OVERRIDE_FLAGS: dict[str, str] = {
    'task': 'task', 'algo': 'algo', 'replay': 'replay', 'seed': 'seed',
    'epochs': 'epochs', 'cycles': 'cycles_per_epoch', 'batches': 'batches_per_cycle',
    'episodes': 'episodes_per_cycle', 'batch_size': 'batch_size',
    'validate_every': 'validate_every', 'validation_trials': 'validation_trials',
    'checkpoint_every': 'checkpoint_every', 'buffer_transitions': 'buffer_transitions',
    'device': 'device', 'precision': 'precision', 'threads': 'threads',
    'random_scope': 'random_scope',
    'train_faults': 'train_faults', 'train_fault_agents': 'train_fault_agents',
    'train_fault_last_start': 'train_fault_last_start',
}


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla train``."""
    parser = subparsers.add_parser(
        name, help='train a configuration (MAGCLA/MADDPG/DDPG with SHER/HER)',
        description='Train one configuration into --run-dir: progress.csv, TensorBoard events '
                    'and a checkpoint; --resume continues a killed run exactly; --export '
                    'writes the final policy.')
    parser.add_argument('--task', choices=('block', 'egg', 'egg-xyz', 'toy'),
                        help='task (default: the preset\'s, block)')
    parser.add_argument('--algo', choices=('magcla', 'maddpg', 'ddpg'),
                        help='algorithm (default: magcla)')
    parser.add_argument('--replay', choices=('sher', 'her'), help='replay (default: sher)')
    parser.add_argument('--seed', type=int, help='seed (default: 0)')
    parser.add_argument('--preset', default='paper',
                        help='config/train.yaml preset: paper, paper-4w, short, smoke')
    parser.add_argument('--run-dir', required=True, help='run folder, for example runs/b0')
    parser.add_argument('--resume', action='store_true',
                        help='continue the run in --run-dir from its last checkpoint')
    parser.add_argument('--init-from', metavar='RUN',
                        help='warm start: a new run starting from the learner of this run '
                             'folder (or its checkpoint.safetensors); same task, algorithm '
                             'and network sizes')
    parser.add_argument('--lifeboat', metavar='FILE',
                        help='compact resumable state (a few MB, for committing): written here '
                             'every lifeboat_every epochs, at the end and when stopped; with '
                             '--resume and no checkpoint in --run-dir (a new machine) the run '
                             'goes on from it, refilling its replay buffer')
    parser.add_argument('--export', metavar='DIR',
                        help='write the final policy here, for example models/block-magcla')
    group = parser.add_argument_group('overrides of the preset')
    group.add_argument('--epochs', type=int)
    group.add_argument('--cycles', type=int, help='cycles per epoch')
    group.add_argument('--batches', type=int, help='updates per cycle')
    group.add_argument('--episodes', type=int, help='episodes per cycle and worker')
    group.add_argument('--batch-size', type=int)
    group.add_argument('--validate-every', type=int)
    group.add_argument('--validation-trials', type=int)
    group.add_argument('--checkpoint-every', type=int)
    group.add_argument('--buffer-transitions', type=int)
    group.add_argument('--device', help="'cpu', 'cuda' or 'cuda:N'")
    group.add_argument('--precision', choices=('fp32', 'bf16', 'auto'))
    group.add_argument('--threads', type=int, help='torch intra-op threads')
    group.add_argument('--random-scope', choices=('joint', 'agent'),
                       help='what a random_eps draw replaces: the whole action (joint, default) '
                       'or one agent\'s; --resume keeps the run\'s own')
    group.add_argument('--train-faults', type=float, metavar='P',
                       help='fault-aware training: each exploration episode has, with '
                            'probability P, one agent held open from a random step to its end '
                            '(default 0: healthy training)')
    group.add_argument('--train-fault-agents', metavar='AGENTS',
                       help="agents a training fault disables: 'fingers' (default, all but the "
                            "wrist), 'all', or a list such as thumb,index")
    group.add_argument('--train-fault-last-start', type=int, metavar='STEP',
                       help='fault-aware training: a fault starts at a step uniform in '
                            '[0, STEP] (0: from the first step, as the malfunction tests; '
                            'default: anywhere in the episode)')
    group.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                       help='any TrainConfig field (YAML value), repeatable')
    data = parser.add_argument_group('recorded data (ROS 2 bags)')
    data.add_argument('--bags', action='append', default=[], metavar='GLOB',
                      help="bags, folders or glob patterns ('bags/*.mcap'), repeatable: their "
                           'whole episodes fill the replay buffer first')
    mode = data.add_mutually_exclusive_group()
    mode.add_argument('--offline', dest='online', action='store_false', default=None,
                      help='with --bags: train on the bags alone, no env episodes (default)')
    mode.add_argument('--online', dest='online', action='store_true',
                      help='with --bags: also collect episodes in the env into the same buffer')
    parser.add_argument('--env-threads', type=int,
                        help='threads stepping the hand envs (default: all CPUs)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.set_defaults(run=run)
    return parser


def checkpoint_epoch(run_dir: pathlib.Path) -> int | None:
    """Return the epoch of the run's checkpoint (from its header), None without one."""
    from magcla_ros.core.files.checkpoint import CheckpointError, load_metadata
    from magcla_ros.core.files.run_files import CHECKPOINT_FILE

    try:
        return int(load_metadata(run_dir / CHECKPOINT_FILE)['epoch'])
    except (OSError, CheckpointError, KeyError, TypeError, ValueError):
        return None


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a batch scheduler's preemption): handled as Ctrl-C is."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into :class:`Terminated` while training, in the main thread only.

    Without it SIGTERM kills the process at once: nothing that was flushed is lost either way
    (checkpoints are renamed into place), but the user learns nothing; handled, it goes
    through the Ctrl-C path, which says which checkpoint the run keeps.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def interrupted_state(run_dir: pathlib.Path) -> str:
    """Say what an interrupted run kept: its last checkpoint's epoch, and how to go on."""
    epoch = checkpoint_epoch(run_dir)
    if epoch is None:
        return f'{run_dir} holds no checkpoint yet: the run starts over next time'
    return (f'{run_dir} keeps its checkpoint of epoch {epoch} (the epoch in progress is lost): '
            'the same command with --resume continues from there')


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Collect the TrainConfig overrides of the flags given (``--set`` last)."""
    overrides: dict[str, Any] = {}
    for flag, field in OVERRIDE_FLAGS.items():
        value = getattr(args, flag, None)
        if value is not None:
            overrides[field] = value
    overrides.update(set_overrides(args.set, 'train'))
    return overrides


def resume_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """Return the overrides, plus, on ``--resume``, the run's own ``random_scope``.

    The default scope changed from agent to joint; a run keeps the scope it was started with
    (run.json without the key: agent) unless ``--random-scope`` says otherwise, in which case the
    trainer refuses the change.
    """
    from magcla_ros.core.learning.train_config import LEGACY_DEFAULTS

    overrides = overrides_from_args(args)
    run_file = pathlib.Path(args.run_dir) / RUN_FILE
    if args.resume and run_file.is_file():
        saved = {**LEGACY_DEFAULTS, **(json.loads(run_file.read_text()).get('config') or {})}
        for key in LEGACY_DEFAULTS:
            overrides.setdefault(key, saved[key])
    return overrides


def set_overrides(items: list[str], command: str) -> dict[str, Any]:
    """Parse repeated ``--set KEY=VALUE`` options (values as YAML) into TrainConfig fields."""
    import yaml

    overrides: dict[str, Any] = {}
    for item in items:
        key, separator, text = item.partition('=')
        if not separator or not key.strip():
            raise SystemExit(f'magcla {command}: --set expects KEY=VALUE, got {item!r}')
        overrides[key.strip()] = yaml.safe_load(text)
    return overrides


def recorded_bags(patterns: list[str], run_dir: str, resume: bool
                  ) -> list[pathlib.Path] | None:
    """Return the bags to read: ``--bags``, or on resume the ones run.json lists; None: none.

    On resume without ``--bags`` the run's own list is used, so the bags are re-read (their
    sizes and hashes are checked against run.json by the trainer).
    """
    from magcla_ros.bag.episodes import expand_bag_paths

    if patterns:
        return expand_bag_paths(patterns)
    run_file = pathlib.Path(run_dir) / RUN_FILE
    if resume and run_file.is_file():
        recorded = json.loads(run_file.read_text()).get('recorded')
        if recorded:
            return [pathlib.Path(s['path']) for s in recorded['sources']]
    return None


def load_recorded(paths: list[pathlib.Path], task: str) -> Any:
    """Read the bags into :class:`~.training.recorded.RecordedEpisodes`, print the report."""
    from magcla_ros.bag.episodes import file_fingerprint, read_episodes
    from magcla_ros.core.files.config import ConfigError
    from magcla_ros.core.training.recorded import RecordedEpisodes

    if not paths:
        raise ConfigError('--bags matched no file')
    batch, report = read_episodes(paths, task)
    print(report.text(), file=sys.stderr)
    sources = []
    for path, bag in zip(paths, report.bags):
        if bag.read_error:
            raise ConfigError(f'bag {path}: {bag.read_error}')
        sources.append({**file_fingerprint(path), 'episodes': len(bag.used)})
    if batch.n_episodes == 0:
        raise ConfigError('the bags hold no whole episode (see the report above)')
    return RecordedEpisodes(batch, sources)


def run(args: argparse.Namespace) -> int:
    """Train, print a one-line summary."""
    from magcla_ros.core.files.checkpoint import CheckpointError
    from magcla_ros.core.files.config import ConfigError
    from magcla_ros.core.files.run_files import CHECKPOINT_FILE
    from magcla_ros.core.learning.train_config import load_train_config
    from magcla_ros.core.training.epoch_log import format_profile
    from magcla_ros.core.training.lifeboat import lifeboat_epoch
    from magcla_ros.core.training.loop import train

    if args.env_threads is not None and args.env_threads < 1:
        print(f'magcla train: --env-threads must be at least 1, got {args.env_threads}',
              file=sys.stderr)
        return 2
    run_dir = pathlib.Path(args.run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        print(f'magcla train: --run-dir {run_dir} is a file, not a folder', file=sys.stderr)
        return 2
    boat_epoch = lifeboat_epoch(args.lifeboat) if args.lifeboat else None
    if args.lifeboat and pathlib.Path(args.lifeboat).exists() and boat_epoch is None:
        print(f'magcla train: --lifeboat {args.lifeboat} is not a lifeboat file', file=sys.stderr)
        return 2
    if args.resume and not (run_dir / CHECKPOINT_FILE).is_file() and boat_epoch is not None:
        print(f'magcla train: no checkpoint in {run_dir}: resuming from the lifeboat '
              f'{args.lifeboat} (epoch {boat_epoch}), refilling the replay buffer first',
              file=sys.stderr)
    elif args.resume and not (run_dir / CHECKPOINT_FILE).is_file():
        # Not an error: tools/reproduce.py starts every run with --resume. But a mistyped
        # folder should not start hours of training unnoticed.
        print(f'magcla train: nothing to resume in {run_dir} (no checkpoint): starting a new '
              'run', file=sys.stderr)
    elif args.resume and (epoch := checkpoint_epoch(run_dir)) is not None:
        # Said before the replay buffer loads (a minute for millions of transitions).
        print(f'magcla train: resuming {run_dir} from its checkpoint of epoch {epoch}',
              file=sys.stderr)
    try:
        config = load_train_config(args.preset, resume_overrides(args))
        bags = recorded_bags(args.bags, args.run_dir, args.resume)
        if bags is None and args.online is not None:
            raise ConfigError('--online/--offline go with --bags')
        recorded = load_recorded(bags, config.task) if bags is not None else None
        collect = recorded is None or bool(args.online)
        if args.resume and not args.bags and recorded is not None:
            # Resuming from run.json's bag list: continue the run the way it was started.
            saved = json.loads((pathlib.Path(args.run_dir) / RUN_FILE).read_text())
            collect = bool(saved.get('collect', collect)) if args.online is None else collect
        with sigterm_as_interrupt():
            result = train(config, args.run_dir, resume=args.resume, export_dir=args.export,
                           preset=args.preset, progress_bar=not args.no_progress,
                           env_threads=args.env_threads, recorded=recorded, collect=collect,
                           init_from=args.init_from, lifeboat=args.lifeboat)
    except (ConfigError, CheckpointError) as error:
        print(f'magcla train: {error}', file=sys.stderr)
        return 2
    except KeyboardInterrupt as interrupt:
        terminated = isinstance(interrupt, Terminated)
        print(f'magcla train: {"terminated (SIGTERM)" if terminated else "interrupted"}; '
              f'{interrupted_state(run_dir)}', file=sys.stderr)
        return 128 + signal.SIGTERM if terminated else 130
    validation = ('-' if result.validation_success is None
                  else f'{result.validation_success:.3f}')
    # Rates describe what this process did; a resume with nothing left to train measured none.
    rates = [] if collect else ['offline: no env steps collected']
    if not math.isnan(result.env_steps_per_s):
        rates.append(f'{result.env_steps_per_s:.0f} env steps/s while collecting')
    if not math.isnan(result.updates_per_s):
        rates.append(f'{result.updates_per_s:.1f} updates/s while updating')
    if result.session:  # 'auto' precision is the machine's: say which it was
        threads = result.session['torch_threads']
        rates.append(f'{result.session["precision"]} on {threads} torch thread'
                     + ('s' if threads != 1 else ''))
    if result.timings:
        print(format_profile(result.timings, result.process_time_s))
    print(f'{result.run_dir}: {result.epochs_completed} epochs, {result.env_steps} env steps, '
          f'{result.updates} updates in {result.wall_time_s:.1f} s'
          + (f' ({", ".join(rates)})' if rates else '')
          + f'; validation success {validation}'
          + (f'; exported {result.export_dir}' if result.export_dir else ''))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``magcla train ARGS``: what ``torchrun ... -m magcla_ros.commands.train ARGS`` runs."""
    # Through the CLI's main, so a worker reports errors (a full disk, Ctrl-C) as the command does.
    from magcla_ros.cli import main as magcla

    return magcla(['train', *(sys.argv[1:] if argv is None else argv)])


if __name__ == '__main__':
    sys.exit(main())
