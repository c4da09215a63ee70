"""Where training runs stand: epochs done, validation, pace and time left, from their folders.

Reads only ``run.json``, ``progress.csv`` and ``sessions.csv`` (no torch, no checkpoint), so it
is instant and safe beside a run that is training. The pace is the median of the last
:data:`PACE_EPOCHS` epochs' durations (``wall_time_s`` counts training time only, across
resumes), so a paused or slowed epoch does not swing the estimate.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import pathlib
import statistics
import time
from typing import Sequence

from magcla_ros.core.evaluation.plots import configuration_label
from magcla_ros.core.files.run_files import PROGRESS_FILE, RUN_FILE, SESSIONS_FILE

PACE_EPOCHS = 20
"""How many of the latest epochs the pace (seconds per epoch) is the median of."""


@dataclasses.dataclass(frozen=True)
class RunStatus:
    """One run folder's state."""

    run_dir: pathlib.Path
    label: str
    """Configuration, task, seed and (when not 1) emulated workers: ``MAGCLA+SHER block s0``."""
    epochs_done: int
    epochs_total: int
    last_validation: tuple[int, float] | None
    """(epoch, success) of the latest validation."""
    best_validation: tuple[int, float] | None
    seconds_per_epoch: float | None
    sessions: int
    """Starts and resumes on record (``sessions.csv``; 0 for runs older than it)."""
    precision: str
    """How the latest session computed (``fp32``, ``bf16``), '' when not on record."""
    updated_s_ago: float

    @property
    def finished(self) -> bool:
        """Whether every epoch of the schedule is done."""
        return self.epochs_done >= self.epochs_total

    @property
    def hours_left(self) -> float | None:
        """Training time left at the current pace, None without a pace yet."""
        if self.finished:
            return 0.0
        if self.seconds_per_epoch is None:
            return None
        return (self.epochs_total - self.epochs_done) * self.seconds_per_epoch / 3600


def read_status(run_dir: str | os.PathLike[str], now: float | None = None) -> RunStatus:
    """Read one run folder; ValueError naming the folder if it is not one."""
    run_dir = pathlib.Path(run_dir)
    try:
        run = json.loads((run_dir / RUN_FILE).read_text())
        config = run['config']
        label = (f'{configuration_label(run["algo"], run["replay"])} {run["task"]} '
                 f's{run["seed"]}')
        epochs_total = int(config['epochs'])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f'{run_dir}: not a training run folder ({error})') from None
    workers = config.get('emulated_workers', 1)
    if workers != 1:
        label += f' {workers}w'
    progress = run_dir / PROGRESS_FILE
    rows = _rows(progress)
    try:
        validations = [(int(row['epoch']), float(row['validation_success'])) for row in rows
                       if row.get('validation_success')]
        walls = [float(row['wall_time_s']) for row in rows if row.get('wall_time_s')]
        epochs_done = int(rows[-1]['epoch']) if rows else 0
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f'{progress}: a row that is not a training epoch\'s ({error})') from None
    # Positive only: a row cut short by a kill may hold part of its wall time.
    durations = [later - earlier for earlier, later in zip(walls, walls[1:])
                 if later > earlier]
    if walls and not durations:
        durations = walls[:1]  # the first epoch's duration is its wall time
    sessions = _rows(run_dir / SESSIONS_FILE)
    modified = (progress if progress.exists() else run_dir / RUN_FILE).stat().st_mtime
    return RunStatus(
        run_dir=run_dir, label=label,
        epochs_done=epochs_done, epochs_total=epochs_total,
        last_validation=validations[-1] if validations else None,
        best_validation=max(validations, key=lambda v: (v[1], -v[0])) if validations else None,
        seconds_per_epoch=(statistics.median(durations[-PACE_EPOCHS:]) if durations
                           else None),
        sessions=len(sessions), precision=sessions[-1].get('precision', '') if sessions else '',
        updated_s_ago=max(0.0, (time.time() if now is None else now) - modified))


def _rows(path: pathlib.Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline='') as stream:
        return list(csv.DictReader(stream))


def find_runs(root: str | os.PathLike[str]) -> list[pathlib.Path]:
    """Return the run folders directly under ``root`` (those with a run.json), by name."""
    root = pathlib.Path(root)
    if not root.is_dir():
        return []
    return sorted(path for path in root.iterdir() if (path / RUN_FILE).is_file())


def _ago(seconds: float) -> str:
    if seconds < 120:
        return f'{seconds:.0f} s ago'
    if seconds < 7200:
        return f'{seconds / 60:.0f} min ago'
    if seconds < 172800:
        return f'{seconds / 3600:.1f} h ago'
    return f'{seconds / 86400:.0f} days ago'


def status_table(statuses: Sequence[RunStatus]) -> str:
    """Return a plain-text table, a line per run, columns aligned."""
    header = ('run', 'configuration', 'epoch', 'validation: last, best', 's/epoch', 'left',
              'sessions', 'updated')
    lines = [header]
    for status in statuses:
        def validation(value: tuple[int, float] | None) -> str:
            return '-' if value is None else f'{value[1]:.2f} (epoch {value[0]})'

        hours = status.hours_left
        left = ('done' if status.finished else '-' if hours is None else f'{hours:.1f} h')
        pace = '-' if status.seconds_per_epoch is None else f'{status.seconds_per_epoch:.1f}'
        sessions = (f'{status.sessions} ({status.precision})' if status.precision
                    else str(status.sessions or '-'))
        lines.append((str(status.run_dir), status.label,
                      f'{status.epochs_done}/{status.epochs_total}',
                      f'{validation(status.last_validation)}, '
                      f'{validation(status.best_validation)}',
                      pace, left, sessions, _ago(status.updated_s_ago)))
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return '\n'.join('  '.join(cell.ljust(width) for cell, width in zip(line, widths)).rstrip()
                     for line in lines) + '\n'
