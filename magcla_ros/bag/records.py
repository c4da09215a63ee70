"""What reading bags found: per episode, per bag and for many bags, and the text report.

:mod:`magcla_ros.bag.episodes` fills these while it reads; ``magcla bag info``, ``magcla bag
report``, ``magcla collect`` and ``magcla train --bags`` print them. An episode is training data
unless its :attr:`EpisodeRecord.skipped` says why not.
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Iterable

import numpy as np

from magcla_ros.core.env.hand import NO_FAULT


@dataclasses.dataclass
class EpisodeRecord:
    """One episode found in a bag: where, what, and whether it became training data.

    Attributes:
        bag: the file.
        segment: simulator run inside the bag (0; +1 each time the ticks went back).
        episode: the episode number of the simulator (``tick // 101``).
        seed: its env seed (from ``/episode/status``), None if no status was recorded.
        success: ``success`` of the last recorded status (at step 100 for a whole episode).
        steps_recorded: how many of the 101 states were recorded.
        faults: per recorded state step, the fault set applied at that step (``'none'``,
            ``'thumb'``, ``'index,middle'``), from ``/episode/status``.
        stale_agents: per recorded state step, the agents held open for not answering.
        skipped: why the episode is not training data; None if it is.
    """

    bag: str
    segment: int
    episode: int
    seed: int | None
    success: bool | None
    steps_recorded: int
    faults: dict[int, str]
    stale_agents: dict[int, str]
    successes: dict[int, bool] = dataclasses.field(default_factory=dict)
    """Per recorded state step, ``success`` of ``/episode/status`` (goal reached now)."""
    skipped: str | None = None
    obs: np.ndarray | None = dataclasses.field(default=None, repr=False)
    """(101, 61) float64 for a used episode."""
    goal: np.ndarray | None = dataclasses.field(default=None, repr=False)
    """(7,) float64 desired goal."""
    actions: np.ndarray | None = dataclasses.field(default=None, repr=False)
    """(100, 20) float64 executed actions (float32 values)."""
    disabled: np.ndarray | None = dataclasses.field(default=None, repr=False)
    """(100, n_agents) bool, the agents disabled at each step (partition order)."""
    commands: dict[str, tuple[tuple[str, ...], np.ndarray]] = dataclasses.field(
        default_factory=dict, repr=False)
    """Agent -> (actuator names, (100, n) commands; NaN where none was recorded), if asked."""

    @property
    def used(self) -> bool:
        """Whether the episode is training data."""
        return self.skipped is None

    @property
    def label(self) -> str:
        """``'episode 3'`` (``'segment 1 episode 3'`` after a simulator restart)."""
        return (f'segment {self.segment} episode {self.episode}' if self.segment
                else f'episode {self.episode}')

    def fault_intervals(self) -> list[tuple[int, int, str]]:
        """(first step, last step, fault set) runs of the fault timeline, faults only."""
        out: list[tuple[int, int, str]] = []
        for step in sorted(self.faults):
            faults = self.faults[step]
            if out and out[-1][2] == faults and out[-1][1] == step - 1:
                out[-1] = (out[-1][0], step, faults)
            else:
                out.append((step, step, faults))
        return [run for run in out if run[2] != NO_FAULT]


@dataclasses.dataclass
class BagReport:
    """What reading one bag found, used and skipped."""

    path: str
    finalized: bool = False
    profile: str = ''
    messages: int = 0
    topic_counts: dict[str, int] = dataclasses.field(default_factory=dict)
    topic_types: dict[str, str] = dataclasses.field(default_factory=dict)
    foreign_topics: dict[str, str] = dataclasses.field(default_factory=dict)
    """Topic -> why it is not read (not a graph topic, or a graph topic of another type)."""
    rejected: dict[str, int] = dataclasses.field(default_factory=dict)
    """Topic -> messages that failed to decode or validate (their episodes are skipped)."""
    first_errors: list[str] = dataclasses.field(default_factory=list)
    read_error: str | None = None
    """Why the file could not be read at all (then nothing of it is used)."""
    segments: int = 0
    run_info: dict[str, str] = dataclasses.field(default_factory=dict)
    """The recorder's ``magcla`` metadata record: model, noise, seeds, mode, faults."""
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    episodes: list[EpisodeRecord] = dataclasses.field(default_factory=list)

    @property
    def used(self) -> list[EpisodeRecord]:
        """Episodes that became training data."""
        return [e for e in self.episodes if e.used]

    @property
    def skipped(self) -> list[EpisodeRecord]:
        """Episodes left out, each with its reason."""
        return [e for e in self.episodes if not e.used]

    def missing_episodes(self, wanted: Iterable[int] | None) -> str | None:
        """Say which of the ``wanted`` episode numbers the bag does not hold, or None."""
        if wanted is None:
            return None
        missing = sorted(set(wanted) - {record.episode for record in self.episodes})
        if not missing:
            return None
        known = ', '.join(str(record.episode) for record in self.episodes) or 'none'
        return f'no episode {missing} (episodes: {known})'

    @property
    def duration_s(self) -> float:
        """Seconds between the first and last message (receive time)."""
        if self.first_log_ns is None or self.last_log_ns is None:
            return 0.0
        return (self.last_log_ns - self.first_log_ns) / 1e9

    def lines(self) -> list[str]:
        """Describe the bag in a few human-readable lines."""
        name = pathlib.Path(self.path).name
        if self.read_error:
            return [f'{name}: unreadable ({self.read_error}); nothing used']
        state = 'finalized' if self.finalized else 'not finalized (cut off; read up to the ' \
            'last complete chunk)'
        out = [f'{name}: {self.messages} messages, {state}; {len(self.used)} episodes used, '
               f'{len(self.skipped)} skipped']
        if self.segments > 1:
            out.append(f'  the simulator restarted inside the bag: {self.segments} segments')
        for topic, why in sorted(self.foreign_topics.items()):
            out.append(f'  skipped topic {topic} ({self.topic_counts.get(topic, 0)} messages): '
                       f'{why}')
        for topic, count in sorted(self.rejected.items()):
            out.append(f'  rejected {count} messages of {topic}')
        out.extend(f'  {error}' for error in self.first_errors)
        for record in self.skipped:
            out.append(f'  skipped {record.label} (seed {record.seed}): {record.skipped}')
        return out


@dataclasses.dataclass
class EpisodesReport:
    """What reading several bags gave: one :class:`BagReport` each."""

    bags: list[BagReport] = dataclasses.field(default_factory=list)

    @property
    def used(self) -> list[EpisodeRecord]:
        """Episodes that became training data, in the batch's order."""
        return [e for bag in self.bags for e in bag.used]

    @property
    def skipped(self) -> list[EpisodeRecord]:
        """Episodes left out."""
        return [e for bag in self.bags for e in bag.skipped]

    def text(self) -> str:
        """Return a human-readable report: totals, then every bag."""
        lines = [f'{len(self.bags)} bags: {len(self.used)} episodes used, '
                 f'{len(self.skipped)} skipped']
        for bag in self.bags:
            lines.extend(bag.lines())
        return '\n'.join(lines)
