"""Mean validation success of training runs over windows of epochs, as a markdown table.

    .venv/bin/python tools/validation_means.py --window 100 results/block-*-s0
    .venv/bin/python tools/validation_means.py --x env_steps --window 500000 RUN RUN-4w

One 100-trial test of the last policy is a noisy measure of a run; the validations a run made
along the way (every 5 epochs, 50 trials each) say how it learned. For each run folder (one
with run.json and progress.csv, under ``runs/`` or ``results/``) this prints the mean of its
validation success rates in each window of ``--window`` epochs (1-100, 101-200, ...), so that
configurations can be compared over the whole curve rather than at its last point. With
``--x env_steps`` the windows are of environment steps instead (0-0.5M, 0.5M-1M, ... for
``--window 500000``), which compares runs that collect different amounts of data per epoch
(the one- and four-worker schedules) by the data they learned from.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Sequence

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]


def window_means(x: np.ndarray, success: np.ndarray, window: int
                 ) -> list[tuple[int, int, int, float]]:
    """Return ``(first, last, validations, mean)`` per window of ``x`` that holds any.

    ``x`` is epochs or environment steps; windows are ``first..last`` inclusive, from 1.
    """
    if window < 1:
        raise ValueError(f'window: {window} is not a positive number of epochs or steps')
    means = []
    if len(x) == 0:
        return means
    for first in range(1, int(x.max()) + 1, window):
        last = first + window - 1
        inside = (x >= first) & (x <= last)
        if inside.any():
            means.append((first, last, int(inside.sum()), float(success[inside].mean())))
    return means


def _steps_name(steps: int) -> str:
    if steps >= 1_000_000:
        return f'{steps / 1e6:g}M'
    if steps >= 1_000:
        return f'{steps / 1e3:g}k'
    return str(steps)


def span_name(first: int, last: int, x_axis: str) -> str:
    """Return a column name: ``epochs 1-100`` or ``env steps 0-0.5M`` (steps after 0, to 0.5M)."""
    if x_axis == 'epoch':
        return f'epochs {first}-{last}'
    return f'env steps {_steps_name(first - 1)}-{_steps_name(last)}'


def means_markdown(run_dirs: Sequence[str], window: int, x_axis: str = 'epoch') -> str:
    """Return the markdown table: one row per run, one column per window of ``x_axis``."""
    from magcla_ros.core.evaluation import plots

    if x_axis not in plots.X_AXES:
        raise ValueError(f'x axis {x_axis!r}: choose one of {", ".join(plots.X_AXES)}')
    curves = [plots.read_run(run_dir) for run_dir in run_dirs]
    rows = []
    for curve in curves:
        x = curve.epochs if x_axis == 'epoch' else curve.env_steps
        if x_axis == 'env_steps' and len(x) and (x < 0).any():
            raise ValueError(f'{curve.run_dir}: progress.csv has no env_steps column')
        rows.append((curve, window_means(x, curve.success, window)))
    spans = sorted({(first, last) for _, means in rows for first, last, _, _ in means})
    header = ['run', *[span_name(first, last, x_axis) for first, last in spans]]
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for curve, means in rows:
        by_span = {(first, last): (count, mean) for first, last, count, mean in means}
        cells = [f'{curve.label} ({curve.task}, `{curve.run_dir}`)']
        for span in spans:
            count, mean = by_span.get(span, (0, float('nan')))
            cells.append(f'{mean:.2f} ({count})' if count else '-')
        lines.append('| ' + ' | '.join(cells) + ' |')
    lines.append('')
    unit = 'epochs' if x_axis == 'epoch' else 'environment steps'
    lines.append(f'Mean validation success in each window of {unit} (validations in it); '
                 'each validation is the run\'s noise-free success on its validation seeds.')
    return '\n'.join(lines) + '\n'


def main() -> int:
    """Print the table for the run folders given."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('runs', nargs='+', help='run folders (run.json + progress.csv)')
    parser.add_argument('--window', type=int, default=None,
                        help='epochs per window (default 100), or with --x env_steps '
                             'environment steps (default 1000000)')
    parser.add_argument('--x', choices=('epoch', 'env_steps'), default='epoch',
                        help='what the windows are of (default: epoch)')
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    try:
        window = args.window if args.window is not None else (
            100 if args.x == 'epoch' else 1_000_000)
        print(means_markdown(args.runs, window, args.x), end='')
    except ValueError as error:
        raise SystemExit(f'validation_means: {error}') from error
    return 0


if __name__ == '__main__':
    sys.exit(main())
