"""Learning curves like the paper's Fig. 5: validation success vs epoch, mean and spread.

Against epochs (the paper's axis) or against environment steps, which tells runs of different
schedules apart by the data they used (a four-worker epoch collects four times the episodes).

A run folder (written by :mod:`magcla_ros.core.training`) holds ``run.json`` (task, algorithm,
replay, seed) and ``progress.csv`` (one row per epoch). Runs with the same task, algorithm and
replay are one configuration; its curve is the mean over seeds with a min-max band, one color
per configuration (the paper's colors for its four), one panel per task. Runs of one
configuration and seed are not averaged: each is a curve of its own (:func:`group_curves`).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import os
import pathlib
from typing import Any, Iterable, Sequence

import numpy as np

from magcla_ros.core.files.run_files import PROGRESS_FILE, RUN_FILE

logger = logging.getLogger(__name__)

IMAGE_FORMATS = ('png', 'svg', 'pdf')
"""What :func:`plot_learning_curves` writes, told by the output's suffix."""

X_AXES: dict[str, str] = {'epoch': 'epoch', 'env_steps': 'environment steps'}
"""The x axes :func:`plot_learning_curves` can draw against, with their axis titles."""

LEGEND_INSIDE_ENTRIES = 4
LEGEND_INSIDE_CHARS = 30
"""The most entries, and characters in a label, of a legend drawn inside the axes.

Four configurations labelled ``MADDPG+SHER (n=3)`` (Fig. 5) fit in the lower right corner.
"""
LEGEND_LINE_INCHES = 0.22
"""Figure height added per line of a legend under the axes (small font, at 120 dpi)."""

# The paper's Fig. 5 colors, so our curves read like it.
CONFIGURATION_COLORS: dict[str, str] = {
    'MAGCLA+SHER': 'tab:blue',
    'MAGCLA+HER': 'gold',
    'MADDPG+SHER': 'tab:green',
    'DDPG+HER': 'tab:red',
}


def configuration_label(algo: str, replay: str) -> str:
    """Return the paper's name of a configuration, for example ``MAGCLA+SHER``."""
    return f'{algo.upper()}+{replay.upper()}'


@dataclasses.dataclass
class RunCurve:
    """The validation curve of one training run."""

    run_dir: pathlib.Path
    task: str
    label: str
    seed: int
    epochs: np.ndarray
    """(n,) epochs (1-based) that have a validation success rate."""
    success: np.ndarray
    """(n,) validation success rate at those epochs."""
    env_steps: np.ndarray
    """(n,) environment steps collected by the end of those epochs (-1 where not recorded)."""


def read_run(run_dir: str | os.PathLike[str], label_fields: Sequence[str] = ()) -> RunCurve:
    """Read one run folder's configuration and validation curve.

    ``label_fields``: config fields appended to the label (``precision``, ...), so that runs
    differing in them are separate curves.
    """
    run_dir = pathlib.Path(run_dir)
    try:
        run = json.loads((run_dir / RUN_FILE).read_text())
        with open(run_dir / PROGRESS_FILE, newline='') as stream:
            rows = list(csv.DictReader(stream))
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f'{run_dir}: not a training run folder ({error})') from error
    epochs, success, env_steps = [], [], []
    for row in rows:
        value = row.get('validation_success', '')
        if value not in ('', None):
            epochs.append(int(row['epoch']))
            success.append(float(value))
            env_steps.append(int(row.get('env_steps') or -1))
    label = configuration_label(run['algo'], run['replay'])
    config = run.get('config') or {}
    for field in label_fields:
        if field not in config:
            raise ValueError(f'{run_dir}: run.json has no config field {field!r}')
        label += f' {field}={config[field]}'
    return RunCurve(run_dir, str(run['task']), label, int(run['seed']),
                    np.asarray(epochs, dtype=np.int64),
                    np.asarray(success, dtype=np.float64),
                    np.asarray(env_steps, dtype=np.int64))


