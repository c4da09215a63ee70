"""Fault-aware training on the toy task: a healthy-trained and a fault-trained run, per seed.

    nice -n 5 .venv/bin/python tools/toy_fault_training.py --seeds 0,1,2

For each seed trains two runs alike but for ``train_faults`` (0 and 1.0: every exploration
episode has one agent disabled from a random step on) with the budget of
``test/test_fault_training.py::test_training_with_faults_improves_success_under_a_fault``
(10 epochs x 10 cycles x 12 updates, 64 x 64 networks, one torch thread), evaluates both on
the first 100 test trials healthy and with each agent disabled (from step 0), and prints one
markdown row per run and the N-1 chi-squared p of the pooled success under a fault.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile

REPO = pathlib.Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    """Train, evaluate and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seeds', default='0', help='comma list of seeds (default 0)')
    parser.add_argument('--rate', type=float, default=1.0, help='train_faults of the second run')
    args = parser.parse_args(argv)
    sys.path[:0] = [str(REPO), str(REPO / 'test')]
    import torch
    from test_fault_training import TOY_FAULT_BUDGET   # the test's budget, not a copy

    from magcla_ros.core.evaluation import evaluate
    from magcla_ros.core.evaluation.stats import n_minus_1_chi_squared
    from magcla_ros.core.learning.train_config import load_train_config
    from magcla_ros.core.training.loop import train

    torch.set_num_threads(1)
    trials = evaluate.test_seeds(100)
    print('| seed | train_faults | healthy sr | a | b | c | under a fault | p |')
    print('|---|---|---|---|---|---|---|---|')
    with tempfile.TemporaryDirectory() as folder:
        for seed in (int(s) for s in args.seeds.split(',')):
            pooled = {}
            for rate in (0.0, args.rate):
                run = pathlib.Path(folder) / f's{seed}-{rate}'
                config = load_train_config('smoke', {**TOY_FAULT_BUDGET, 'seed': seed,
                                                     'train_faults': rate})
                train(config, run, export_dir=run / 'model', progress_bar=False)
                outcomes = evaluate.run_trials(run / 'model', 'toy', ['none', 'a', 'b', 'c'],
                                               trials)
                pooled[rate] = sum(sum(outcomes[agent]) for agent in 'abc')
                p = ''
                if rate:
                    _, p_value = n_minus_1_chi_squared([[pooled[rate], 300 - pooled[rate]],
                                                        [pooled[0.0], 300 - pooled[0.0]]])
                    p = f'{p_value:.2g}'
                rates = ' | '.join(f'{sum(outcomes[m]) / 100:.2f}' for m in ('none', *'abc'))
                print(f'| {seed} | {rate} | {rates} | {pooled[rate] / 300:.2f} | {p} |',
                      flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
