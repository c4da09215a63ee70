"""``magcla collect``: run the graph with exploring agents and record the episodes to a bag.

The graph is exactly ``magcla launch``'s (:func:`~magcla_ros.commands.launch.graph_specs`), in
lockstep, with every agent adding Gaussian noise (``--noise``, the agent_node parameter) to its
actor's output. The bag holds each step's state, goal, episode status (seed, success, faults
applied at that step, stale agents) and every finger's *effective* action: what
``magcla train --bags`` learns from (:mod:`magcla_ros.bag.episodes`).

Without ``--model`` a freshly initialized learner of ``--algo`` for ``--task`` is exported into
a temporary folder and used: its actors are random networks, so with the noise it explores
about the way the trainer's first cycles do (without their ``random_eps`` uniform actions).

Episode seeds: episode ``i`` uses ``--seed + i`` (the simulator's scheme). They must lie in the
training range ``[0, 2**30)``, so recorded data never overlaps the validation and test sets;
the default is a random training seed (printed). The noise seed of agent ``k`` is ``seed + k``.
A small ``<bag>.collect.json`` next to the bag says how it was made (model, noise, seeds):
the recorder does not store that in the bag.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import io
import json
import pathlib
import secrets
import sys
import tempfile
import time
from typing import Any, IO

from magcla_ros.commands.common_args import (add_fault_arguments, add_start_domain_argument,
                                             count_argument)
from magcla_ros.nodes.parameter_checks import MODES

DEFAULT_AGENT_TIMEOUT = 2.0
"""Seconds per step before a slow agent is held open (a busy machine is not a malfunction)."""


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla collect``."""
    parser = subparsers.add_parser(
        name, help='run the graph with exploring agents and record the episodes to a bag',
        description='Run sim_node, the agents of --model (plus --noise), fault_node and '
                    'recorder_node in lockstep for --episodes episodes on training seeds; '
                    'print what the bag holds for training.')
    add_collect_arguments(parser)
    # Not shared with `magcla loop`, whose bags always go to <work-dir>/bags.
    parser.add_argument('--bag-dir', default='bags', help='where the bag goes')
    add_start_domain_argument(parser)
    parser.set_defaults(run=run)
    return parser


def add_collect_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options ``magcla collect`` and ``magcla loop`` share."""
    parser.add_argument('--model', help='exported model folder (default: an untrained '
                                        'learner of --algo, exported to a temporary folder)')
    parser.add_argument('--task', default=None, help="task (default: the model's, else block)")
    parser.add_argument('--algo', default='magcla', choices=('magcla', 'maddpg', 'ddpg'),
                        help='algorithm of the untrained learner when there is no --model')
    parser.add_argument('--episodes', type=count_argument(1), default=10,
                        help='episodes to record')
    parser.add_argument('--noise', type=float, default=0.2,
                        help='std of the Gaussian exploration noise of every agent')
    parser.add_argument('--seed', type=int,
                        help='env seed of the first episode, in [0, 2**30) (default: random)')
    add_fault_arguments(parser)
    parser.add_argument('--mode', choices=MODES, default='lockstep')
    parser.add_argument('--agent-timeout', type=float, default=DEFAULT_AGENT_TIMEOUT,
                        help='seconds the simulator waits for an agent per step')
    parser.add_argument('--quiet', action='store_true', help="do not show the nodes' output")


@dataclasses.dataclass
class CollectOptions:
    """What :func:`collect` runs."""

    episodes: int
    noise: float = 0.2
    model: str | None = None
    task: str | None = None
    algo: str = 'magcla'
    bag_dir: str = 'bags'
    seed: int | None = None
    faults: str | None = None
    fault_schedule: str | None = None
    mode: str = 'lockstep'
    agent_timeout: float = DEFAULT_AGENT_TIMEOUT
    domain_id: int | None = None


@dataclasses.dataclass
class CollectResult:
    """What a collection run did."""

    bag: pathlib.Path
    seed: int
    sim_exit_code: int | None
    episodes: list[dict[str, Any]]
    """The simulator's per-episode results (seed, success, faults, stale agents)."""
    report: Any
    """The bag's :class:`~magcla_ros.bag.records.BagReport`."""
    wall_time_s: float

    @property
    def success_rate(self) -> float:
        """Share of the recorded episodes that succeeded (noisy actions)."""
        if not self.episodes:
            return float('nan')
        return sum(bool(e['success']) for e in self.episodes) / len(self.episodes)


