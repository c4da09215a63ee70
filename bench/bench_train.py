"""Training speed: a few epochs of the paper's schedule per configuration, extrapolated to 400.

Each configuration runs in its own child process (``--one``), one after the other, so their
peak RSS is their own and they never share the cores. Printed per configuration: seconds per
epoch without validation, seconds per 50-trial validation, the extrapolation to the whole
schedule (400 epochs, a validation every 5), env steps/s inside training, updates/s, peak RSS,
and the epoch profile (where the time went). Ratios are taken between rows of the same run.

    .venv/bin/python bench/bench_train.py --epochs 2                      # default rows
    .venv/bin/python bench/bench_train.py --epochs 2 --rows 'magcla sher bf16 overlap'

``--side-by-side ROW ...`` also runs each of those rows as ``--copies`` (2) processes at the
same time, the way ``tools/reproduce.py --parallel 2`` runs the campaign, and prints the
aggregate throughput (epochs per hour over all copies) against each row run alone:

    .venv/bin/python bench/bench_train.py --epochs 2 \
        --rows 'magcla sher bf16 sequential 2 threads' \
        --side-by-side 'magcla sher bf16 sequential'
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time

# name -> (preset, overrides)
SEQUENTIAL_1 = {'precision': 'bf16', 'threads': 1, 'overlap_collection': False}
OVERLAP_1 = {'precision': 'bf16', 'threads': 1, 'overlap_collection': True}
DEFAULT = {'precision': 'bf16', 'threads': None, 'overlap_collection': False}  # train.yaml's
ROWS: dict[str, tuple[str, dict[str, object]]] = {
    'magcla sher fp32 sequential': ('paper', {'precision': 'fp32', 'threads': 1,
                                              'overlap_collection': False}),
    'magcla sher bf16 sequential': ('paper', SEQUENTIAL_1),
    'magcla sher bf16 overlap': ('paper', OVERLAP_1),
    'magcla sher bf16 sequential 2 threads': ('paper', DEFAULT),
    'maddpg sher bf16 sequential 2 threads': ('paper', {**DEFAULT, 'algo': 'maddpg'}),
    'ddpg her bf16 sequential 2 threads': ('paper', {**DEFAULT, 'algo': 'ddpg',
                                                     'replay': 'her'}),
    'magcla sher bf16 sequential 2 threads 4w': ('paper-4w', DEFAULT),
    # For CPUs without AMX, where bf16 is emulated and about 100x slower (docs/training.md).
    'magcla sher fp32 sequential 2 threads': ('paper', {**DEFAULT, 'precision': 'fp32'}),
    'ddpg her fp32 sequential 2 threads': ('paper', {**DEFAULT, 'precision': 'fp32',
                                                     'algo': 'ddpg', 'replay': 'her'}),
    'ddpg her bf16 sequential 2 threads 4w': ('paper-4w', {**DEFAULT, 'algo': 'ddpg',
                                                           'replay': 'her'}),
}
DEFAULT_ROWS = ('magcla sher fp32 sequential', 'magcla sher bf16 sequential',
                'magcla sher bf16 overlap', 'magcla sher bf16 sequential 2 threads',
                'maddpg sher bf16 sequential 2 threads', 'ddpg her bf16 sequential 2 threads')
FULL_EPOCHS, VALIDATE_EVERY = 400, 5


def run_one(preset: str, overrides: dict[str, object], epochs: int) -> dict[str, object]:
    """Train ``epochs`` epochs (one 50-trial validation at the end) and return the figures."""
    from magcla_ros.core.learning.train_config import load_train_config
    from magcla_ros.core.training.epoch_log import peak_rss_mb
    from magcla_ros.core.training.loop import train

    config = load_train_config(preset, {**overrides, 'epochs': epochs,
                                        'validate_every': epochs, 'checkpoint_every': epochs})
    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        result = train(config, run_dir, progress_bar=False)
        total = time.perf_counter() - start
    return {'wall_s': result.wall_time_s, 'process_s': total, 'timings': result.timings,
            'env_steps': result.steps_collected, 'updates': result.updates_done,
            'collect_s': result.collect_time_s, 'update_s': result.update_time_s,
            'peak_rss_mb': peak_rss_mb()}


def run_children(name: str, epochs: int, copies: int) -> list[dict[str, object] | None]:
    """Run ``copies`` children of row ``name`` at the same time; their figures (None: failed)."""
    children = [subprocess.Popen([sys.executable, __file__, '--one', name, '--epochs',
                                  str(epochs)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True) for _ in range(copies)]
    rows: list[dict[str, object] | None] = []
    for child in children:
        stdout, stderr = child.communicate()
        if child.returncode != 0:
            print(f'{name}: failed\n{stderr[-2000:]}')
            rows.append(None)
        else:
            rows.append(json.loads(stdout.strip().splitlines()[-1]))
    return rows


def run_side_by_side(name: str, epochs: int, copies: int) -> list[float] | None:
    """Seconds per epoch (without validation) of each of ``copies`` runs at once."""
    rows = run_children(name, epochs, copies)
    if any(row is None for row in rows):
        return None
    return [(row['wall_s'] - row['timings'].get('validation', 0.0)) / epochs for row in rows]


def main() -> None:
    """Run every row in a child process and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--epochs', type=int, default=2, help='epochs per row (>= 1)')
    parser.add_argument('--rows', nargs='+', default=list(DEFAULT_ROWS), choices=list(ROWS))
    parser.add_argument('--repeats', type=int, default=1,
                        help='rounds over the rows (interleaved); the best round is kept')
    parser.add_argument('--one', help=argparse.SUPPRESS)
    parser.add_argument('--json', help='write every row as JSON to this file')
    parser.add_argument('--side-by-side', nargs='+', default=[], choices=list(ROWS),
                        metavar='ROW', help='rows also run as --copies processes at once')
    parser.add_argument('--copies', type=int, default=2,
                        help='processes at once for --side-by-side (default 2)')
    args = parser.parse_args()
    if args.one:
        preset, overrides = ROWS[args.one]
        print(json.dumps(run_one(preset, overrides, args.epochs)))
        return

    load = os.getloadavg()
    print(f'date: {datetime.datetime.now().isoformat(timespec="seconds")}')
    print(f'command: {shlex.join([sys.executable, *sys.argv])}')
    print(f'load before (1/5/15 min): {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; '
          f'{os.cpu_count()} CPUs; {args.epochs} epochs per row\n')
    results: dict[str, dict[str, object]] = {}
    for name in [name for _ in range(args.repeats) for name in args.rows]:
        row = run_children(name, args.epochs, 1)[0]
        if row is None:
            continue
        timings = row['timings']
        validation = timings.get('validation', 0.0)
        per_epoch = (row['wall_s'] - validation) / args.epochs
        full_h = (FULL_EPOCHS * per_epoch + FULL_EPOCHS / VALIDATE_EVERY * validation) / 3600
        row.update(per_epoch_s=per_epoch, validation_s=validation, full_schedule_h=full_h)
        if name not in results or per_epoch < results[name]['per_epoch_s']:
            results[name] = row
        print(f'{name}: {per_epoch:.1f} s/epoch, validation {validation:.1f} s, '
              f'400 epochs ~ {full_h:.2f} h; {row["env_steps"] / row["collect_s"]:.0f} env '
              f'steps/s collecting, {row["updates"] / timings["update"]:.1f} updates/s in '
              f'update(); peak RSS {row["peak_rss_mb"]:.0f} MB', flush=True)
        for section, seconds in sorted(timings.items(), key=lambda item: -item[1]):
            print(f'    {section:30} {seconds:8.1f} s {100 * seconds / row["wall_s"]:6.1f} %')
    print('\nbest round per row:')
    for name, row in results.items():
        print(f'  {name:40} {row["per_epoch_s"]:6.1f} s/epoch  400 epochs ~ '
              f'{row["full_schedule_h"]:.2f} h')
    together = {name: run_side_by_side(name, args.epochs, args.copies)
                for name in args.side_by_side}
    for name, per_epoch in together.items():
        if per_epoch is None:
            continue
        print(f'  {name + f" x{args.copies} side by side":40} '
              + ' '.join(f'{s:6.1f}' for s in per_epoch) + ' s/epoch  '
              f'{sum(3600 / s for s in per_epoch):6.1f} epochs/h together')
        for alone, row in results.items():
            print(f'      throughput / {alone} alone ({3600 / row["per_epoch_s"]:.1f} epochs/h):'
                  f' {sum(row["per_epoch_s"] / s for s in per_epoch):.2f}x')
    load = os.getloadavg()
    print(f'\nload after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}')
    if 'magcla sher fp32 sequential' in results:
        base = results['magcla sher fp32 sequential']['per_epoch_s']
        print('s/epoch of fp32 sequential / each row (speed-up):')
        for name, row in results.items():
            print(f'  {name:40} {base / row["per_epoch_s"]:.2f}x')
    if args.json:
        with open(args.json, 'w') as stream:
            json.dump(results, stream, indent=1)


if __name__ == '__main__':
    main()
