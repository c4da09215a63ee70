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


def print_header() -> None:
    """Print the date, the command line and the load before a benchmark starts."""
    print(f'date: {datetime.datetime.now().isoformat(timespec="seconds")}')
    print(f'command: {" ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])}')
    print(f'load average before: {_load()}')


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a running process (all its threads), from /proc."""
    fields = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _episodes_done(results: pathlib.Path) -> int:
    try:
        return sum(1 for line in results.read_text().splitlines() if '"episode"' in line)
    except FileNotFoundError:
        return 0


def _cpu_snapshot(launcher: Launcher) -> tuple[float, dict[str, float]]:
    snapshot = {}
    for name, child in launcher.children.items():
        try:
            snapshot[name] = cpu_seconds(child.process.pid)
        except (FileNotFoundError, ProcessLookupError, IndexError):
            pass
    return time.monotonic(), snapshot


def run_graph(options: GraphOptions, scratch: pathlib.Path, verbose: bool) -> dict:
    """Run the graph until the simulator exits; its summary, with a CPU profile.

    The profile is each process's CPU time per step between the end of the first episode
    and the end of the last but one (startup, model loading and shutdown left out).
    """
    results = scratch / f'results-{time.monotonic_ns()}.jsonl'
    options.results_path = str(results)
    specs, _ = graph_specs(options)
    output = sys.stdout if verbose else io.StringIO()
    launcher = Launcher(specs, graph_environment(free_domain_id()), output=output)
    launcher.start()
    marks = []
    try:
        while 'sim' not in launcher.exit_codes:
            launcher.poll()
            done = _episodes_done(results)
            if options.episodes >= 3 and done in (1, options.episodes - 1) and \
                    len(marks) < 2 and (not marks or marks[-1][0] != done):
                marks.append((done, *_cpu_snapshot(launcher)))
            time.sleep(0.01)
        code = launcher.exit_codes['sim']
    finally:
        launcher.stop()
    episodes, summary = read_results(results)
    if summary is not None and len(marks) == 2:
        (first, t0, cpu0), (last, t1, cpu1) = marks
        steps = sum(e['steps'] for e in episodes[first:last])
        summary['cpu_ms_per_step'] = {name: 1000 * (cpu1[name] - cpu0[name]) / steps
                                      for name in cpu1 if name in cpu0}
        summary['cpu_ms_per_step_total'] = sum(summary['cpu_ms_per_step'].values())
        summary['wall_ms_per_step_profiled'] = 1000 * (t1 - t0) / steps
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
    parser.add_argument('--agent-inputs', nargs='+', default=['observation'],
                        choices=('observation', 'topics'),
                        help='agent_node inputs: one lockstep run each, side by side')
    parser.add_argument('--skip-lockstep', action='store_true')
    parser.add_argument('--skip-realtime', action='store_true')
    parser.add_argument('--verbose', action='store_true', help='show the nodes\' output')
    args = parser.parse_args()
    print_header()
    with tempfile.TemporaryDirectory(prefix='bench-graph-') as scratch_dir:
        scratch = pathlib.Path(scratch_dir)
        model = args.model or str(export_untrained_model(scratch / 'model'))
        common = dict(model=model, record=args.record, bag_dir=str(scratch / 'bags'),
                      sim_overrides={'markers_every': args.markers_every,
                                     'late_threshold': args.late_threshold})
        processes = 9 if args.record else 8
        report = {}
        for inputs in ([] if args.skip_lockstep else args.agent_inputs):
            summary = run_graph(GraphOptions(episodes=args.lockstep_episodes, mode='lockstep',
                                             agent_overrides={'inputs': inputs}, **common),
                                scratch, args.verbose)
            report[f'lockstep_{inputs}'] = summary
            print(f'lockstep ({processes} processes, agents inputs:={inputs}): '
                  f'{summary["steps"]} steps, {summary["steps_per_s"]:.1f} steps/s '
                  '(target >= 150)')
            if 'cpu_ms_per_step' in summary:
                print('  CPU ms per step: ' + ', '.join(
                    f'{name} {ms:.2f}' for name, ms in summary['cpu_ms_per_step'].items())
                    + f'; total {summary["cpu_ms_per_step_total"]:.2f} over '
                    f'{summary["wall_ms_per_step_profiled"]:.2f} ms of wall time')
        if not args.skip_realtime:
            episodes = max(1, math.ceil(args.realtime_steps / 100))
            summary = run_graph(GraphOptions(episodes=episodes, mode='realtime',
                                             agent_overrides={'inputs': args.agent_inputs[-1]},
                                             **common), scratch, args.verbose)
            report['realtime'] = summary
            print(f'realtime ({processes} processes, agents inputs:={args.agent_inputs[-1]}): '
                  f'{summary["steps"]} steps, step period '
                  f'p50 {summary["period_ms_p50"]:.3f} ms, p99 {summary["period_ms_p99"]:.3f} '
                  f'ms, max {summary["period_ms_max"]:.3f} ms; {summary["late_steps"]} late '
                  f'steps (> {summary["late_threshold_ms"]:.1f} ms after the deadline); '
                  f'agent timeouts {sum(summary["timeouts"].values())}')
        print(f'load average after: {_load()}')
        print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
