"""How fast ``magcla launch`` stops its whole graph: Ctrl-C, kill -INT, -TERM, -HUP, -9.

For each way, ``--runs`` times: start ``magcla launch`` (lockstep, recorder on, the shipped
policy, a free domain) in its own session, wait for its first episode, stop it, and measure
the seconds until its last node has exited (the pids it printed) and until the launcher
itself has (not for kill -9); check that the bag has its footer (``reader.scan(...).finalized``).
Ctrl-C is SIGINT to the launcher's process group (what a terminal sends); ``kill -INT (SIGINT
ignored)`` starts the launcher as a background job of a non-interactive shell would
(``trap "" INT``). Prints one row per way: median and max over the runs.

    .venv/bin/python bench/stop_graph.py --runs 3
"""
from __future__ import annotations

import argparse
import os
import pathlib
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

from magcla_ros.bag import reader
from magcla_ros.launcher import free_domain_id

STARTED = re.compile(r'^\[launch\]\s+started (\w+) \(pid (\d+)\)')
WAYS = {
    'Ctrl-C (SIGINT to the process group)': (signal.SIGINT, True, False),
    'kill -INT (SIGINT ignored at start)': (signal.SIGINT, False, True),
    'kill -TERM': (signal.SIGTERM, False, False),
    'kill -HUP': (signal.SIGHUP, False, False),
    'terminal closed (SIGHUP to the process group)': (signal.SIGHUP, True, False),
    'kill -9 (nodes die with it)': (signal.SIGKILL, False, False),
}


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (not a zombie)."""
    try:
        return pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0] != 'Z'
    except (FileNotFoundError, ProcessLookupError):
        return False


def one_stop(signum: int, to_group: bool, ignore_sigint: bool, bag_dir: pathlib.Path,
             avoid: list[int]) -> tuple[float, float | None, bool]:
    """(last node gone after, launcher gone after, bag finalized) of one start and stop."""
    domain = free_domain_id(start=30, avoid=avoid)
    avoid.append(domain)
    magcla = pathlib.Path(sys.executable).with_name('magcla')
    ignore = 'trap "" INT; ' if ignore_sigint else ''
    command = f'{ignore}exec {magcla} launch --episodes 0 --domain-id {domain} --bag-dir {bag_dir}'
    launcher = subprocess.Popen(['sh', '-c', command], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True)
    pids: list[int] = []
    first_episode = threading.Event()

    def pump() -> None:
        for line in launcher.stdout:
            started = STARTED.match(line)
            if started:
                pids.append(int(started.group(2)))
            if '[sim_node]: episode 1' in line:
                first_episode.set()

    reader_thread = threading.Thread(target=pump, daemon=True)
    reader_thread.start()
    try:
        if not first_episode.wait(300):
            raise RuntimeError('no episode within 300 s')
        signalled = time.monotonic()
        if to_group:
            os.killpg(launcher.pid, signum)
        else:
            os.kill(launcher.pid, signum)
        nodes_gone = launcher_gone = None
        while nodes_gone is None or launcher_gone is None:
            now = time.monotonic() - signalled
            if nodes_gone is None and not any(alive(pid) for pid in pids):
                nodes_gone = now
            if launcher_gone is None and launcher.poll() is not None:
                launcher_gone = now
            if now > 60:
                raise RuntimeError('not stopped within 60 s')
            time.sleep(0.005)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        launcher.wait()
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
        reader_thread.join(timeout=5)
    bags = sorted(bag_dir.glob('*.mcap'))
    finalized = len(bags) == 1 and reader.scan(bags[0]).finalized
    return nodes_gone, None if signum == signal.SIGKILL else launcher_gone, finalized


def main() -> None:
    """Measure each way ``--runs`` times; print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=3)
    parser.add_argument('--only', help='measure only the ways whose name contains this')
    args = parser.parse_args()
    avoid: list[int] = []
    print(f'{"way":<46} {"last node gone (median, max)":>30} {"launcher exited":>22}  '
          'bags finalized')
    with tempfile.TemporaryDirectory(prefix='stop-graph-') as scratch:
        for index, (way, (signum, to_group, ignore_sigint)) in enumerate(WAYS.items()):
            if args.only and args.only not in way:
                continue
            results = [one_stop(signum, to_group, ignore_sigint,
                                pathlib.Path(scratch) / f'{index}-{run}', avoid)
                       for run in range(args.runs)]
            nodes = [r[0] for r in results]
            exits = [r[1] for r in results if r[1] is not None]
            exited = (f'{statistics.median(exits):.2f} s, {max(exits):.2f} s' if exits
                      else 'killed')
            print(f'{way:<46} {statistics.median(nodes):>15.2f} s, {max(nodes):.2f} s '
                  f'{exited:>22}  {sum(r[2] for r in results)}/{len(results)}', flush=True)


if __name__ == '__main__':
    main()