def export_untrained_model(directory: pathlib.Path, task: str, algo: str, seed: int
                           ) -> pathlib.Path:
    """Export a freshly initialized learner of ``algo`` for ``task`` (a random policy)."""
    import torch

    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.observation import GOAL_DIM, OBS_DIM
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.core.learning.layout import ObservationLayout
    from magcla_ros.core.learning.learner import MultiAgentDDPG
    from magcla_ros.core.learning.policy import export_policy
    from magcla_ros.core.learning.train_config import load_train_config

    config = load_train_config('paper', {'task': task, 'algo': algo, 'seed': seed,
                                         'device': 'cpu'})
    torch.manual_seed(seed)
    layout = ObservationLayout(partition_from_model(load_hand_model(task)), algo, OBS_DIM,
                               GOAL_DIM)
    learner = MultiAgentDDPG(layout, config, device='cpu')
    return export_policy(learner, directory, {'task': task, 'replay': config.replay,
                                              'seed': seed, 'untrained': True})


def check_training_seeds(seed: int, episodes: int) -> None:
    """Refuse seeds outside the training range (they would be validation or test episodes)."""
    from magcla_ros.core.evaluation.evaluate import TRAINING_SEED_SPACE
    from magcla_ros.core.files.config import ConfigError

    if seed < 0 or seed + episodes > TRAINING_SEED_SPACE:
        raise ConfigError(f'--seed {seed}: episodes {seed}..{seed + episodes - 1} leave the '
                          f'training seeds [0, {TRAINING_SEED_SPACE}) (validation and test '
                          'episodes must never be training data)')


