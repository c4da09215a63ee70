"""The CPU's fp32 matmul rate on the shapes of a four-worker update, against its FMA peak.

An update of the hand's MAGCLA learner is a chain of stacked (batched) matmuls: six agents, a
batch of 1,024 rows (``--preset paper-4w``; 256 for the one-worker schedule), 256-wide hidden
layers. This times ``torch.bmm`` on those shapes, on 1 and 2 intra-op threads, and prints
GFLOP/s, so a run's pace on a new machine can be told apart: a slow CPU (a bench that is slow
too) or a slow code path (a bench that is fast while training is slow).

    .venv/bin/python bench/bench_matmul.py --repeats 20

Stop training meanwhile (``kill -STOP``; ``kill -CONT`` after), or the cores are shared and the
rates are too. The peak printed next to them is an estimate from ``--ghz`` and ``--flops-per-
cycle`` (16 fp32 FLOP per cycle for two 128-bit FMA pipes, as Zen 1; 32 for two 256-bit ones).
"""
from __future__ import annotations

import argparse
import time

import torch

# (agents, rows, in, out): a critic's first layer (observation, goal and all actions in:
# 61 + 7 + 20 wide), its hidden layers, the same as one unstacked matmul, and the hidden
# layers at the one-worker batch.
SHAPES: tuple[tuple[int, int, int, int], ...] = (
    (6, 1024, 88, 256), (6, 1024, 256, 256), (1, 6144, 256, 256), (6, 256, 256, 256))


def gflops(shape: tuple[int, int, int, int], repeats: int) -> float:
    """Best-of-three mean GFLOP/s of ``torch.bmm`` on ``shape``, ``repeats`` calls each."""
    agents, rows, width_in, width_out = shape
    left = torch.randn(agents, rows, width_in)
    right = torch.randn(agents, width_in, width_out)
    for _ in range(3):
        torch.bmm(left, right)
    best = float('inf')
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(repeats):
            torch.bmm(left, right)
        best = min(best, (time.perf_counter() - start) / repeats)
    return 2 * agents * rows * width_in * width_out / best / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=20, help='calls per timing')
    parser.add_argument('--threads', type=int, nargs='+', default=[1, 2])
    parser.add_argument('--ghz', type=float, default=None,
                        help='clock for the peak estimate (default: none printed)')
    parser.add_argument('--flops-per-cycle', type=int, default=16,
                        help='fp32 FLOP per cycle per core for the peak estimate')
    args = parser.parse_args()
    print(f'torch {torch.__version__}, CPU capability '
          f'{torch.backends.cpu.get_cpu_capability()}')
    for threads in args.threads:
        torch.set_num_threads(threads)
        peak = (f', peak estimate {args.ghz * args.flops_per_cycle * threads:.0f}'
                if args.ghz else '')
        for shape in SHAPES:
            print(f'{threads} thread(s) bmm {shape}: {gflops(shape, args.repeats):6.1f} '
                  f'GFLOP/s{peak}')


if __name__ == '__main__':
    main()
