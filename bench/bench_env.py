#!/usr/bin/env python3
"""Env steps per second: gymnasium-robotics, HandEnv, BatchedHandEnv and raw ``mj_step``.

Run by hand (not a test), e.g.::

    .venv/bin/python bench/bench_env.py --task block --steps 2000 --n-envs 8 16 --json out.json

BatchedHandEnv is measured with each backend (threads, worker processes) and each batch size;
the ceilings are bare ``mj_step`` on the same number of threads, and in as many independent
processes (one model each, no synchronisation at all): what the cores give.

Every path runs the same schedule: episodes of 100 steps, a reset between episodes that is not
timed. The measurements are taken round-robin ``--repeats`` times and the best and the median
of each are reported, so a burst of load from other processes does not favour one path.
"""
from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing
import multiprocessing.connection
import os
import pathlib
import platform
import shlex
import statistics
import sys
import threading
import time
from typing import Callable

import mujoco
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from magcla_ros.core.env.batched_env import (  # noqa: E402
    available_cpus, BACKENDS, BatchedHandEnv)
from magcla_ros.core.env.hand_env import EPISODE_STEPS, HandEnv, N_SUBSTEPS  # noqa: E402
from magcla_ros.core.env.tasks import make_reference_env, TASKS  # noqa: E402

Measurement = Callable[[], float]  # runs the schedule once, returns env steps per second


def load_average() -> str:
    """Return the 1/5/15-minute load averages, as ``uptime`` prints them."""
    try:
        return ', '.join(f'{x:.2f}' for x in os.getloadavg())
    except OSError:
        return 'unknown'


