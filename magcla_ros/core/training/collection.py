"""Collection: the episodes a cycle explores with, and the validation trials.

Every episode starts from a seeded reset
(:func:`~magcla_ros.core.evaluation.evaluate.training_seeds`: ``(seed, rank, epoch, cycle)``), so
no env state outlives a cycle and a resumed run collects exactly what an uninterrupted one does.
The actors see the actions executed at the previous step (zeros at t = 0).

With ``overlap_collection`` (off by default) the next cycle's episodes are collected on a second
thread while this cycle's updates run (:class:`BackgroundCollector`), so the envs step on one
core while the learner updates on the other; the episodes then come from the policy as it was
one cycle earlier. An epoch's first cycle always collects in line, so no collection spans a
checkpoint.

Fault-aware training (``train_faults`` > 0, :mod:`magcla_ros.core.learning.faults`): each cycle's
fault schedule comes, like its seeds, from ``(seed, rank, epoch, cycle)`` on its own stream; a
disabled agent's actuators execute the open pose, and the episodes carry the ``disabled`` mask.
With ``train_faults`` 0 nothing of it runs.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

from magcla_ros.core.evaluation import evaluate
from magcla_ros.core.files.config import ConfigError
from magcla_ros.core.learning.faults import EpisodeFaults, fault_candidates, training_faults
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.replay import EpisodeBatch
from magcla_ros.core.learning.train_config import TrainConfig
from magcla_ros.core.training.epoch_log import SectionTimer
from magcla_ros.core.training.workers import single_torch_thread, Workers


def collect_episodes(env: Any, learner: MultiAgentDDPG, seeds: Sequence[int], steps: int,
                     explore: bool, rng: np.random.Generator | None,
                     timer: SectionTimer | None = None, *, faults: EpisodeFaults | None = None
                     ) -> tuple[EpisodeBatch, np.ndarray]:
    """Run one episode per env from seeded resets; returns the episodes and last-step success.

    The actors see the actions executed at the previous step (zeros at t = 0). ``timer``
    receives the time spent choosing actions ('act', fault overrides included) and stepping the
    envs ('env step'). ``faults``: one schedule per env; the executed (overridden) actions are
    what is stepped, stored and fed back, and the episodes carry its ``disabled`` mask; the
    actors are given each step's mask (what they see with ``fault_input``).
    """
    with single_torch_thread():
        return _collect(env, learner, seeds, steps, explore, rng, timer or SectionTimer(),
                        faults)


def _collect(env: Any, learner: MultiAgentDDPG, seeds: Sequence[int], steps: int,
             explore: bool, rng: np.random.Generator | None, timer: SectionTimer,
             faults: EpisodeFaults | None) -> tuple[EpisodeBatch, np.ndarray]:
    clock = time.perf_counter
    begin = clock()
    obs = env.reset(list(seeds))
    n = len(seeds)
    observations = np.zeros((n, steps + 1, env.obs_dim), dtype=np.float32)
    achieved = np.zeros((n, steps + 1, env.goal_dim), dtype=np.float32)
    desired = np.zeros((n, steps, env.goal_dim), dtype=np.float32)
    actions = np.zeros((n, steps, env.action_dim), dtype=np.float32)
    previous = np.zeros((n, env.action_dim), dtype=np.float32)
    success = np.zeros(n, dtype=np.float32)
    timer.add('env reset', clock() - begin)
    act_time = step_time = 0.0
    disabled = None if faults is None else faults.disabled(env.partition.agents)
    for t in range(steps):
        observations[:, t] = obs['observation']
        achieved[:, t] = obs['achieved_goal']
        desired[:, t] = obs['desired_goal']
        tick = clock()
        action = learner.act(obs['observation'], obs['desired_goal'], previous, explore, rng,
                             None if disabled is None else disabled[:, t])
        if faults is not None:
            action = faults.executed(env.partition, action, t)
        tock = clock()
        obs, _, _, _, info = env.step(action)
        act_time, step_time = act_time + tock - tick, step_time + clock() - tock
        actions[:, t] = action
        previous = action
        success = np.asarray(info['is_success'], dtype=np.float32)
    observations[:, steps] = obs['observation']
    achieved[:, steps] = obs['achieved_goal']
    timer.add('act', act_time)
    timer.add('env step', step_time)
    return EpisodeBatch(observations, achieved, desired, actions, disabled), success


class BackgroundCollector:
    """Collects the next cycle's episodes on a second thread while this cycle's updates run.

    MuJoCo's ``mj_step`` and torch's kernels release the GIL, so on two cores the envs step on
    one while the learner updates on the other. The collector acts with
    :meth:`MultiAgentDDPG.acting_snapshot`, a frozen copy of the policy taken before the
    updates it overlaps: those episodes come from a policy one cycle older than in the
    sequential schedule. What it collects does not depend on thread timing (it owns the env
    and the exploration RNG while it runs), so overlapped runs are reproducible too.
    """

    def __init__(self) -> None:
        import concurrent.futures

        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix='collector')
        self._pending: Any = None
        self.timer = SectionTimer()

    def start(self, *args: Any, **kwargs: Any) -> None:
        """Start ``collect_episodes(*args, **kwargs)`` (no timer) in the background."""
        if self._pending is not None:
            raise RuntimeError('BackgroundCollector.start: the previous collection is pending')
        self._pending = self._pool.submit(collect_episodes, *args, self.timer, **kwargs)

    @property
    def pending(self) -> bool:
        """Whether a collection was started and not taken yet."""
        return self._pending is not None

    def result(self) -> tuple[EpisodeBatch, np.ndarray]:
        """Wait for the pending collection; re-raises its error."""
        pending, self._pending = self._pending, None
        return pending.result()

    def close(self) -> None:
        """Wait for a pending collection (its result is dropped) and stop the thread."""
        self._pending = None
        self._pool.shutdown(wait=True)


class TrainingEpisodes:
    """Where each cycle's exploring episodes come from: this worker's envs and explore RNG.

    ``n_episodes`` envs (0: offline; one env is still made, for the dimensions). Overlapped,
    cycle ``c + 1``'s episodes are started on the :class:`BackgroundCollector` by
    :meth:`prefetch` during cycle ``c``'s updates, and taken by :meth:`collect`.
    """

    def __init__(self, config: TrainConfig, workers: Workers, n_episodes: int,
                 env_threads: int | None, explore_rng: np.random.Generator,
                 timer: SectionTimer) -> None:
        self.config, self.rank, self.n_episodes = config, workers.rank, n_episodes
        self.horizon = evaluate.episode_steps(config.task)
        self.explore_rng, self.timer = explore_rng, timer
        overlap = n_episodes > 0 and config.overlap_collection
        # Overlapped, the envs step on the collector's thread only: the learner keeps the other
        # core.
        self.env = evaluate.make_batched_env(config.task, max(1, n_episodes),
                                             1 if overlap and env_threads is None
                                             else env_threads)
        self.background = BackgroundCollector() if overlap else None
        self.collect_time = 0.0
        """Seconds spent collecting in line (the background's are added by :meth:`close`)."""
        self.steps_collected = 0
        self.fault_agents: tuple[str, ...] | None = None
        """The agents a training fault is drawn from; None: fault-aware training is off."""
        if config.train_faults > 0:
            try:
                self.fault_agents = fault_candidates(config.train_fault_agents,
                                                     self.env.partition)
            except ValueError as error:
                self.env.close()
                raise ConfigError(f'train_fault_agents: {error}') from None

    def _seeds(self, epoch: int, cycle: int, rank: int | None = None) -> list[int]:
        return evaluate.training_seeds(self.config.seed, self.rank if rank is None else rank,
                                       epoch, cycle, self.n_episodes)

    def faults(self, epoch: int, cycle: int, rank: int | None = None) -> EpisodeFaults | None:
        """Return the fault schedule of a cycle's episodes (this worker's, or ``rank``'s)."""
        if self.fault_agents is None or not self.n_episodes:
            return None
        return training_faults(self.config.seed, self.rank if rank is None else rank, epoch,
                               cycle, self.n_episodes, self.horizon, self.config.train_faults,
                               self.fault_agents, self.config.train_fault_last_start)

    def fault_rows(self, epoch: int, world_size: int) -> list[dict[str, Any]]:
        """Return the ``faults.csv`` rows of every worker's faulted episodes of ``epoch``.

        The schedules are a function of (seed, rank, epoch, cycle), so rank 0 writes every
        worker's without asking them.
        """
        rows: list[dict[str, Any]] = []
        for rank in range(world_size):
            for cycle in range(self.config.cycles_per_epoch):
                schedule = self.faults(epoch, cycle, rank)
                if schedule is not None:
                    rows.extend(schedule.rows(epoch, cycle, rank,
                                              self._seeds(epoch, cycle, rank)))
        return rows

    def collect(self, learner: MultiAgentDDPG, epoch: int, cycle: int
                ) -> tuple[EpisodeBatch, np.ndarray]:
        """Return this cycle's episodes and their last-step success (prefetched or in line)."""
        tick = time.perf_counter()
        if self.background is not None and self.background.pending:
            with self.timer('wait for the collector'):
                result = self.background.result()
        else:
            result = collect_episodes(self.env, learner, self._seeds(epoch, cycle), self.horizon,
                                      True, self.explore_rng, self.timer,
                                      faults=self.faults(epoch, cycle))
            self.collect_time += time.perf_counter() - tick
        self.steps_collected += self.n_episodes * self.horizon
        return result

    def prefetch(self, learner: MultiAgentDDPG, epoch: int, cycle: int) -> None:
        """Overlapped: start collecting ``cycle`` of ``epoch`` (within the epoch only)."""
        if self.background is not None and cycle < self.config.cycles_per_epoch:
            self.background.start(self.env, learner.acting_snapshot(), self._seeds(epoch, cycle),
                                  self.horizon, True, self.explore_rng,
                                  faults=self.faults(epoch, cycle))

    def close(self) -> None:
        """Stop the background collector (its sections join the timer) and the envs."""
        if self.background is not None:
            self.background.close()
            self.timer.merge(self.background.timer, 'collector: ')
            self.collect_time += sum(self.background.timer.seconds.values())
        self.env.close()


class Validation:
    """This worker's share of the fixed validation trials, run with deterministic actions."""

    def __init__(self, config: TrainConfig, workers: Workers, env_threads: int | None) -> None:
        self.task, self.workers, self.env_threads = config.task, workers, env_threads
        self.horizon = evaluate.episode_steps(config.task)
        self.all_seeds = evaluate.validation_seeds(config.validation_trials) \
            if config.validation_trials else []
        self.seeds = self.all_seeds[workers.rank::workers.world_size]
        self.env: Any = None

    def success(self, learner: MultiAgentDDPG) -> float:
        """Success rate over every worker's trials (the env is made on first use)."""
        if self.env is None and self.seeds:
            self.env = evaluate.make_batched_env(self.task, len(self.seeds), self.env_threads)
        successes = 0.0
        if self.seeds:
            _, final = collect_episodes(self.env, learner, self.seeds, self.horizon, False, None)
            successes = float(final.sum())
        total, count = self.workers.sum([successes, len(self.seeds)])
        return total / count

    def close(self) -> None:
        """Close the validation envs, if any were made."""
        if self.env is not None:
            self.env.close()
