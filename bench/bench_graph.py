"""Benchmark of the ROS 2 graph (run by hand): lockstep speed, realtime jitter.

    .venv/bin/python bench/bench_graph.py                       # both, 10,000 realtime steps
    .venv/bin/python bench/bench_graph.py --realtime-steps 2000 --lockstep-episodes 10

Lockstep: steps per second with all processes (sim, six agents, fault; ``--record`` adds the
recorder), timed by the simulator from its first executed step. Realtime: the period between
step starts (p50, p99, max) and the number of late steps (started more than
``--late-threshold`` after the deadline) and of late commands (a step executing an agent's
answer to an older state, or none). Without ``--model`` an untrained model is exported to a
temporary folder (inference cost does not depend on the weights).

Beside each realtime run, ``bench/stall_probe.py`` (SCHED_FIFO priority 99, above the
graph's, 1 ms sleeps) records when
the machine itself stalled; a late step or command whose window overlaps such a stall is
counted as the machine's (``--no-probe`` to leave it out). ``--fifo-priority 0 50`` runs
realtime once per value, side by side (50: sim and agents under SCHED_FIFO; needs root).

``--camera off on`` runs every benchmark without and with ``camera_node`` (pictures of the hand
on ``/hand/image``, ``magcla launch --camera``; graph.yaml's rate and size), side by side: the
camera must not slow the simulator or the agents. With ``--record`` its pictures go into the
bag as they do in ``magcla launch --camera``.
"""
from __future__ import annotations

import argparse
import datetime
import io
import json
import math
import os
import pathlib
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time

from magcla_ros.commands.launch import graph_specs, GraphOptions, read_results
from magcla_ros.launcher import free_domain_id, graph_environment, Launcher


def export_untrained_model(directory: pathlib.Path) -> pathlib.Path:
    """Export a randomly initialized MAGCLA learner to ``directory``."""
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.core.learning.layout import ObservationLayout
    from magcla_ros.core.learning.learner import MultiAgentDDPG
    from magcla_ros.core.learning.policy import export_policy
    from magcla_ros.core.learning.train_config import load_train_config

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
    output = _Tee() if verbose else io.StringIO()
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
    camera = CAMERA_LINE.search(output.getvalue())
    if camera:
        summary['camera_images'] = int(camera.group(1))
        summary['camera_ms_per_image'] = float(camera.group(2))
    return summary


CAMERA_LINE = re.compile(r'camera_node: published (\d+) images, ([\d.]+) ms each')
"""What camera_node prints when it stops."""


class _Tee(io.StringIO):
    """Keeps what is written and shows it too (``--verbose``)."""

    def write(self, text: str) -> int:
        sys.stdout.write(text)
        return super().write(text)


PROBE = pathlib.Path(__file__).with_name('stall_probe.py')


def start_probe(out: pathlib.Path, gap_ms: float) -> subprocess.Popen:
    """Start the stall probe (SCHED_FIFO if allowed) until SIGTERM; it writes ``out``."""
    argv = [sys.executable, str(PROBE), '--seconds', '1e9', '--gap-ms', str(gap_ms),
            '--quiet', '--out', str(out)]
    fifo = os.geteuid() == 0
    return subprocess.Popen(argv + (['--fifo'] if fifo else []), stdout=subprocess.DEVNULL)


def stop_probe(probe: subprocess.Popen, out: pathlib.Path) -> list[tuple[float, float]]:
    """Stop the probe; the machine's stalls as (start, end) monotonic seconds."""
    probe.send_signal(signal.SIGTERM)
    probe.wait(timeout=10)
    stalls = json.loads(out.read_text())['stalls']
    return [(s['t'] - s['gap_ms'] / 1e3, s['t']) for s in stalls]


def attribute(summary: dict, stalls: list[tuple[float, float]], period: float) -> dict:
    """Sort the late steps and late commands by cause: the machine or the graph.

    A late step (start ``t``, late by ``d``) is the machine's if a stall overlaps [t - d, t],
    when the simulator should have been running; else *catching up* if the late step before
    it started less than two periods earlier (after a stall the missed deadlines are run back
    to back, each ready after its deadline); else the simulator *overran* (still busy at the
    deadline) or *woke late*. A late command at step start ``t`` is the machine's if a stall
    overlaps [t - period, t], when the agents should have been answering.
    """
    def overlaps(begin: float, end: float) -> bool:
        return any(s < end and e > begin for s, e in stalls)

    causes = {'machine': 0, 'catching_up': 0, 'overran': 0, 'woke_late': 0}
    previous = -math.inf
    for start, late, ready in summary.get('late_step_times', []):
        if overlaps(start - late, start):
            cause = 'machine'
        elif start - previous < 2 * period:
            cause = 'catching_up'
        else:
            cause = 'overran' if ready > 0 else 'woke_late'
        causes[cause] += 1
        previous = start
    commands = [overlaps(t - period, t) for t in summary.get('late_command_times', [])]
    first, last = summary['stepping_window']
    stepping = [(s, e) for s, e in stalls if e > first and s < last]  # start-up left out
    return {'machine_stalls': len(stepping),
            'machine_stalls_max_ms': max((1e3 * (e - s) for s, e in stepping), default=0.0),
            'machine_stalls_over_35_ms': sum(e - s > 0.035 for s, e in stepping),
            'late_steps_by_cause': causes,
            'late_commands_in_machine_stalls': sum(commands),
            'late_commands_not_explained': len(commands) - sum(commands),
            'machine_stall_list': stepping}


