"""Soak test of the ROS 2 graph (run by hand): hours of lockstep steps with faults toggling.

    .venv/bin/python bench/soak_graph.py                        # 90,000 steps (1 h simulated)
    .venv/bin/python bench/soak_graph.py --steps 3000 --sample-every 5    # a quick check

Runs the whole graph (sim, six agents, fault node and, unless ``--no-record``, the recorder) in
lockstep for ``--steps`` steps, while this script requests a new fault set on ``/fault`` every
``--fault-every`` seconds (``thumb``, ``none``, ``index,middle``, ...). Every
``--sample-every`` seconds it samples each process's resident memory (``VmRSS`` of
``/proc/<pid>/status``) and the step rate of the window (steps of the episodes finished in it,
from the simulator's results). It prints one table row per window and, at the end, a JSON
summary: the first and the last full window's step rate and RSS per process, and their ratio
(flat: close to 1). Issue #8 asks for both to stay flat over at least 90,000 steps.
"""
from __future__ import annotations

import argparse
import datetime
import io
import json
import math
import os
import pathlib
import sys
import tempfile
import threading
import time
from typing import Any

from magcla_ros.commands.launch import graph_specs, GraphOptions
from magcla_ros.launcher import free_domain_id, graph_environment, Launcher

FAULT_CYCLE = ('thumb', 'none', 'index,middle', 'none', 'ring', 'little,wrist', 'none')
"""The requests sent on /fault, in turn."""
POLL_S = 0.05
"""How often the results file is looked at (the error of a window's duration)."""


def rss_mb(pid: int) -> float | None:
    """Resident memory of a process in MiB (``VmRSS``), None if it is gone."""
    try:
        for line in pathlib.Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


class Results:
    """The simulator's results file, read as it grows (whole lines only)."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path = path
        self.offset = 0
        self.episodes: list[dict[str, Any]] = []
        self.summary: dict[str, Any] | None = None

    def steps(self) -> int:
        """Steps of the episodes finished so far."""
        try:
            with open(self.path) as stream:
                stream.seek(self.offset)
                text = stream.read()
        except FileNotFoundError:
            return 0
        whole = text[:text.rfind('\n') + 1]
        self.offset += len(whole.encode())
        for line in whole.splitlines():
            record = json.loads(line)
            if 'summary' in record:
                self.summary = record['summary']
            else:
                self.episodes.append(record)
        return sum(e['steps'] for e in self.episodes)


class FaultRequester:
    """A node of this process on the graph's domain: requests faults, counts confirmations."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticStatus
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String

        from magcla_ros.nodes import topics

        os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        self.String = String
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('soak_faults', context=self.context)
        self.publisher = self.node.create_publisher(String, topics.FAULT_INPUT,
                                                    topics.FAULT_INPUT_QOS)
        self.confirmed = 0
        self.node.create_subscription(DiagnosticStatus, topics.FAULT_STATE, self._on_state,
                                      topics.LATCHED_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()
        self.sent = 0

    def _on_state(self, message: Any) -> None:
        self.confirmed += 1

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: B902 - shutdown races end the thread
                return

    def request(self) -> str:
        """Publish the next fault set of the cycle; return it."""
        text = FAULT_CYCLE[self.sent % len(FAULT_CYCLE)]
        self.publisher.publish(self.String(data=text))
        self.sent += 1
        return text

    def close(self) -> None:
        import rclpy

        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=2.0)


def summarize(windows: list[dict[str, Any]]) -> dict[str, Any]:
    """First vs last full window: step rate and RSS per process, and the ratios."""
    if len(windows) < 2:
        return {'note': 'fewer than two full windows: run longer or sample more often'}
    first, last = windows[0], windows[-1]
    ratio = (last['steps_per_s'] / first['steps_per_s']) if first['steps_per_s'] else math.nan
    rss = {name: {'first_mb': round(first['rss_mb'][name], 1),
                  'last_mb': round(last['rss_mb'][name], 1),
                  'ratio': round(last['rss_mb'][name] / first['rss_mb'][name], 3)}
           for name in first['rss_mb'] if name in last['rss_mb'] and first['rss_mb'][name]}
    return {
        'first_window': {'t_s': first['t_s'], 'steps_per_s': round(first['steps_per_s'], 1)},
        'last_window': {'t_s': last['t_s'], 'steps_per_s': round(last['steps_per_s'], 1)},
        'step_rate_ratio': round(ratio, 3),
        'rss': rss,
        'rss_ratio_max': max((v['ratio'] for v in rss.values()), default=math.nan),
    }


