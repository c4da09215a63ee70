"""The success of policies that learned nothing, on the fixed test set: a task's floor.

    .venv/bin/python tools/success_floor.py --trials 50 --tasks egg,egg-xyz,block

For each task, the first ``--trials`` test seeds (the evaluator's) are run with the hand held
still (every actuator at 0, the middle of its range) and with uniform random actions (seeded),
and the successes are printed. A training run's validation success is evidence of learning
only above this floor: the egg check of the experiments issue (a run still at 0.0 at epoch
100) reads 0.0 against it.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]


def main() -> int:
    """Run the floors and print one line per task and policy."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--trials', type=int, default=50, help='test seeds per policy')
    parser.add_argument('--tasks', default='egg,egg-xyz,block', help='comma list of tasks')
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from magcla_ros.core.env.tasks import get_task
    from magcla_ros.core.evaluation import evaluate

    tasks = [task.strip() for task in args.tasks.split(',') if task.strip()]
    try:  # before the first task's trials, not after them
        evaluate.test_seeds(args.trials)
        if not tasks:
            raise ValueError('--tasks names no task')
        for task in tasks:
            get_task(task)
    except ValueError as error:
        print(f'success_floor: {error}', file=sys.stderr)
        return 2
    for task in tasks:
        env = evaluate.make_single_env(task)
        steps, is_success = evaluate.episode_steps(task), evaluate.success_function(task)
        n_actuators = env.partition.n_actuators
        rng = np.random.default_rng(0)
        policies = {
            'still': lambda obs, goal, previous: np.zeros(n_actuators, np.float32),
            'uniform random': lambda obs, goal, previous: rng.uniform(
                -1.0, 1.0, n_actuators).astype(np.float32),
        }
        for name, policy in policies.items():
            start = time.monotonic()
            successes = sum(
                evaluate.run_trial(policy, env, seed, (), steps, is_success).success
                for seed in evaluate.test_seeds(args.trials))
            print(f'{task}: {name}: {successes}/{args.trials} test trials succeeded '
                  f'({time.monotonic() - start:.0f} s)', flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
