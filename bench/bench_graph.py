"""Benchmark of the ROS 2 graph (run by hand): lockstep speed, realtime jitter.

    .venv/bin/python bench/bench_graph.py                       # both, 10,000 realtime steps
    .venv/bin/python bench/bench_graph.py --realtime-steps 2000 --lockstep-episodes 10

Lockstep: steps per second with all processes (sim, six agents, fault; ``--record`` adds the
recorder), timed by the simulator from its first executed step. Realtime: the period between
step starts (p50, p99, max) and the number of late steps (started more than
``--late-threshold`` after the deadline). Without ``--model`` an untrained model is exported
to a temporary folder (inference cost does not depend on the weights).
"""
from __future__ import annotations

import argparse
import datetime
import io
import json
import math
import os
import pathlib
import shlex
import sys
import tempfile
import time

from magcla_ros.commands.launch import graph_specs, GraphOptions, read_results
from magcla_ros.launcher import free_domain_id, graph_environment, Launcher


def export_untrained_model(directory: pathlib.Path) -> pathlib.Path:
    """Export a randomly initialized MAGCLA learner to ``directory``."""
    from magcla_ros.core.hand import partition_from_model
    from magcla_ros.core.layout import ObservationLayout
    from magcla_ros.core.learner import MultiAgentDDPG
    from magcla_ros.core.policy import export_policy
    from magcla_ros.core.train_config import load_train_config
    from magcla_ros.nodes.conversions import load_hand_model

    layout = ObservationLayout(partition_from_model(load_hand_model('block')), 'magcla', 61, 7)
    learner = MultiAgentDDPG(layout, load_train_config('paper', {'seed': 0}), device='cpu')
    return export_policy(learner, directory, {'task': 'block', 'replay': 'sher'})


def _load() -> str:
    """Return the 1, 5 and 15 minute load averages (the machine is shared: say how busy)."""
    return ', '.join(f'{value:.2f}' for value in os.getloadavg())


def run_graph(options: GraphOptions, scratch: pathlib.Path, verbose: bool) -> dict:
    """Run the graph until the simulator exits; its summary."""
    results = scratch / f'results-{time.monotonic_ns()}.jsonl'
    options.results_path = str(results)
    specs, _ = graph_specs(options)
    output = sys.stdout if verbose else io.StringIO()
    launcher = Launcher(specs, graph_environment(free_domain_id()), output=output)
    launcher.start()
    try:
        code = launcher.wait_for('sim')
    finally:
        launcher.stop()
    _, summary = read_results(results)
    if code != 0 or summary is None:
        if not verbose:
            print(output.getvalue())
        raise SystemExit(f'the simulator exited with {code}')
    return summary


def main() -> int:
    """Run the benchmarks the arguments ask for and print their results."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--model', help='exported model (default: an untrained one)')
    parser.add_argument('--lockstep-episodes', type=int, default=10)
    parser.add_argument('--realtime-steps', type=int, default=10_000,
                        help='realtime steps to time (the issue asks for >= 10,000)')
    parser.add_argument('--late-threshold', type=float, default=0.005, help='seconds')
    parser.add_argument('--record', action='store_true', help='also run the recorder')
    parser.add_argument('--markers-every', type=int, default=1)
    parser.add_argument('--skip-lockstep', action='store_true')
    parser.add_argument('--skip-realtime', action='store_true')
    parser.add_argument('--verbose', action='store_true', help='show the nodes\' output')
    args = parser.parse_args()
    print(f'date: {datetime.datetime.now().isoformat(timespec="seconds")}')
    print(f'command: {" ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])}')
    print(f'load average before: {_load()}')
    with tempfile.TemporaryDirectory(prefix='bench-graph-') as scratch_dir:
        scratch = pathlib.Path(scratch_dir)
        model = args.model or str(export_untrained_model(scratch / 'model'))
        common = dict(model=model, record=args.record, bag_dir=str(scratch / 'bags'),
                      sim_overrides={'markers_every': args.markers_every,
                                     'late_threshold': args.late_threshold})
        processes = 9 if args.record else 8
        report = {}
        if not args.skip_lockstep:
            summary = run_graph(GraphOptions(episodes=args.lockstep_episodes, mode='lockstep',
                                             **common), scratch, args.verbose)
            report['lockstep'] = summary
            print(f'lockstep ({processes} processes): {summary["steps"]} steps, '
                  f'{summary["steps_per_s"]:.1f} steps/s (target >= 150)')
        if not args.skip_realtime:
            episodes = max(1, math.ceil(args.realtime_steps / 100))
            summary = run_graph(GraphOptions(episodes=episodes, mode='realtime', **common),
                                scratch, args.verbose)
            report['realtime'] = summary
            print(f'realtime ({processes} processes): {summary["steps"]} steps, step period '
                  f'p50 {summary["period_ms_p50"]:.3f} ms, p99 {summary["period_ms_p99"]:.3f} '
                  f'ms, max {summary["period_ms_max"]:.3f} ms; {summary["late_steps"]} late '
                  f'steps (> {summary["late_threshold_ms"]:.1f} ms after the deadline); '
                  f'agent timeouts {sum(summary["timeouts"].values())}')
        print(f'load average after: {_load()}')
        print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
