"""Does a run resumed from a lifeboat end within noise of the same run uninterrupted?

    .venv/bin/python tools/lifeboat_check.py --task egg --algo ddpg --replay her \
        --seeds 0 1 2 --epochs 60 --at 30 --full-seeds 0 --out results/lifeboat-check

Per seed, the reference trains to epoch ``--at`` and leaves its lifeboat there (``magcla train
--lifeboat``; for ``--full-seeds`` also one with the target networks and Adam states,
``contents='full'``), then goes on to ``--epochs`` from its own checkpoint, which is bit for bit
the uninterrupted run. Each lifeboat then trains a new run folder from ``--at`` to ``--epochs``,
as on a machine where the run folder is gone. Every run is exported and tested on the 100 fixed
test trials. Writes, under ``--out``: each run's progress.csv and sessions.csv, summary.json
(test successes per run, the N-1 chi-squared p of each lifeboat run against its reference, the
validation and loss rows after the resume) and lifeboat-check.png (validation success, critic
loss and Q against epochs). One torch and one env thread per run (the other core trains).
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import shutil
import subprocess
import sys
import tempfile

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
ARMS = ('reference', 'lifeboat', 'lifeboat-full')


def magcla(*args: str) -> None:
    """Run ``magcla`` from the venv on one core; raise on failure."""
    command = [str(REPO / '.venv' / 'bin' / 'magcla'), *args]
    print('$', ' '.join(command), flush=True)
    subprocess.run(command, check=True, cwd=REPO)


def train_args(args: argparse.Namespace, seed: int, run_dir: pathlib.Path, epochs: int,
               lifeboat: pathlib.Path) -> list[str]:
    """``magcla train`` arguments of one run of the check."""
    return ['train', '--task', args.task, '--algo', args.algo, '--replay', args.replay,
            '--seed', str(seed), '--preset', args.preset, '--epochs', str(epochs),
            '--run-dir', str(run_dir), '--resume', '--lifeboat', str(lifeboat),
            '--set', f'lifeboat_every={args.at}', '--threads', '1', '--env-threads', '1',
            '--no-progress']


def rows(path: pathlib.Path) -> list[dict[str, str]]:
    """The rows of a CSV file."""
    with open(path, newline='') as stream:
        return list(csv.DictReader(stream))


def main(argv: list[str] | None = None) -> int:
    """Train every arm of every seed, test them, write the summary and the plot."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--task', default='egg')
    parser.add_argument('--algo', default='ddpg')
    parser.add_argument('--replay', default='her')
    parser.add_argument('--preset', default='paper')
    parser.add_argument('--seeds', type=int, nargs='+', default=[0])
    parser.add_argument('--full-seeds', type=int, nargs='*', default=[0],
                        help='seeds that also resume from a full lifeboat (targets, Adam)')
    parser.add_argument('--epochs', type=int, default=60)
    parser.add_argument('--at', type=int, default=30, help='epoch of the lifeboat')
    parser.add_argument('--out', type=pathlib.Path, default=REPO / 'results' / 'lifeboat-check')
    args = parser.parse_args(argv)
    from magcla_ros.core.evaluation import evaluate
    from magcla_ros.core.evaluation.stats import generalizability_p
    from magcla_ros.core.training.lifeboat import write_lifeboat

    args.out.mkdir(parents=True, exist_ok=True)
    # Runs of earlier invocations (other seeds, other sessions) stay; a seed whose arms are all
    # there is not trained again.
    summary_file = args.out / 'summary.json'
    summary: dict[str, object] = (json.loads(summary_file.read_text()) if summary_file.exists()
                                  else {'runs': {}})
    command = ' '.join(['tools/lifeboat_check.py', *(sys.argv[1:] if argv is None else argv)])
    summary.setdefault('commands', []).append(command)  # type: ignore[union-attr]
    runs: dict[str, dict[str, object]] = summary['runs']  # type: ignore[assignment]
    trials = evaluate.test_seeds(100)
    with tempfile.TemporaryDirectory() as scratch:
        work = pathlib.Path(scratch)
        for seed in args.seeds:
            name = f'{args.task}-{args.algo}-{args.replay}-s{seed}'
            wanted = ['reference', 'lifeboat'] + (['lifeboat-full'] if seed in args.full_seeds
                                                  else [])
            if all(f'{name}-{arm}' in runs for arm in wanted):
                print(f'{name}: done before, in {summary_file}', flush=True)
                continue
            reference = work / f'{name}-reference'
            boats = {'lifeboat': work / f'{name}.lifeboat.safetensors',
                     'lifeboat-full': work / f'{name}.lifeboat-full.safetensors'}
            magcla(*train_args(args, seed, reference, args.at, work / 'reference-boat'))
            shutil.copy(work / 'reference-boat', boats['lifeboat'])
            arms = ['reference', 'lifeboat']
            if seed in args.full_seeds:
                write_lifeboat(reference, boats['lifeboat-full'], contents='full')
                arms.append('lifeboat-full')
            for arm in arms:
                run_dir = reference if arm == 'reference' else work / f'{name}-{arm}'
                boat = work / 'reference-boat' if arm == 'reference' else boats[arm]
                model = work / f'{name}-{arm}-model'
                magcla(*train_args(args, seed, run_dir, args.epochs, boat),
                       '--export', str(model))
                outcomes = evaluate.run_trials(model, args.task, ['none'], trials)['none']
                for file in ('progress.csv', 'sessions.csv'):
                    shutil.copy(run_dir / file, args.out / f'{name}-{arm}.{file}')
                progress = rows(run_dir / 'progress.csv')
                runs[f'{name}-{arm}'] = {
                    'seed': seed, 'arm': arm, 'lifeboat_bytes': boat.stat().st_size,
                    'test_successes': int(sum(outcomes)), 'test_trials': len(outcomes),
                    'after_resume': [{k: row[k] for k in ('epoch', 'validation_success',
                                                          'critic_loss', 'q_mean')}
                                     for row in progress if int(row['epoch']) > args.at],
                }
                if arm != 'reference':
                    ref = runs[f'{name}-reference']
                    runs[f'{name}-{arm}']['p_vs_reference'] = generalizability_p(
                        int(sum(outcomes)), len(outcomes), int(ref['test_successes']),
                        int(ref['test_trials']))
                summary_file.write_text(json.dumps(summary, indent=2) + '\n')
    summary_file.write_text(json.dumps(summary, indent=2) + '\n')
    plot(args.out, args.at)
    return 0


def plot(out: pathlib.Path, at: int) -> None:
    """Validation success, critic loss and Q of every run against epochs, one panel each."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(15, 4))
    styles = {'reference': '-', 'lifeboat': '--', 'lifeboat-full': ':'}
    for path in sorted(out.glob('*.progress.csv')):
        run = path.name.removesuffix('.progress.csv')
        arm = next(a for a in reversed(ARMS) if run.endswith(a))
        data = rows(path)
        epochs = [int(r['epoch']) for r in data]
        validated = [(int(r['epoch']), float(r['validation_success'])) for r in data
                     if r['validation_success']]
        axes[0].plot(*zip(*validated), styles[arm], label=run)
        axes[1].plot(epochs, [float(r['critic_loss']) for r in data], styles[arm])
        axes[2].plot(epochs, [float(r['q_mean']) for r in data], styles[arm])
    for axis, title in zip(axes, ('validation success', 'critic loss', 'mean Q')):
        axis.axvline(at, color='grey', linewidth=0.8)
        axis.set_title(title)
        axis.set_xlabel('epoch')
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(out / 'lifeboat-check.png', dpi=110)


if __name__ == '__main__':
    sys.exit(main())
