"""How much subnormal floats slow the update late in training, on a copy of a real run folder.

Counts the subnormal values of the run's checkpoint (weights and Adam moments), then resumes
two copies of the folder for ``--epochs`` more epochs, one with ``flush_denormals`` off and
one with it on (one after the other, alternating for ``--rounds``), and compares the updates
per second of update time that ``magcla train`` reports. The folder itself is never written.

    .venv/bin/python bench/denormals.py runs/block-magcla-sher-s0 --epochs 1 --threads 1

Run it on quiet cores (stop other training with SIGSTOP meanwhile): the ratio is the result,
the absolute rates are only context.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import time

import torch

REPO = pathlib.Path(__file__).resolve().parents[1]
RATE = re.compile(r'([\d.]+) updates/s while updating')


def count_subnormals(checkpoint: pathlib.Path) -> tuple[int, int, dict[str, int]]:
    """(floats, subnormal floats, subnormals per tensor) of a safetensors checkpoint."""
    from safetensors.torch import load_file

    total, subnormal, per_tensor = 0, 0, {}
    for name, tensor in load_file(str(checkpoint)).items():
        if not tensor.is_floating_point():
            continue
        values = tensor.float().abs()
        count = int(((values > 0) & (values < torch.finfo(torch.float32).tiny)).sum())
        total += values.numel()
        subnormal += count
        if count:
            per_tensor[name] = count
    return total, subnormal, per_tensor


def resume_copy(source: pathlib.Path, folder: pathlib.Path, epochs: int, threads: int,
                flush: bool) -> float:
    """Resume a fresh copy of ``source`` for ``epochs`` epochs; its updates per second."""
    if folder.exists():
        shutil.rmtree(folder)
    shutil.copytree(source, folder)
    run = json.loads((folder / 'run.json').read_text())
    done = sum(1 for _ in open(folder / 'progress.csv')) - 1
    config = run['config']
    command = [sys.executable, '-m', 'magcla_ros.cli', 'train', '--task', config['task'],
               '--algo', config['algo'], '--replay', config['replay'],
               '--seed', str(config['seed']), '--preset', run.get('preset') or 'paper',
               '--run-dir', str(folder), '--resume', '--epochs', str(done + epochs),
               '--no-progress', '--threads', str(threads), '--env-threads', '1',
               '--set', f'flush_denormals={str(flush).lower()}']
    output = subprocess.run(command, cwd=REPO, capture_output=True, text=True, check=True)
    found = RATE.findall(output.stdout + output.stderr)
    if not found:
        raise SystemExit(f'no updates/s in the output of {command}:\n{output.stdout[-2000:]}')
    return float(found[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('run_dir', type=pathlib.Path)
    parser.add_argument('--epochs', type=int, default=1)
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--rounds', type=int, default=1)
    args = parser.parse_args()
    source = args.run_dir.resolve()
    total, subnormal, per_tensor = count_subnormals(source / 'checkpoint.safetensors')
    epoch = sum(1 for _ in open(source / 'progress.csv')) - 1
    print(f'date: {time.strftime("%Y-%m-%dT%H:%M:%S")}')
    print(f'command: {" ".join(sys.argv)}')
    print(f'{source.name} at epoch {epoch}: {subnormal:,} of {total:,} checkpoint floats '
          f'subnormal ({subnormal / total:.1%})')
    for name, count in sorted(per_tensor.items(), key=lambda item: -item[1])[:6]:
        print(f'    {name}: {count:,}')
    rates: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory(prefix='denormals-') as scratch:
        for round_index in range(args.rounds):
            for flush in (False, True):
                rate = resume_copy(source, pathlib.Path(scratch) / 'run', args.epochs,
                                   args.threads, flush)
                rates[flush].append(rate)
                print(f'round {round_index + 1}, flush_denormals {str(flush).lower():5}: '
                      f'{rate:.1f} updates/s ({args.epochs} epoch(s), {args.threads} '
                      f'thread(s))', flush=True)
    best_off, best_on = max(rates[False]), max(rates[True])
    print(f'best: off {best_off:.1f}, on {best_on:.1f} updates/s: {best_on / best_off:.2f}x')


if __name__ == '__main__':
    main()
