"""The epoch log: progress.csv rows, TensorBoard scalars, the progress bar, the profile timer.

Rank 0 logs. Each epoch adds one progress.csv row (:data:`~.run_folder.CSV_FIELDS`) and its
scalars under ``tb/`` (``charts/``, ``losses/``, ``eval/``). :class:`SectionTimer` records where
the time goes (the epoch profile that ``magcla train`` prints and ``bench/bench_train.py``
reports).
"""
from __future__ import annotations

import contextlib
import math
import sys
import time
from typing import Any, Iterator, Mapping

import numpy as np

from magcla_ros.core.learning.train_config import TrainConfig
from magcla_ros.core.training.run_folder import Progress, RunFolder


class SectionTimer:
    """Seconds spent per named section of a run: the epoch profile ``magcla train`` prints.

    One timer per thread (the background collector has its own), merged at the end.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, section: str) -> Iterator[None]:
        """Add the time spent inside the block to ``section``."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.add(section, time.perf_counter() - start)

    def add(self, section: str, seconds: float) -> None:
        """Add ``seconds`` to ``section``."""
        self.seconds[section] = self.seconds.get(section, 0.0) + seconds

    def merge(self, other: SectionTimer, prefix: str = '') -> None:
        """Add every section of ``other``, its names prefixed with ``prefix``."""
        for section, seconds in other.seconds.items():
            self.add(prefix + section, seconds)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MiB (Linux reports KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def format_profile(timings: Mapping[str, float], wall_time_s: float) -> str:
    """Return the epoch profile as a text table: seconds and share of the wall time per section.

    Sections of the background collector ran at the same time as the others, so the shares
    add up to more than 100 % when collection overlapped the updates.
    """
    lines = ['where the time went (s, % of wall time; collector: sections ran in parallel):']
    for section, seconds in sorted(timings.items(), key=lambda item: -item[1]):
        share = 100.0 * seconds / wall_time_s if wall_time_s > 0 else math.nan
        lines.append(f'  {section:32} {seconds:9.1f} {share:6.1f} %')
    return '\n'.join(lines)


def _format(value: float | None, digits: int = 6) -> str:
    return '' if value is None or (isinstance(value, float) and math.isnan(value)) \
        else f'{value:.{digits}g}'


class EpochLog:
    """What rank 0 writes per epoch; on the other workers every call does nothing.

    Opening it drops the rows and events a killed run wrote after its last checkpoint
    (progress.csv truncated to ``progress.epoch``, TensorBoard's ``purge_step``).
    """

    def __init__(self, folder: RunFolder, config: TrainConfig, progress: Progress,
                 recorded_episodes: int | None, collect: bool, progress_bar: bool) -> None:
        self.recorded_episodes = recorded_episodes
        self.writer: Any = None
        self.bar: Any = None
        if not folder.workers.is_main:
            return
        from torch.utils.tensorboard import SummaryWriter

        self.folder = folder
        folder.truncate_progress(progress.epoch)
        self.writer = SummaryWriter(str(folder.tensorboard_dir),
                                    purge_step=progress.epoch + 1 if progress.epoch else None)
        if progress_bar:
            from tqdm import tqdm

            data = '' if recorded_episodes is None else \
                f' +{recorded_episodes} recorded' + ('' if collect else ' offline')
            self.bar = tqdm(total=config.epochs * config.cycles_per_epoch,
                            initial=progress.epoch * config.cycles_per_epoch, unit='cycle',
                            desc=f'{config.task} {config.algo}+{config.replay} s{config.seed}'
                            + data, dynamic_ncols=True, file=sys.stderr)

    def cycle_done(self) -> None:
        """Move the progress bar by one cycle."""
        if self.bar is not None:
            self.bar.update(1)

    def epoch_done(self, progress: Progress, updates: int, wall_time: float,
                   train_success: float, validation: float | None,
                   losses: Mapping[str, list[float]], collected: bool, updated: bool) -> None:
        """Write the epoch's row, scalars and bar line.

        ``validation`` is this epoch's validation success (None: not validated); ``collected``
        and ``updated``: whether this process has spent time collecting / updating so far.
        """
        if self.writer is None:
            return
        mean_losses = {k: float(np.mean(v)) for k, v in losses.items()}
        self.folder.append_progress({
            'epoch': progress.epoch, 'episodes': progress.episodes,
            'env_steps': progress.env_steps, 'updates': updates,
            'wall_time_s': f'{wall_time:.3f}', 'train_success': _format(train_success),
            'validation_success': _format(validation),
            'critic_loss': _format(mean_losses.get('losses/critic'), 10),
            'actor_loss': _format(mean_losses.get('losses/actor'), 10),
            'q_mean': _format(mean_losses.get('values/q_mean'), 10),
        })
        self._scalars(progress, updates, wall_time, train_success, validation, mean_losses,
                      collected, updated)
        if self.bar is not None:
            self.bar.set_postfix(epoch=progress.epoch, steps=progress.env_steps,
                                 upd_s=f'{updates / max(wall_time, 1e-9):.1f}',
                                 train='-' if math.isnan(train_success)
                                 else f'{train_success:.2f}',
                                 val='-' if progress.validation_success is None
                                 else f'{progress.validation_success:.2f}')

    def _scalars(self, progress: Progress, updates: int, wall_time: float, train_success: float,
                 validation: float | None, mean_losses: Mapping[str, float], collected: bool,
                 updated: bool) -> None:
        writer, step = self.writer, progress.epoch
        if not math.isnan(train_success):
            writer.add_scalar('charts/train_success', train_success, step)
        if self.recorded_episodes is not None:
            writer.add_scalar('charts/recorded_episodes', self.recorded_episodes, step)
        writer.add_scalar('charts/env_steps', progress.env_steps, step)
        writer.add_scalar('charts/updates', updates, step)
        writer.add_scalar('charts/wall_time_s', wall_time, step)
        writer.add_scalar('charts/peak_rss_mb', peak_rss_mb(), step)
        if collected:
            writer.add_scalar('charts/env_steps_per_s',
                              progress.env_steps / max(wall_time, 1e-9), step)
        if updated:
            writer.add_scalar('charts/updates_per_s', updates / max(wall_time, 1e-9), step)
        for key, value in mean_losses.items():
            tag = key if key.startswith('losses/') else 'charts/' + key.split('/')[-1]
            writer.add_scalar(tag, value, step)
        if validation is not None:
            writer.add_scalar('eval/validation_success', validation, step)
        writer.flush()

    def close(self) -> None:
        """Close the bar and the TensorBoard writer."""
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()
