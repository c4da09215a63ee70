"""Mean validation success of training runs over windows of epochs, as a markdown table.

    .venv/bin/python tools/validation_means.py --window 100 results/block-*-s0

One 100-trial test of the last policy is a noisy measure of a run; the validations a run made
along the way (every 5 epochs, 50 trials each) say how it learned. For each run folder (one
with run.json and progress.csv, under ``runs/`` or ``results/``) this prints the mean of its
validation success rates in each window of ``--window`` epochs (1-100, 101-200, ...), so that
configurations can be compared over the whole curve rather than at its last point.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Sequence

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]


def window_means(epochs: np.ndarray, success: np.ndarray, window: int
                 ) -> list[tuple[int, int, int, float]]:
    """Return ``(first, last, validations, mean)`` per window of epochs that holds any."""
    if window < 1:
        raise ValueError(f'window: {window} is not a positive number of epochs')
    means = []
    if len(epochs) == 0:
        return means
    for first in range(1, int(epochs.max()) + 1, window):
        last = first + window - 1
        inside = (epochs >= first) & (epochs <= last)
        if inside.any():
            means.append((first, last, int(inside.sum()), float(success[inside].mean())))
    return means


def means_markdown(run_dirs: Sequence[str], window: int) -> str:
    """Return the markdown table: one row per run, one column per window of epochs."""
    from magcla_ros.core import plots

    curves = [plots.read_run(run_dir) for run_dir in run_dirs]
    rows = [(curve, window_means(curve.epochs, curve.success, window)) for curve in curves]
    spans = sorted({(first, last) for _, means in rows for first, last, _, _ in means})
    header = ['run', *[f'epochs {first}-{last}' for first, last in spans]]
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for curve, means in rows:
        by_span = {(first, last): (count, mean) for first, last, count, mean in means}
        cells = [f'{curve.label} ({curve.task}, `{curve.run_dir}`)']
        for span in spans:
            count, mean = by_span.get(span, (0, float('nan')))
            cells.append(f'{mean:.2f} ({count})' if count else '-')
        lines.append('| ' + ' | '.join(cells) + ' |')
    lines.append('')
    lines.append('Mean validation success in each window of epochs (validations in it); '
                 'each validation is the run\'s noise-free success on its validation seeds.')
    return '\n'.join(lines) + '\n'


def main() -> int:
    """Print the table for the run folders given."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('runs', nargs='+', help='run folders (run.json + progress.csv)')
    parser.add_argument('--window', type=int, default=100, help='epochs per window')
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    try:
        print(means_markdown(args.runs, args.window), end='')
    except ValueError as error:
        raise SystemExit(f'validation_means: {error}') from error
    return 0


if __name__ == '__main__':
    sys.exit(main())
