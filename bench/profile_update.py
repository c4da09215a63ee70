"""Where one learner update spends its time: torch.profiler tables by op and by input shape.

    .venv/bin/python bench/profile_update.py --algo magcla --replay sher --precision bf16

Builds a hand-sized learner and replay buffer as ``bench_update.py`` does, times ``--updates``
updates (ms per update), then profiles 20 more and prints the ops by self CPU time and the
largest copies, matmuls and element-wise passes by input shape (milliseconds per update).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.profiler import profile, ProfilerActivity

from bench_update import (filled_buffer, GOAL_DIM, HAND_ACTUATORS, N_ACT, OBS_DIM,
                          sparse_reward)
from magcla_ros.core.env.hand import build_partition, load_yaml
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.replay import HindsightSampler
from magcla_ros.core.learning.train_config import TrainConfig

SHAPE_OPS = ('aten::copy_', 'aten::baddbmm', 'aten::bmm', 'aten::clamp_min_',
             'aten::threshold_backward', 'aten::_fused_adam_')


def main() -> None:
    """Time and profile updates of one configuration."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--algo', default='magcla')
    parser.add_argument('--replay', default='sher')
    parser.add_argument('--precision', default='bf16')
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--updates', type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    hand = build_partition(HAND_ACTUATORS, np.tile([-1.0, 1.0], (N_ACT, 1)),
                           load_yaml('hand.yaml'))
    layout = ObservationLayout(hand, args.algo, OBS_DIM, GOAL_DIM)
    sampler = HindsightSampler(sparse_reward, 4, args.replay == 'sher', layout.n_agents)
    buffer, rng = filled_buffer(200), np.random.default_rng(0)
    batches = [sampler.sample(buffer, 256, rng) for _ in range(8)]
    config = TrainConfig(algo=args.algo, replay=args.replay, precision=args.precision)
    learner = MultiAgentDDPG(layout, config, device='cpu')
    for i in range(10):
        learner.update(batches[i % 8])
    start = time.perf_counter()
    for i in range(args.updates):
        learner.update(batches[i % 8])
    print(f'{args.algo}+{args.replay} {args.precision}, {args.threads} thread(s): '
          f'{(time.perf_counter() - start) / args.updates * 1e3:.2f} ms per update')
    profiled = 20
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for i in range(profiled):
            learner.update(batches[i % 8])
    print(prof.key_averages().table(sort_by='self_cpu_time_total', row_limit=20))
    rows = [event for event in prof.key_averages(group_by_input_shape=True)
            if event.key in SHAPE_OPS]
    print('by input shape (ms per update):')
    for event in sorted(rows, key=lambda e: -e.self_cpu_time_total)[:20]:
        print(f'  {event.key:26} {event.count // profiled:4} calls '
              f'{event.self_cpu_time_total / profiled / 1000:7.3f} ms  '
              f'{str(event.input_shapes)[:90]}')


if __name__ == '__main__':
    main()
