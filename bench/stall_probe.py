"""Probe the machine for scheduling stalls (run by hand, alone or beside a graph benchmark).

    .venv/bin/python bench/stall_probe.py --seconds 300            # the machine at rest
    .venv/bin/python bench/stall_probe.py --seconds 600 --out results/stalls.json &
    for cpu in 0 1; do .venv/bin/python bench/stall_probe.py --fifo --cpu $cpu \
        --out stalls-cpu$cpu.json & done; wait      # one CPU or the whole machine?

A loop sleeps ``--sleep-ms`` and records every wake-up that came more than ``--gap-ms`` after
the one before, with the monotonic time (comparable with the graph's step starts), the CPU
time this process got in the gap and the machine's steal time (``/proc/stat``). A stall that
this probe sees while nothing else runs is the machine's (the hypervisor or the kernel), not
the graph's: no setting of the graph can remove it.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import time


def steal_ticks() -> int:
    """Total steal time of all CPUs in clock ticks (time the hypervisor ran something else)."""
    with open('/proc/stat') as stream:
        fields = stream.readline().split()
    return int(fields[8])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=300.0)
    parser.add_argument('--sleep-ms', type=float, default=1.0)
    parser.add_argument('--gap-ms', type=float, default=20.0)
    parser.add_argument('--fifo', action='store_true',
                        help='run under SCHED_FIFO (needs root): rules out our own scheduling')
    parser.add_argument('--priority', type=int, default=99,
                        help='its SCHED_FIFO priority: above the graph\'s (launch '
                        'fifo_priority), or the graph delays the probe')
    parser.add_argument('--cpu', type=int, default=None, help='pin the probe to this CPU')
    parser.add_argument('--quiet', action='store_true', help='only the summary')
    parser.add_argument('--out', type=pathlib.Path, default=None, help='JSON of every stall')
    args = parser.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
    stop = []
    # bench_graph.py ends the probe with SIGTERM when its graph is done: write, then exit.
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    tick = os.sysconf('SC_CLK_TCK')
    stalls = []
    wakeups = 0
    started = last = time.monotonic()
    last_cpu = time.process_time()
    last_steal = steal_ticks()
    end = started + args.seconds
    while last < end and not stop:
        time.sleep(args.sleep_ms / 1e3)
        now = time.monotonic()
        wakeups += 1
        if (now - last) * 1e3 > args.gap_ms:
            steal = steal_ticks()
            stalls.append({'t': now, 'gap_ms': (now - last) * 1e3,
                           'cpu_ms': (time.process_time() - last_cpu) * 1e3,
                           'steal_ms': (steal - last_steal) * 1e3 / tick})
            if not args.quiet:
                print(f'{now:.3f}: gap {stalls[-1]["gap_ms"]:.1f} ms, '
                      f'steal since the last stall {stalls[-1]["steal_ms"]:.0f} ms', flush=True)
            last_steal = steal
        last = now
        last_cpu = time.process_time()
    gaps = sorted(s['gap_ms'] for s in stalls)
    summary = {'seconds': last - started, 'wakeups': wakeups, 'gap_threshold_ms': args.gap_ms,
               'stalls': len(stalls), 'max_gap_ms': gaps[-1] if gaps else 0.0,
               'stalls_over_ms': {str(limit): sum(g > limit for g in gaps)
                                  for limit in (5, 10, 20, 35, 50, 100)},
               'fifo_priority': args.priority if args.fifo else 0, 'cpu': args.cpu,
               'load_average': os.getloadavg()}
    print(json.dumps(summary))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({'summary': summary, 'stalls': stalls}, indent=1) + '\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
