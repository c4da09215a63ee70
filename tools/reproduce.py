"""Start or resume the paper's eight training runs, one after the other; export and evaluate.

Runs, in this order (the most important first): MAGCLA+SHER, DDPG+HER, MAGCLA+HER, MADDPG+SHER
on ``block``, then the same four on ``egg``; seeds from ``--seeds``. For each one this calls

    magcla train --task T --algo A --replay R --seed S --preset P --run-dir runs/T-A-R-sS \
        --resume --export models/T-A-R[-sS]
    magcla eval models/T-A-R[-sS] --trials 100 --malfunction all \
        --json results/T-A-R-sS/eval.json --markdown results/T-A-R-sS/table1.md

skipping a run whose export already holds the preset's epochs and an evaluation. The log of
each run (``progress.csv``, TensorBoard events) is copied to ``results/T-A-R-sS/``. Killed at
any point, it picks up where it stopped the next time (``--resume``); a run folder only
lives on the machine that wrote it, because replay buffers are not committed.

    .venv/bin/python tools/reproduce.py                 # everything, seed 0, paper schedule
    .venv/bin/python tools/reproduce.py --only block-magcla-sher --epochs 200
    nohup .venv/bin/python tools/reproduce.py > runs/reproduce.log 2>&1 &
"""
from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = (('magcla', 'sher'), ('ddpg', 'her'), ('magcla', 'her'), ('maddpg', 'sher'))
TASKS = ('block', 'egg')


def magcla(*args: str) -> None:
    """Run ``magcla`` from the venv; stop on failure."""
    command = [str(REPO / '.venv' / 'bin' / 'magcla'), *args]
    print('$', ' '.join(command), flush=True)
    subprocess.run(command, check=True, cwd=REPO)


def exported_epochs(model: pathlib.Path) -> int | None:
    """Epochs the exported policy in ``model`` was trained for, None if there is none."""
    manifest = model / 'manifest.json'
    if not manifest.exists():
        return None
    return int(json.loads(manifest.read_text()).get('training', {}).get('epochs', 0))


def main() -> int:
    """Start or resume every selected run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--preset', default='paper', help='config/train.yaml preset')
    parser.add_argument('--epochs', type=int, default=None, help="override the preset's epochs")
    parser.add_argument('--seeds', type=int, nargs='+', default=[0])
    parser.add_argument('--only', nargs='+', default=None,
                        help='runs to do, as task-algo-replay (block-magcla-sher ...)')
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from magcla_ros.core.train_config import load_train_config

    epochs = args.epochs or load_train_config(args.preset).epochs
    for task in TASKS:
        for algo, replay in CONFIGS:
            name = f'{task}-{algo}-{replay}'
            if args.only and name not in args.only:
                continue
            for seed in args.seeds:
                run = f'{name}-s{seed}'
                model = REPO / 'models' / (name if seed == 0 else run)
                results = REPO / 'results' / run
                if exported_epochs(model) == epochs and (results / 'eval.json').exists():
                    print(f'{run}: done ({epochs} epochs, evaluated)', flush=True)
                    continue
                extra = ['--epochs', str(epochs)] if args.epochs else []
                magcla('train', '--task', task, '--algo', algo, '--replay', replay, '--seed',
                       str(seed), '--preset', args.preset, '--run-dir', f'runs/{run}',
                       '--resume', '--export', str(model.relative_to(REPO)), '--no-progress',
                       *extra)
                results.mkdir(parents=True, exist_ok=True)
                for item in ('progress.csv', 'run.json'):
                    shutil.copy(REPO / 'runs' / run / item, results / item)
                shutil.copytree(REPO / 'runs' / run / 'tb', results / 'tb', dirs_exist_ok=True)
                magcla('eval', str(model.relative_to(REPO)), '--trials', '100',
                       '--malfunction', 'all', '--workers', '2', '--no-progress',
                       '--json', str(results / 'eval.json'),
                       '--markdown', str(results / 'table1.md'))
    return 0


if __name__ == '__main__':
    sys.exit(main())