def main() -> int:
    """Run the soak and print the table and the JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--model', help='exported model (default: an untrained one)')
    parser.add_argument('--steps', type=int, default=90_000,
                        help='lockstep steps to run (100 per episode; 90,000 = 1 h simulated)')
    parser.add_argument('--sample-every', type=float, default=30.0,
                        help='seconds per window (RSS and step rate)')
    parser.add_argument('--fault-every', type=float, default=3.0,
                        help='seconds between fault requests on /fault')
    parser.add_argument('--record', action=argparse.BooleanOptionalAction, default=True,
                        help='also run the recorder (its bag goes to a temporary folder '
                             'unless --bag-dir)')
    parser.add_argument('--bag-dir', help='keep the bag here')
    parser.add_argument('--json', metavar='PATH', help='also write the summary with every '
                                                       'window to PATH')
    parser.add_argument('--verbose', action='store_true', help="show the nodes' output")
    args = parser.parse_args()
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from bench_graph import export_untrained_model, print_header

    print_header()
    with tempfile.TemporaryDirectory(prefix='soak-graph-') as scratch_dir:
        scratch = pathlib.Path(scratch_dir)
        model = args.model or str(export_untrained_model(scratch / 'model'))
        results = Results(scratch / 'results.jsonl')
        bag_dir = pathlib.Path(args.bag_dir) if args.bag_dir else scratch / 'bags'
        options = GraphOptions(model=model, episodes=math.ceil(args.steps / 100),
                               mode='lockstep', record=args.record, bag_dir=str(bag_dir),
                               results_path=str(results.path))
        specs, _ = graph_specs(options)
        domain = free_domain_id()
        output = sys.stdout if args.verbose else io.StringIO()
        launcher = Launcher(specs, graph_environment(domain), output=output)
        print(f'ROS_DOMAIN_ID={domain}; {options.episodes} episodes; processes: '
              f'{", ".join(s.name for s in specs)}')
        launcher.start()
        faults = FaultRequester(domain)
        names = [s.name for s in specs]
        print(f'{"t_s":>7} {"steps":>7} {"steps/s":>8} {"fault":>13}  '
              + ' '.join(f'{n[:8]:>8}' for n in names) + '   (RSS MiB)')
        windows: list[dict[str, Any]] = []
        started = time.monotonic()
        window_start: tuple[float, int] | None = None
        steps = 0
        next_fault = started
        last_fault = 'none'
        interrupted = False
        try:
            while 'sim' not in launcher.exit_codes:
                launcher.poll()
                now = time.monotonic()
                if now >= next_fault:
                    last_fault = faults.request()
                    next_fault = now + args.fault_every
                before, steps = steps, results.steps()
                # Windows run from one episode's end to another's (seen within POLL_S), so
                # their steps are exact; they start after the first episode (no start-up).
                if window_start is None:
                    if steps > 0:
                        window_start = (now, steps)
                elif steps > before and now - window_start[0] >= args.sample_every:
                    rss = {n: rss_mb(c.process.pid) for n, c in launcher.children.items()}
                    rate = (steps - window_start[1]) / (now - window_start[0])
                    windows.append({'t_s': round(now - started, 1), 'steps': steps,
                                    'steps_per_s': rate,
                                    'rss_mb': {n: v for n, v in rss.items() if v is not None}})
                    print(f'{now - started:7.1f} {steps:7d} {rate:8.1f} {last_fault:>13}  '
                          + ' '.join(f'{rss[n]:8.1f}' if rss.get(n) is not None else
                                     f'{"-":>8}' for n in names), flush=True)
                    window_start = (now, steps)
                time.sleep(POLL_S)
        except KeyboardInterrupt:
            interrupted = True
            print('interrupted: stopping the graph')
        finally:
            faults.close()
            codes = launcher.stop()
        steps, episodes, sim_summary = results.steps(), results.episodes, results.summary
        bags = sorted(bag_dir.glob('*.mcap')) if args.record else []
        summary = {
            'date': datetime.datetime.now().isoformat(timespec='seconds'),
            'steps': steps, 'episodes': len(episodes),
            'wall_s': round(time.monotonic() - started, 1),
            'interrupted': interrupted,
            'exit_codes': codes,
            'fault_requests': faults.sent, 'fault_states_seen': faults.confirmed,
            'episodes_with_faults': sum(e['faults'] != 'none' for e in episodes),
            'episodes_with_stale_agents': sum(bool(e['stale_agents']) for e in episodes),
            'sim_steps_per_s': sim_summary['steps_per_s'] if sim_summary else None,
            'bag_mb': round(sum(b.stat().st_size for b in bags) / 2 ** 20, 1),
            **summarize(windows),
            'load_average_after': [round(v, 2) for v in os.getloadavg()],
        }
        print(json.dumps(summary, indent=2))
        if args.json:
            summary['windows'] = windows
            pathlib.Path(args.json).write_text(json.dumps(summary, indent=2) + '\n')
            print(f'wrote {args.json} (with every window)')
        failed = [n for n, c in codes.items() if c not in (0, None) and n != 'sim']
        if codes.get('sim') not in (0, None) or failed:
            if not args.verbose:
                print(output.getvalue()[-5000:])
            return 1
    return 130 if interrupted else 0


if __name__ == '__main__':
    sys.exit(main())