def collect(options: CollectOptions, output: IO[str] | None = None) -> CollectResult:
    """Run the graph for ``options.episodes`` exploring episodes; return the bag and results.

    Raises ``ConfigError`` / ``PolicyError`` for a bad model or options.
    """
    from magcla_ros.bag.episodes import read_bag
    from magcla_ros.commands.launch import (
        free_graph_domain, graph_specs, GraphOptions, read_results)
    from magcla_ros.core.evaluation.evaluate import TRAINING_SEED_SPACE
    from magcla_ros.core.files.config import ConfigError, load_yaml
    from magcla_ros.core.learning.policy import read_manifest
    from magcla_ros.launcher import graph_environment, Launcher, stop_signals

    if options.episodes < 1:
        raise ConfigError(f'--episodes must be at least 1, got {options.episodes}')
    if options.noise < 0:
        raise ConfigError(f'--noise must not be negative, got {options.noise}')
    seed = options.seed if options.seed is not None else \
        secrets.randbelow(TRAINING_SEED_SPACE - options.episodes)
    check_training_seeds(seed, options.episodes)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix='magcla-collect-') as scratch:
        model = options.model
        if model is None:
            model = str(export_untrained_model(pathlib.Path(scratch) / 'untrained',
                                               options.task or 'block', options.algo, seed))
        manifest = read_manifest(model)
        task = options.task or manifest['task']
        bag = _new_bag_path(pathlib.Path(options.bag_dir), task, seed)
        results = pathlib.Path(scratch) / 'results.jsonl'
        config = copy.deepcopy(load_yaml('graph.yaml'))
        # The noise seed and the bag's name are parameters graph_specs takes from the config.
        config.setdefault('agent_node', {}).setdefault('ros__parameters', {})['seed'] = seed
        config.setdefault('recorder_node', {}).setdefault('ros__parameters', {})['path'] = \
            str(bag)
        specs, about = graph_specs(GraphOptions(
            model=model, task=task, episodes=options.episodes, mode=options.mode, seed=seed,
            record=True, bag_dir=options.bag_dir, faults=options.faults,
            fault_schedule=options.fault_schedule, noise=options.noise,
            agent_timeout=options.agent_timeout, results_path=str(results)), config)
        domain = free_graph_domain(options.domain_id)
        launcher = Launcher(specs, graph_environment(domain),
                            stop_timeout=float(about['stop_timeout']),
                            output=output if output is not None else io.StringIO())
        sim_code = None
        # SIGINT, SIGTERM and SIGHUP raise KeyboardInterrupt, whatever this process inherited.
        with stop_signals():
            try:
                launcher.start()
                sim_code = launcher.wait_for('sim')
            finally:
                launcher.stop()
        episodes, _ = read_results(results)
    report = read_bag(bag, task=task) if bag.is_file() else None
    if report is None:
        raise ConfigError(f'the recorder wrote no bag at {bag}')
    about_bag = {
        'bag': bag.name, 'created': time.strftime('%Y-%m-%d %H:%M:%S'),
        'model': options.model or f'untrained {options.algo} (seed {seed})',
        'model_manifest': {k: manifest.get(k)
                           for k in ('task', 'algo', 'replay', 'seed', 'validation_success')},
        'noise': options.noise, 'first_seed': seed, 'episodes': options.episodes,
        'mode': options.mode, 'faults': options.faults, 'fault_schedule': options.fault_schedule,
        'domain_id': domain, 'results': episodes,
    }
    bag.with_suffix('.collect.json').write_text(json.dumps(about_bag, indent=1) + '\n')
    return CollectResult(bag, seed, sim_code, episodes, report,
                         time.perf_counter() - started)


def _new_bag_path(bag_dir: pathlib.Path, task: str, seed: int) -> pathlib.Path:
    stem = f'magcla_{task}_{time.strftime("%Y%m%d-%H%M%S")}_s{seed}'
    path = bag_dir / f'{stem}.mcap'
    suffix = 1
    while path.exists():
        path = bag_dir / f'{stem}-{suffix}.mcap'
        suffix += 1
    return path


def options_from_args(args: argparse.Namespace) -> CollectOptions:
    """Build :class:`CollectOptions` from the shared command-line options."""
    return CollectOptions(
        episodes=args.episodes, noise=args.noise, model=args.model, task=args.task,
        algo=args.algo, bag_dir=getattr(args, 'bag_dir', 'bags'), seed=args.seed,
        faults=args.faults, fault_schedule=args.fault_schedule, mode=args.mode,
        agent_timeout=args.agent_timeout, domain_id=getattr(args, 'domain_id', None))


def run(args: argparse.Namespace) -> int:
    """Collect, print the bag and what it holds for training."""
    from magcla_ros.core.files.config import ConfigError
    from magcla_ros.core.learning.policy import PolicyError

    options = options_from_args(args)
    try:
        result = collect(options, output=io.StringIO() if args.quiet else sys.stdout)
    except (ConfigError, PolicyError) as error:
        print(f'magcla collect: {error}', file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        print(f'magcla collect: interrupted ({stop or "SIGINT"})', file=sys.stderr)
        return getattr(stop, 'exit_code', 130)
    print('\n'.join(result.report.lines()))
    print(f'magcla collect: {len(result.episodes)} episodes (seeds {result.seed}..'
          f'{result.seed + options.episodes - 1}, noise {options.noise}), success rate '
          f'{result.success_rate:.2f}, in {result.wall_time_s:.0f} s -> {result.bag}')
    return 0 if result.sim_exit_code == 0 else 1