def group_curves(curves: Iterable[RunCurve]) -> dict[str, dict[str, list[RunCurve]]]:
    """Group runs by task, then by configuration label (insertion order kept).

    A group's runs are its seeds. Where two of them have the same seed (a run restarted from
    scratch beside its first attempt, say), they are not seeds of one curve: each run of that
    group becomes a curve of its own, labelled with its folder.
    """
    grouped: dict[str, dict[str, list[RunCurve]]] = {}
    for curve in curves:
        grouped.setdefault(curve.task, {}).setdefault(curve.label, []).append(curve)
    groups: dict[str, dict[str, list[RunCurve]]] = {}
    for task, by_label in grouped.items():
        groups[task] = {}
        for label, runs in by_label.items():
            seeds = [run.seed for run in runs]
            if len(set(seeds)) == len(seeds):
                groups[task][label] = runs
                continue
            names = [run.run_dir.name for run in runs]
            unique = len(set(names)) == len(names)
            logger.warning('%s: %s share a seed, so they are drawn one by one, not averaged',
                           label, ', '.join(str(run.run_dir) for run in runs))
            for run, name in zip(runs, names):
                groups[task].setdefault(f'{label} ({name if unique else run.run_dir})',
                                        []).append(run)
    return groups


def _check_x_axis(x_axis: str) -> None:
    if x_axis not in X_AXES:
        raise ValueError(f'x axis {x_axis!r}: choose one of {", ".join(X_AXES)}')