def episodes(steps: int) -> list[int]:
    """Return episode lengths adding up to ``steps`` (100 each, the last one shorter)."""
    lengths = [EPISODE_STEPS] * (steps // EPISODE_STEPS)
    if steps % EPISODE_STEPS:
        lengths.append(steps % EPISODE_STEPS)
    return lengths


def raw_process_worker(connection: multiprocessing.connection.Connection, task: str,
                       seed: int) -> None:
    """Step one model with bare mj_step on command; reply with the seconds the steps took."""
    env = HandEnv(task, seed=seed)
    ctrl = env.action_to_ctrl(np.random.default_rng(seed).uniform(-1.0, 1.0, (EPISODE_STEPS, 20)))
    model, data = env.model, env.data
    connection.send(None)  # ready
    while (lengths := connection.recv()) is not None:
        elapsed = 0.0
        for length in lengths:
            env.reset()
            start = time.perf_counter()
            for t in range(length):
                data.ctrl[:] = ctrl[t]
                mujoco.mj_step(model, data, nstep=N_SUBSTEPS)
            elapsed += time.perf_counter() - start
        connection.send(elapsed)


class RawProcesses:
    """Independent processes stepping their own model: the hardware's ceiling for a batch."""

    def __init__(self, task: str, n_processes: int, seed: int) -> None:
        context = multiprocessing.get_context('spawn')
        self.connections, self.processes = [], []
        for i in range(n_processes):
            parent_end, child_end = context.Pipe()
            process = context.Process(target=raw_process_worker, daemon=True,
                                      args=(child_end, task, seed + i))
            process.start()
            self.connections.append(parent_end)
            self.processes.append(process)
        for connection in self.connections:
            connection.recv()

    def measure(self, steps_each: int) -> float:
        """Run ``steps_each`` steps in every process at once; return total steps per second.

        Each process times its steps only (not its resets); the slowest one sets the rate.
        """
        for connection in self.connections:
            connection.send(episodes(steps_each))
        slowest = max(connection.recv() for connection in self.connections)
        return steps_each * len(self.connections) / slowest

    def close(self) -> None:
        """Stop the processes."""
        for connection in self.connections:
            connection.send(None)
        for process in self.processes:
            process.join(10)


def make_measurements(args: argparse.Namespace) -> tuple[dict[str, Measurement], list]:
    """Build one closure per benchmarked path (steps per second), and what to close after."""
    rng = np.random.default_rng(args.seed)
    actions = rng.uniform(-1.0, 1.0, size=(EPISODE_STEPS, 20))
    batch_actions = rng.uniform(-1.0, 1.0, size=(EPISODE_STEPS, max(args.n_envs), 20))
    reference = make_reference_env(args.task)
    fast = HandEnv(args.task, seed=args.seed)
    raw_env = HandEnv(args.task, seed=args.seed)
    raw_ctrl = raw_env.action_to_ctrl(actions)
    zero_ctrl = raw_env.action_to_ctrl(np.zeros(20))
    n_workers = args.n_threads or available_cpus()
    batched = {(backend, n_envs): BatchedHandEnv(args.task, n_envs, n_workers, backend=backend)
               for n_envs in args.n_envs for backend in args.backends}
    raw_n_envs = max(args.n_envs)
    thread_envs = [HandEnv(args.task, seed=args.seed + i) for i in range(raw_n_envs)]
    raw_processes = RawProcesses(args.task, n_workers, args.seed)

    def reference_env() -> float:
        elapsed = 0.0
        for length in episodes(args.steps):
            reference.reset()
            start = time.perf_counter()
            for t in range(length):
                reference.step(actions[t])
            elapsed += time.perf_counter() - start
        return args.steps / elapsed

    def hand_env(constant: bool) -> Measurement:
        def run() -> float:
            elapsed = 0.0
            zero = np.zeros(20)
            for length in episodes(args.steps):
                fast.reset()
                start = time.perf_counter()
                for t in range(length):
                    fast.step(zero if constant else actions[t])
                elapsed += time.perf_counter() - start
            return args.steps / elapsed
        return run

    def raw_mj_step(constant: bool) -> Measurement:
        def run() -> float:
            model, data = raw_env.model, raw_env.data
            elapsed = 0.0
            for length in episodes(args.steps):
                raw_env.reset()
                data.ctrl[:] = zero_ctrl
                start = time.perf_counter()
                for t in range(length):
                    if not constant:
                        data.ctrl[:] = raw_ctrl[t]
                    mujoco.mj_step(model, data, nstep=N_SUBSTEPS)
                elapsed += time.perf_counter() - start
            return args.steps / elapsed
        return run

    def batched_env(env: BatchedHandEnv) -> Measurement:
        def run() -> float:
            elapsed = 0.0
            batch_steps = max(1, args.steps // env.n_envs)
            for length in episodes(batch_steps):
                env.reset()
                start = time.perf_counter()
                for t in range(length):
                    env.step(batch_actions[t, :env.n_envs])
                elapsed += time.perf_counter() - start
            return batch_steps * env.n_envs / elapsed
        return run

    def raw_threads() -> float:
        """Step each thread's own envs with bare mj_step: the ceiling for the batch."""
        n_threads = min(n_workers, raw_n_envs)
        blocks = np.array_split(np.arange(raw_n_envs), n_threads)
        batch_steps = max(1, args.steps // raw_n_envs)
        elapsed = 0.0

        def work(block: np.ndarray, length: int) -> None:
            for t in range(length):
                for i in block:
                    env = thread_envs[i]
                    env.data.ctrl[:] = raw_ctrl[t]
                    mujoco.mj_step(env.model, env.data, nstep=N_SUBSTEPS)

        for length in episodes(batch_steps):
            for env in thread_envs:
                env.reset()
            threads = [threading.Thread(target=work, args=(block, length)) for block in blocks]
            start = time.perf_counter()
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            elapsed += time.perf_counter() - start
        return batch_steps * raw_n_envs / elapsed

    measurements: dict[str, Measurement] = {}
    if not args.skip_reference:
        measurements['gymnasium-robotics env'] = reference_env
    measurements.update({
        'HandEnv (random actions)': hand_env(constant=False),
        'raw mj_step (same ctrl as random actions)': raw_mj_step(constant=False),
        'HandEnv (zero action)': hand_env(constant=True),
        'raw mj_step (constant ctrl)': raw_mj_step(constant=True),
        f'raw mj_step n={raw_n_envs} on {n_workers} threads': raw_threads,
        f'raw mj_step in {n_workers} independent processes': (
            lambda: raw_processes.measure(max(1, args.steps // n_workers))),
    })
    for (backend, n_envs), env in batched.items():
        measurements[f'BatchedHandEnv {backend} n={n_envs} workers={env.n_threads}'] = (
            batched_env(env))
    return measurements, [*batched.values(), raw_processes]


def sync_cost_us(env: BatchedHandEnv, rounds: int = 2000) -> float:
    """Return the microseconds of one hand-out-and-wait over the workers with no env work.

    Process backend: a one-byte round trip to every worker process; thread backend: handing
    every env index to the pool with a no-op. Internals, on purpose: this is the bare price.
    """
    if env._workers is not None:
        run = env._workers.ping
    else:
        def run() -> None:
            env._run_all(lambda i: None)
    start = time.perf_counter()
    for _ in range(rounds):
        run()
    return 1e6 * (time.perf_counter() - start) / rounds


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, optionally write JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--task', default='block', choices=sorted(TASKS))
    parser.add_argument('--steps', type=int, default=2000,
                        help='env steps per measurement (default 2000)')
    parser.add_argument('--n-envs', type=int, nargs='+', default=[8],
                        help='batch sizes (default 8)')
    parser.add_argument('--n-threads', type=int, default=None,
                        help='workers (threads or processes) of the batched env (default: all '
                        'CPUs)')
    parser.add_argument('--backends', nargs='+', default=list(BACKENDS), choices=BACKENDS,
                        help='BatchedHandEnv backends to measure (default: all)')
    parser.add_argument('--repeats', type=int, default=3,
                        help='round-robin repetitions; best and median reported (default 3)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--skip-reference', action='store_true',
                        help='leave out the (slow) gymnasium-robotics env')
    parser.add_argument('--json', type=pathlib.Path, default=None, help='write results here')
    args = parser.parse_args(argv)
    if args.steps < 1 or min(args.n_envs) < 1 or args.repeats < 1:
        parser.error('--steps, --n-envs and --repeats must be positive')

    command = ' '.join(shlex.quote(a) for a in [sys.executable, *sys.argv])
    print(f'date: {datetime.datetime.now().astimezone().isoformat(timespec="seconds")}')
    print(f'command: {command}')
    print(f'host: {platform.node()}  cpus: {available_cpus()}  mujoco {mujoco.__version__}  '
          f'numpy {np.__version__}')
    load_before = load_average()
    print(f'load average before: {load_before}')

    measurements, to_close = make_measurements(args)
    samples: dict[str, list[float]] = {name: [] for name in measurements}
    sync_us: dict[str, list[float]] = {}
    try:
        for _ in range(args.repeats):
            for name, run in measurements.items():
                samples[name].append(run())
            for env in to_close[:-1]:
                if env.n_envs == min(args.n_envs):
                    sync_us.setdefault(f'{env.backend} n={env.n_envs}', []).append(
                        sync_cost_us(env))
    finally:
        for resource in to_close:
            resource.close()
    load_after = load_average()

    best = {name: max(values) for name, values in samples.items()}
    median = {name: statistics.median(values) for name, values in samples.items()}
    width = max(len(name) for name in samples)
    print(f'\n{"path":<{width}}  {"best steps/s":>12}  {"median":>10}')
    for name in samples:
        print(f'{name:<{width}}  {best[name]:>12.1f}  {median[name]:>10.1f}')

    names = list(samples)
    single = best['HandEnv (random actions)']
    raw_single = best['raw mj_step (same ctrl as random actions)']
    raw_processes_name = next(n for n in names if n.endswith('independent processes'))
    ceiling = best[raw_processes_name]
    ratios = {
        'HandEnv / raw mj_step, constant ctrl (target >= 0.85)':
            best['HandEnv (zero action)'] / best['raw mj_step (constant ctrl)'],
        'HandEnv / raw mj_step, same random ctrl (target >= 0.85)':
            best['HandEnv (random actions)'] / best['raw mj_step (same ctrl as random actions)'],
        'raw threads / raw mj_step':
            best[next(n for n in names if n.startswith('raw mj_step n='))] / raw_single,
        'raw processes / raw mj_step (the cores\' ceiling)': ceiling / raw_single,
    }
    for name in names:
        if name.startswith('BatchedHandEnv'):
            ratios[f'{name} / HandEnv, random actions (target >= 1.7)'] = best[name] / single
    # What a batch step costs beyond the ceiling's time for the same env steps: the price of
    # synchronising the workers (and of their uneven shares), per batch step.
    overhead_us = {}
    for (backend, n_envs) in ((b, n) for n in args.n_envs for b in args.backends):
        name = next(n for n in names if n.startswith(f'BatchedHandEnv {backend} n={n_envs} '))
        overhead_us[name] = 1e6 * n_envs * (1.0 / best[name] - 1.0 / ceiling)
    if 'gymnasium-robotics env' in best:
        ratios['HandEnv / gymnasium-robotics env'] = (
            best['HandEnv (random actions)'] / best['gymnasium-robotics env'])
    print()
    for name, value in ratios.items():
        print(f'{name}: {value:.3f}')
    print('\nsynchronisation per batch step, no env work (best):')
    for name, values in sync_us.items():
        print(f'{name}: {min(values):.1f} us')
    print('\nper batch step, beyond the independent processes\' time for the same env steps:')
    for name, value in overhead_us.items():
        print(f'{name}: {value:.0f} us')
    print(f'\nload average after: {load_after}  (2 cores are shared with other work; '
          'the ratios come from round-robin best-of runs)')

    if args.json is not None:
        args.json.write_text(json.dumps({
            'date': datetime.datetime.now().astimezone().isoformat(timespec='seconds'),
            'command': command,
            'args': {k: (str(v) if isinstance(v, pathlib.Path) else v)
                     for k, v in vars(args).items()},
            'cpus': available_cpus(),
            'load_average_before': load_before,
            'load_average_after': load_after,
            'steps_per_s': samples,
            'best_steps_per_s': best,
            'median_steps_per_s': median,
            'ratios': ratios,
            'batch_step_overhead_us': overhead_us,
            'sync_us': sync_us,
        }, indent=2) + '\n')
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