def print_camera(summary: dict) -> None:
    """Say how many pictures the camera published and what each cost it (if it ran)."""
    if 'camera_images' in summary:
        print(f'  camera: {summary["camera_images"]} images on /hand/image, '
              f'{summary["camera_ms_per_image"]:.1f} ms each to draw and encode')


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
    parser.add_argument('--fifo-priority', type=int, nargs='+', default=[0],
                        help='realtime runs, one per value (0: ordinary scheduling)')
    parser.add_argument('--probe', action=argparse.BooleanOptionalAction, default=True,
                        help='run bench/stall_probe.py beside each realtime run')
    parser.add_argument('--camera', nargs='+', default=['off'], choices=('off', 'on'),
                        help='without and/or with camera_node: every run once per value')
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
        report = {}
        lockstep = [(inputs, camera) for inputs in args.agent_inputs for camera in args.camera]
        for inputs, camera in ([] if args.skip_lockstep else lockstep):
            processes = 8 + args.record + (camera == 'on')
            summary = run_graph(GraphOptions(episodes=args.lockstep_episodes, mode='lockstep',
                                             agent_overrides={'inputs': inputs},
                                             camera=camera == 'on', **common),
                                scratch, args.verbose)
            report[f'lockstep_{inputs}' + ('_camera' if camera == 'on' else '')] = summary
            print(f'lockstep ({processes} processes, agents inputs:={inputs}, camera {camera}): '
                  f'{summary["steps"]} steps, {summary["steps_per_s"]:.1f} steps/s '
                  '(target >= 150)')
            print_camera(summary)
            if 'cpu_ms_per_step' in summary:
                print('  CPU ms per step: ' + ', '.join(
                    f'{name} {ms:.2f}' for name, ms in summary['cpu_ms_per_step'].items())
                    + f'; total {summary["cpu_ms_per_step_total"]:.2f} over '
                    f'{summary["wall_ms_per_step_profiled"]:.2f} ms of wall time')
        realtime = [(fifo, camera) for fifo in args.fifo_priority for camera in args.camera]
        for fifo, camera in ([] if args.skip_realtime else realtime):
            processes = 8 + args.record + (camera == 'on')
            episodes = max(1, math.ceil(args.realtime_steps / 100))
            probe_out = scratch / f'probe-{fifo}-{camera}.json'
            probe = start_probe(probe_out, 1e3 * args.late_threshold) if args.probe else None
            try:
                summary = run_graph(GraphOptions(
                    episodes=episodes, mode='realtime', fifo_priority=fifo,
                    agent_overrides={'inputs': args.agent_inputs[-1]}, camera=camera == 'on',
                    **common), scratch, args.verbose)
            finally:
                stalls = stop_probe(probe, probe_out) if probe is not None else None
            if stalls is not None:
                summary['attribution'] = attribute(summary, stalls, 0.04)
            report[(f'realtime_fifo{fifo}' if fifo else 'realtime')
                   + ('_camera' if camera == 'on' else '')] = summary
            print(f'realtime ({processes} processes, agents inputs:={args.agent_inputs[-1]}, '
                  f'fifo priority {fifo or "off"}, camera {camera}): {summary["steps"]} steps, '
                  f'step period p50 {summary["period_ms_p50"]:.3f} ms, p99 '
                  f'{summary["period_ms_p99"]:.3f} '
                  f'ms, max {summary["period_ms_max"]:.3f} ms; {summary["late_steps"]} late '
                  f'steps (> {summary["late_threshold_ms"]:.1f} ms after the deadline), '
                  f'{summary["late_commands"]} steps with a late command; '
                  f'agent timeouts {sum(summary["timeouts"].values())}')
            print_camera(summary)
            if stalls is not None:
                a = summary['attribution']
                c = a['late_steps_by_cause']
                print(f'  machine stalls while stepping (probe, > '
                      f'{1e3 * args.late_threshold:.0f} ms): {a["machine_stalls"]}, '
                      f'{a["machine_stalls_over_35_ms"]} over 35 ms, longest '
                      f'{a["machine_stalls_max_ms"]:.1f} ms; late steps: in a machine stall '
                      f'{c["machine"]}, catching up after a late step {c["catching_up"]}, '
                      f'the simulator overran {c["overran"]}, woke late {c["woke_late"]}; '
                      f'late commands: in a machine stall '
                      f'{a["late_commands_in_machine_stalls"]}, not '
                      f'{a["late_commands_not_explained"]}')
        print(f'load average after: {_load()}')
        print(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
