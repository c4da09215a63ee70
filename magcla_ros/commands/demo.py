"""``magcla demo``: the main job on shipped defaults (what ``make demo`` runs).

Starts the ROS 2 graph (simulator, one process per agent, fault node, recorder) with the
shipped MAGCLA+SHER ``block`` policy and runs the same test-set episodes twice:

1. healthy;
2. with the thumb disabled through ``/fault``: the recorder and fault node start first, the
   request is published on ``/fault`` and confirmed on ``/faults/active``, and only then do
   the agents and the simulator start, so every episode of this phase runs without the thumb.

Each phase is recorded to its own MCAP bag under ``bags/`` and gets a bag report (plots in
the spirit of the paper's Fig. 7 and a markdown summary, ``magcla bag report``) and a short
video of its first episode beside the bag (``magcla bag render``: drawn from the recorded
states; skipped with a note where no offscreen OpenGL opens); the success rates, the
performance reduction rd = 1 - sr_fault / sr and the paths are printed at the end.
"""
from __future__ import annotations

import argparse
import contextlib
import pathlib
import sys
import tempfile
import time
from typing import Any, Sequence

from magcla_ros.commands.common_args import count_argument

DEFAULT_EPISODES = 5
DEMO_FAULT = 'thumb'


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla demo``."""
    parser = subparsers.add_parser(
        name, help='run the graph with the shipped policy, healthy and with the thumb broken',
        description='Run test episodes through the ROS 2 graph with the shipped policy, first '
                    'healthy, then with the thumb disabled through /fault; record bags and '
                    'print the success rates.')
    parser.add_argument('--model', help='exported model (default: graph.yaml launch.model)')
    parser.add_argument('--episodes', type=count_argument(1), default=DEFAULT_EPISODES,
                        help=f'episodes per phase (default: {DEFAULT_EPISODES})')
    parser.add_argument('--fault', default=DEMO_FAULT,
                        help=f'finger(s) to disable in the second phase (default: {DEMO_FAULT})')
    parser.add_argument('--bag-dir', default=None, help='where bags go (default: bags)')
    parser.set_defaults(run=run)
    return parser


def _new_bags(bag_dir: pathlib.Path, before: set[pathlib.Path]) -> list[pathlib.Path]:
    return sorted(p for p in bag_dir.glob('*.mcap') if p not in before)


def _videos(bags: Sequence[pathlib.Path], task: str) -> tuple[list[pathlib.Path], list[str]]:
    """One short video per bag (its first whole episode) beside it, and the bags without one.

    ``RenderUnavailable`` (no offscreen OpenGL) and ``ConfigError`` (render.yaml) are raised.
    """
    from magcla_ros.commands.render import BagRenderError, render_bag
    from magcla_ros.core.render.settings import load_render_config

    videos, problems = [], []
    for bag in bags:
        try:
            path, _, _ = render_bag(bag, None, bag.with_suffix('.mp4'), load_render_config(),
                                    task=task, most=1)
        except BagRenderError as error:
            problems.append(str(error))
            continue
        videos.append(path)
    return videos, problems


def _run_phase(label: str, specs: Sequence[Any], env: dict[str, str], stop_timeout: float,
               fault: str | None, domain: int) -> int | None:
    """Run one phase; with ``fault``, publish it on /fault before the agents and sim start."""
    from magcla_ros.commands import fault as fault_command
    from magcla_ros.launcher import describe_exit, Launcher

    first_names = {'recorder', 'fault'}
    infrastructure = [s for s in specs if s.name in first_names]
    graph = [s for s in specs if s.name not in first_names]
    print(f'\n=== {label} ===', flush=True)
    base = Launcher(infrastructure, env, stop_timeout=stop_timeout)
    rest = Launcher(graph, env, stop_timeout=stop_timeout)
    sim_code: int | None = None
    try:
        base.start()
        if fault is not None:
            request = argparse.Namespace(faults=fault, domain_id=domain, timeout=60.0)
            if fault_command.run(request) != 0:
                print(f'magcla demo: the fault node did not confirm {fault!r}', file=sys.stderr)
                return None
        rest.start()
        sim_code = rest.wait_for('sim')
    finally:
        codes = {**rest.stop(), **base.stop()}
        print('exit codes: ' + ', '.join(f'{n} {describe_exit(c)}' for n, c in codes.items()))
    return sim_code


def run(args: argparse.Namespace) -> int:
    """Run both phases and print the comparison."""
    from magcla_ros.bag.report import write_report
    from magcla_ros.commands.launch import (GraphOptions, graph_specs, node_parameters,
                                            print_summary, read_results)
    from magcla_ros.commands.launch import free_graph_domain
    from magcla_ros.core.files.config import ConfigError, load_yaml
    from magcla_ros.core.files.shipped import find_model
    from magcla_ros.core.learning.policy import PolicyError
    from magcla_ros.core.render.opengl import RenderUnavailable
    from magcla_ros.launcher import graph_environment, stop_signals

    config = load_yaml('graph.yaml')
    model = args.model or node_parameters(config, 'launch').get('model')
    try:
        # From here, else in the checkout or the install's share/ (as agent_node finds it).
        model = find_model(model) if model else None
        missing = None if model and (model / 'manifest.json').is_file() else \
            f'no exported model at {str(model)!r}'
    except PolicyError as error:
        missing = str(error)
    if missing:
        print(f'magcla demo: {missing}. Train and export one, e.g.\n'
              '  magcla train --task block --algo magcla --replay sher --run-dir runs/b0 '
              '--export models/block-magcla-sher', file=sys.stderr)
        return 2
    bag_dir = pathlib.Path(args.bag_dir or node_parameters(config, 'recorder_node').get(
        'bag_dir', 'bags'))
    bag_dir.mkdir(parents=True, exist_ok=True)
    try:
        domain = free_graph_domain(None)
    except ConfigError as error:
        print(f'magcla demo: {error}', file=sys.stderr)
        return 2
    env = graph_environment(domain)
    # SIGINT, SIGTERM and SIGHUP raise KeyboardInterrupt, whatever this process inherited.
    signals = contextlib.ExitStack()
    signals.enter_context(stop_signals())
    phases = (('healthy', None), (f'{args.fault} disabled through /fault', args.fault))
    results: list[tuple[str, list[dict[str, Any]], list[pathlib.Path], list[pathlib.Path],
                        list[pathlib.Path]]] = []
    no_video = ''
    started = time.monotonic()
    try:
        with tempfile.TemporaryDirectory(prefix='magcla-demo-') as scratch:
            for index, (label, fault) in enumerate(phases):
                results_path = pathlib.Path(scratch) / f'phase{index}.jsonl'
                options = GraphOptions(model=str(model), episodes=args.episodes, record=True,
                                       bag_dir=str(bag_dir), results_path=str(results_path))
                try:
                    specs, about = graph_specs(options, config)
                except (ConfigError, PolicyError) as error:
                    print(f'magcla demo: {error}', file=sys.stderr)
                    return 2
                if index == 0:
                    print(f'magcla demo: model {about["model"]} ({about["algo"]}, task '
                          f'{about["task"]}), {args.episodes} test episodes per phase, '
                          f'ROS_DOMAIN_ID={domain}')
                before = set(bag_dir.glob('*.mcap'))
                code = _run_phase(label, specs, env, float(about['stop_timeout']), fault,
                                  domain)
                episodes, summary = read_results(results_path)
                print_summary(episodes, summary)
                if code != 0:
                    print(f'magcla demo: the simulator of phase {label!r} failed', file=sys.stderr)
                    return 1
                bags = _new_bags(bag_dir, before)
                reports = [write_report(bag, bag.parent / f'{bag.stem}_report', None,
                                        about['task'])[0] for bag in bags]
                videos: list[pathlib.Path] = []
                problems: list[str] = []
                if not no_video:
                    try:
                        videos, problems = _videos(bags, about['task'])
                    except (ConfigError, RenderUnavailable) as error:
                        no_video = str(error)  # the demo goes on without videos
                    for problem in problems:
                        print(f'magcla demo: no video: {problem}', file=sys.stderr)
                results.append((label, episodes, bags, reports, videos))
    except KeyboardInterrupt as stop:
        print(f'magcla demo: interrupted ({stop or "SIGINT"})', file=sys.stderr)
        return getattr(stop, 'exit_code', 130)
    finally:
        signals.close()

    print(f'\n=== magcla demo: summary ({time.monotonic() - started:.0f} s) ===')
    rates = []
    for label, episodes, bags, reports, videos in results:
        successes = sum(bool(e['success']) for e in episodes)
        rate = successes / len(episodes) if episodes else 0.0
        rates.append(rate)
        print(f'{label:<32} success {successes}/{len(episodes)} ({100 * rate:.0f}%)')
        print(f'{"":<32} bag: {", ".join(str(b) for b in bags) or "none"}')
        print(f'{"":<32} report: {", ".join(str(r) for r in reports) or "none"}')
        print(f'{"":<32} video: {", ".join(str(v) for v in videos) or "none"}')
    if no_video:
        print(f'no videos: {no_video}')
    if rates[0] > 0:
        print(f'performance reduction rd = 1 - sr_fault / sr = {1 - rates[1] / rates[0]:.2f}')
    else:
        print('performance reduction rd: undefined (no healthy episode succeeded)')
    return 0