def mean_and_spread(curves: Sequence[RunCurve], x_axis: str = 'epoch',
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(x, mean, min, max)`` over the epochs every run has.

    ``x`` is those epochs, or (``x_axis='env_steps'``) the environment steps at them. Runs that
    collected different numbers of steps by the same epoch (a one-worker and a four-worker
    schedule) are not seeds of one configuration: a ValueError says how to split them, on
    either axis, rather than averaging them.
    """
    _check_x_axis(x_axis)
    common = set(curves[0].epochs.tolist())
    for curve in curves[1:]:
        common &= set(curve.epochs.tolist())
    epochs = np.asarray(sorted(common), dtype=np.int64)
    at_common = [np.isin(curve.epochs, epochs) for curve in curves]
    steps = np.stack([curve.env_steps[mask] for curve, mask in zip(curves, at_common)])
    if len(epochs) and not (steps == steps[0]).all():
        raise ValueError(f'{curves[0].label}: {", ".join(str(c.run_dir) for c in curves)} '
                         'collected different numbers of environment steps by the same epoch '
                         '(different schedules); split them with --label-with, for example '
                         'emulated_workers')
    if x_axis == 'env_steps' and len(epochs) and (steps[0] < 0).any():
        raise ValueError(f'{curves[0].run_dir}: progress.csv has no env_steps column')
    values = np.stack([curve.success[mask] for curve, mask in zip(curves, at_common)]) \
        if len(epochs) else np.zeros((len(curves), 0))
    for curve, mask in zip(curves, at_common):
        if not mask.all():  # seeds of different lengths: the mean stops with the shortest
            logger.warning('%s: %d of its validations (epochs %d-%d) are not drawn: the '
                           'curve of %s is the mean over the epochs all its runs have',
                           curve.run_dir, int((~mask).sum()), int(curve.epochs[~mask].min()),
                           int(curve.epochs[~mask].max()), curves[0].label)
    x = epochs if x_axis == 'epoch' else steps[0]
    return x, values.mean(axis=0), values.min(axis=0), values.max(axis=0)


def steps_label(value: float, _position: object = None) -> str:
    """Write a number of environment steps for an axis: ``0``, ``500k``, ``2M``, ``2.5M``."""
    if abs(value) >= 1e6:
        return f'{value / 1e6:g}M'
    if abs(value) >= 1e3:
        return f'{value / 1e3:g}k'
    return f'{value:g}'


def legend_placement(labels: Sequence[str]) -> dict[str, Any]:
    """Return ``Axes.legend`` arguments: lower right, or under the axes for a long legend.

    The lower right is where no curve is late in training (success rises), but the first
    epochs' curves run there: a legend of many or long labels (runs of one seed drawn one by
    one, labelled with their folders) covered them.
    """
    if len(labels) <= LEGEND_INSIDE_ENTRIES and max(map(len, labels)) <= LEGEND_INSIDE_CHARS:
        return {'loc': 'lower right', 'fontsize': 'small'}
    return {'loc': 'upper center', 'bbox_to_anchor': (0.5, -0.16), 'fontsize': 'small'}


def plot_learning_curves(run_dirs: Sequence[str | os.PathLike[str]],
                         out_path: str | os.PathLike[str], title: str | None = None,
                         label_fields: Sequence[str] = (),
                         x_axis: str = 'epoch') -> pathlib.Path:
    """Write a PNG (or .svg, .pdf) of validation success vs epoch for the given run folders.

    ``label_fields``: config fields that split configurations further (see :func:`read_run`).
    ``x_axis``: ``epoch`` or ``env_steps`` (:data:`X_AXES`). Runs with no validation yet (just
    started) are left out with a warning; ValueError when none has one.
    """
    _check_x_axis(x_axis)
    from magcla_ros.core.files.atomic_files import atomic_write_bytes, output_file_problem

    image_format = pathlib.Path(out_path).suffix.lower().lstrip('.')
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f'{out_path}: the figure is written as '
                         f'{", ".join("." + f for f in IMAGE_FORMATS)}; pick one of those')
    problem = output_file_problem(out_path)
    if problem:
        raise ValueError(problem)
    curves = [read_run(d, label_fields) for d in run_dirs]
    if not curves:
        raise ValueError('no runs to plot')
    empty = [curve for curve in curves if len(curve.epochs) == 0]
    if len(empty) == len(curves):
        raise ValueError('no validation success recorded yet in '
                         + ', '.join(str(curve.run_dir) for curve in empty))
    for curve in empty:
        logger.warning('%s: no validation success recorded yet; left out', curve.run_dir)
    curves = [curve for curve in curves if len(curve.epochs)]

    import matplotlib
    matplotlib.use('Agg')  # files only; never needs a display
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    groups = group_curves(curves)
    legends = {task: [f'{label} (n={len(runs)})' for label, runs in by_label.items()]
               for task, by_label in groups.items()}
    # A legend under the axes gets room of its own, so the axes keep their height.
    lines_below = max((len(labels) + 1 for labels in legends.values()
                       if 'bbox_to_anchor' in legend_placement(labels)), default=0)
    figure, axes = plt.subplots(
        1, len(groups), figsize=(5.5 * len(groups), 4.0 + LEGEND_LINE_INCHES * lines_below),
        squeeze=False)
    spare_colors = iter(['tab:purple', 'tab:orange', 'tab:brown', 'tab:pink', 'tab:gray',
                         'tab:olive', 'tab:cyan'] * 10)
    colors: dict[str, str] = {}
    for axis, (task, by_label) in zip(axes[0], groups.items()):
        for label, runs in by_label.items():
            # Split configurations get colors of their own, not the paper's.
            paper_color = None if label_fields else CONFIGURATION_COLORS.get(label)
            color = colors.setdefault(label, paper_color or next(spare_colors))
            x, mean, low, high = mean_and_spread(runs, x_axis)
            axis.plot(x, mean, color=color, label=f'{label} (n={len(runs)})',
                      marker='o' if len(x) < 30 else None, markersize=3)
            if len(runs) > 1:
                axis.fill_between(x, low, high, color=color, alpha=0.2, linewidth=0)
        spread = any(len(runs) > 1 for runs in by_label.values())
        axis.set_title(f'{task}: validation success'
                       + (' (mean, min-max over seeds)' if spread else ''))
        axis.set_xlabel(X_AXES[x_axis])
        if x_axis == 'env_steps':  # 2M, not 2 with a 1e6 in the corner
            axis.xaxis.set_major_formatter(FuncFormatter(steps_label))
        axis.set_ylabel('success rate')
        axis.set_ylim(-0.02, 1.02)
        axis.grid(True, alpha=0.3)
        axis.legend(**legend_placement(legends[task]))
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format=image_format, dpi=120)
    plt.close(figure)
    return atomic_write_bytes(out_path, buffer.getvalue())
