"""Benchmark of one learner update (by hand, not a test): updates per second.

In one run: every algorithm (magcla, maddpg, ddpg) x replay (sher, her) x network (batched
StackedMLP vs the per-agent loop of separate nn.Linear modules) x precision (fp32, bf16), with
the hand's dimensions (obs 61, goal 7, 20 actuators, 3 x 256 hidden) and batch 256. Prints a
table of updates/s and ms per update with ratios batched / loop and bf16 / fp32, the time of one
replay sample, and the machine's state (date, command, torch threads, AMX, ``uptime`` load before
and after: other work on the cores makes the numbers low).

    .venv/bin/python bench/bench_update.py [--seconds 1.5] [--threads N] [--batch-size 256]
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import sys
import time
from typing import Callable

import numpy as np
import torch

from magcla_ros.core.env.hand import build_partition, load_yaml
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.replay import EpisodeBatch, EpisodeReplayBuffer, HindsightSampler
from magcla_ros.core.learning.torch_settings import cpu_has_amx
from magcla_ros.core.learning.train_config import TrainConfig

HAND_ACTUATORS = ('A_WRJ1', 'A_WRJ0', 'A_FFJ3', 'A_FFJ2', 'A_FFJ1', 'A_MFJ3', 'A_MFJ2',
                  'A_MFJ1', 'A_RFJ3', 'A_RFJ2', 'A_RFJ1', 'A_LFJ4', 'A_LFJ3', 'A_LFJ2', 'A_LFJ1',
                  'A_THJ4', 'A_THJ3', 'A_THJ2', 'A_THJ1', 'A_THJ0')
OBS_DIM, GOAL_DIM, N_ACT, HORIZON = 61, 7, 20, 100


def sparse_reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Stand-in for the hand's reward: same cost class (a distance and a threshold)."""
    return -(np.linalg.norm(achieved - desired, axis=-1) > 0.1).astype(np.float32)


def filled_buffer(n_episodes: int, seed: int = 0) -> EpisodeReplayBuffer:
    """Return a buffer of ``n_episodes`` random hand-sized episodes."""
    rng = np.random.default_rng(seed)
    buffer = EpisodeReplayBuffer(n_episodes * HORIZON, HORIZON, OBS_DIM, GOAL_DIM, N_ACT)
    buffer.store(EpisodeBatch(
        rng.normal(size=(n_episodes, HORIZON + 1, OBS_DIM)),
        rng.normal(size=(n_episodes, HORIZON + 1, GOAL_DIM)),
        rng.normal(size=(n_episodes, HORIZON, GOAL_DIM)),
        rng.uniform(-1, 1, (n_episodes, HORIZON, N_ACT))))
    return buffer


def time_per_call(function: Callable[[], object], seconds: float, warmup: int = 3
                  ) -> float:
    """Return calls per second: 1 / the median time of one call, over at least ``seconds``.

    The median, because other work on shared cores makes single calls 10x slower at times.
    """
    for _ in range(warmup):
        function()
    times: list[float] = []
    start = time.perf_counter()
    while time.perf_counter() - start < seconds or len(times) < 5:
        begin = time.perf_counter()
        function()
        times.append(time.perf_counter() - begin)
    return 1.0 / float(np.median(times))


def main() -> None:
    """Time every configuration and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=1.5, help='timing per configuration')
    parser.add_argument('--threads', type=int, default=None, help='torch intra-op threads')
    parser.add_argument('--batch-size', type=int, default=256)
    parser.add_argument('--algos', default='magcla,maddpg,ddpg')
    parser.add_argument('--device', default='cpu')
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    load = os.getloadavg() if hasattr(os, 'getloadavg') else (float('nan'),) * 3
    print(f'date: {datetime.datetime.now().isoformat(timespec="seconds")}')
    print(f'command: {shlex.join([sys.executable, *sys.argv])}')
    print(f'torch {torch.__version__}, threads {torch.get_num_threads()}, '
          f'cpu capability {torch.backends.cpu.get_cpu_capability()}, '
          f'AMX detected: {cpu_has_amx()}, device {args.device}, {platform.processor() or "?"}'
          f', cores {os.cpu_count()}')
    print(f'uptime load (1/5/15 min): {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} '
          '(other work on the cores lowers every number)')
    print(f'batch {args.batch_size}, hidden 3 x 256, obs {OBS_DIM}, goal {GOAL_DIM}, '
          f'actions {N_ACT}; timing {args.seconds:.1f} s per row\n')

    hand = build_partition(HAND_ACTUATORS, np.tile([-1.0, 1.0], (N_ACT, 1)),
                           load_yaml('hand.yaml'))
    buffer = filled_buffer(200)
    rng = np.random.default_rng(0)
    results: dict[tuple[str, str, str, str], float] = {}
    sample_ms: dict[tuple[str, str], float] = {}
    header = (f'{"algo":7} {"replay":6} {"precision":9} {"batched/s":>10} {"batched ms":>10} '
              f'{"loop/s":>8} {"loop ms":>8} {"batched/loop":>12} {"sample ms":>9}')
    print(header)
    print('-' * len(header))
    for algo in args.algos.split(','):
        for replay in ('sher', 'her'):
            layout = ObservationLayout(hand, algo, OBS_DIM, GOAL_DIM)
            sampler = HindsightSampler(sparse_reward, 4, replay == 'sher', layout.n_agents)
            batches = [sampler.sample(buffer, args.batch_size, rng) for _ in range(8)]
            sample_rate = time_per_call(lambda: sampler.sample(buffer, args.batch_size, rng),
                                        min(args.seconds, 0.5))
            sample_ms[algo, replay] = 1000.0 / sample_rate
            for precision in ('fp32', 'bf16'):
                for network in ('stacked', 'loop'):
                    config = TrainConfig(algo=algo, replay=replay, precision=precision)
                    learner = MultiAgentDDPG(layout, config, device=args.device,
                                             network=network)
                    counter = iter(range(10 ** 9))

                    def one_update() -> None:
                        learner.update(batches[next(counter) % len(batches)])

                    results[algo, replay, precision, network] = time_per_call(one_update,
                                                                              args.seconds)
                batched = results[algo, replay, precision, 'stacked']
                loop = results[algo, replay, precision, 'loop']
                print(f'{algo:7} {replay:6} {precision:9} {batched:10.1f} {1e3 / batched:10.2f} '
                      f'{loop:8.1f} {1e3 / loop:8.2f} {batched / loop:11.2f}x '
                      f'{sample_ms[algo, replay]:9.2f}', flush=True)

    print('\nbf16 / fp32 (batched, loop):')
    for algo in args.algos.split(','):
        for replay in ('sher', 'her'):
            ratios = [results[algo, replay, 'bf16', network]
                      / results[algo, replay, 'fp32', network] for network in ('stacked', 'loop')]
            print(f'  {algo:7} {replay:5} {ratios[0]:5.2f}x {ratios[1]:5.2f}x')
    best = {key[:2]: max(results[(*key[:2], p, 'stacked')] for p in ('fp32', 'bf16'))
            / max(results[(*key[:2], p, 'loop')] for p in ('fp32', 'bf16'))
            for key in results}
    print('\nbest batched / best loop (target >= 3x for the multi-agent algorithms):')
    for (algo, replay), ratio in best.items():
        print(f'  {algo:7} {replay:5} {ratio:5.2f}x')
    load = os.getloadavg() if hasattr(os, 'getloadavg') else (float('nan'),) * 3
    print(f'\nuptime load after (1/5/15 min): {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}')


if __name__ == '__main__':
    main()
