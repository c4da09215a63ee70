"""Recorded episodes (read from ROS 2 bags) that fill the replay buffer before the first cycle.

:mod:`magcla_ros.bag.episodes` reads them (the caller does, so the core stays ROS-free). The
normalizers are updated from them once; with ``collect=False`` the cycles only sample and
update (offline training), with ``collect=True`` online episodes are added to the same buffer.
The sampler relabels recorded episodes like collected ones (HER/SHER). run.json lists every
recorded source with its size and SHA-256.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.replay import EpisodeBatch
from magcla_ros.core.training.workers import Workers


@dataclasses.dataclass
class RecordedEpisodes:
    """Episodes recorded elsewhere (ROS 2 bags) that fill the replay buffer first.

    Attributes:
        episodes: every recorded episode, float32 (each worker keeps every
            ``world_size``-th one, starting at its rank).
        sources: one entry per file they came from: ``path``, ``bytes``, ``sha256`` and
            optionally ``episodes`` (how many it gave); written to run.json and compared on
            resume.
    """

    episodes: EpisodeBatch
    sources: list[dict[str, Any]]

    def for_worker(self, rank: int, world_size: int) -> EpisodeBatch:
        """Return this worker's share of the episodes."""
        return self.episodes.select(slice(rank, None, world_size))

    def manifest(self) -> dict[str, Any]:
        """Describe the data for run.json: episode count and the sources."""
        return {'episodes': self.episodes.n_episodes,
                'sources': [{k: source[k] for k in ('path', 'bytes', 'sha256', 'episodes')
                             if k in source} for source in self.sources]}

    def sha256s(self) -> set[str]:
        """SHA-256 of every source file."""
        return {source['sha256'] for source in self.sources}


def new_recorded_mask(recorded: RecordedEpisodes, seen: set[str]) -> np.ndarray:
    """Which recorded episodes come from files whose episodes the normalizers have not seen.

    Sources give their episode counts in batch order (:func:`magcla_ros.commands.train.
    load_recorded`); without counts every episode counts as new.
    """
    n = recorded.episodes.n_episodes
    counts = [source.get('episodes') for source in recorded.sources]
    if not seen or any(c is None for c in counts) or sum(counts) != n:
        return np.ones(n, dtype=bool)
    return np.concatenate([np.full(int(c), source['sha256'] not in seen, dtype=bool)
                           for c, source in zip(counts, recorded.sources)] or
                          [np.zeros(0, dtype=bool)])


def normalize_recorded(learner: MultiAgentDDPG, recorded: RecordedEpisodes,
                       seen: set[str], workers: Workers) -> int:
    """Update the normalizers from the recorded episodes they have not seen; return how many.

    The normalizers go on learning from new data after a warm start, as in online training,
    where every episode enters their running sums once, when it is collected: episodes of a
    file the source already normalized (its run.json ``normalized_sources``, else its recorded
    sources) are left out, so a chain of warm starts on a growing set of bags (``magcla
    loop``) counts each bag once instead of once per round. The replay buffer still holds every
    recorded episode.
    """
    mask = new_recorded_mask(recorded, seen)
    if not mask.any():
        return 0
    mine = recorded.for_worker(workers.rank, workers.world_size).select(
        mask[workers.rank::workers.world_size])
    if mine.n_episodes:
        learner.update_normalizers(mine, workers.all_reduce)
    else:
        # Another worker has new episodes: take part in its all_reduce with empty sums.
        learner.obs_norm.update(np.zeros((0, learner.layout.obs_dim), np.float32),
                                workers.all_reduce)
        learner.goal_norm.update(np.zeros((0, learner.layout.goal_dim), np.float32),
                                 workers.all_reduce)
    return int(mask.sum())
