"""The training loop: Algorithm 1 with baselines' HER schedule, and the run it works on.

:func:`train` reads top to bottom in the order it runs: per epoch, per cycle, every worker
collects ``episodes_per_cycle`` exploring episodes (actors fed the actions executed at the
previous step), stores them, updates the normalizers, runs ``batches_per_cycle`` x (hindsight
sample, update) and moves the targets once. Every ``validate_every`` epochs the deterministic
policy runs the 50 validation trials; every epoch is logged, every ``checkpoint_every`` epochs
checkpointed. :class:`TrainingRun` holds what the loop works on and does each step by name.
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime
import math
import os
import pathlib
import socket
import sys
import time
from typing import Any, Iterator

import numpy as np
import torch

import magcla_ros
from magcla_ros.core.evaluation import evaluate
from magcla_ros.core.files.checkpoint import CheckpointError, load_metadata
from magcla_ros.core.files.config import ConfigError
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.replay import EpisodeBatch, EpisodeReplayBuffer, HindsightSampler
from magcla_ros.core.learning.replay import TransitionBatch
from magcla_ros.core.learning.torch_settings import cpu_model, denormals_flushed, precision_name
from magcla_ros.core.learning.train_config import TrainConfig
from magcla_ros.core.training.collection import TrainingEpisodes, Validation
from magcla_ros.core.training.epoch_log import EpochLog, SectionTimer
from magcla_ros.core.training.lifeboat import (Lifeboat, lifeboat_epoch, read_lifeboat,
                                               write_lifeboat)
from magcla_ros.core.training.recorded import normalize_recorded, RecordedEpisodes
from magcla_ros.core.training.run_folder import export_manifest, Progress, run_manifest, RunFolder
from magcla_ros.core.training.warm_start import (init_checkpoint_path, read_init_source,
                                                 warm_start)
from magcla_ros.core.training.workers import start_workers

EXPLORE_RNG, SAMPLE_RNG = 11, 12
"""Purposes in the seeds of each worker's exploration and sampling RNGs."""


def train(config: TrainConfig, run_dir: str | os.PathLike[str], resume: bool = False,
          export_dir: str | os.PathLike[str] | None = None, preset: str | None = None,
          progress_bar: bool = True, stop_after_epoch: int | None = None,
          env_threads: int | None = None, recorded: RecordedEpisodes | None = None,
          collect: bool = True, init_from: str | os.PathLike[str] | None = None,
          lifeboat: str | os.PathLike[str] | None = None) -> TrainResult:
    """Train ``config`` into ``run_dir`` (:mod:`~.run_folder`: the files, resume).

    ``stop_after_epoch`` ends the run after that epoch's checkpoint as if the process were
    killed there (no export): the resume tests use it; 0 returns right after the setup, as a
    run killed before its first checkpoint (``TrainResult.learner`` is the learner it starts
    with). ``env_threads`` sets the hand envs' stepping threads (default: all CPUs).
    ``recorded`` fills the replay buffer before the first cycle; ``collect=False`` trains on
    them alone (no env episodes, only updates and validation). ``init_from`` (a run folder or
    its checkpoint file) warm-starts a new run from that learner (:mod:`~.warm_start`); on
    resume it may be left out. ``lifeboat`` (a file path): the run's compact resumable state
    (:mod:`~.lifeboat`) is written there every ``lifeboat_every`` epochs, at the end and when
    training stops; on resume without a checkpoint in ``run_dir`` (a new machine) the run goes
    on from it, with a refilled replay buffer.
    """
    if export_dir is not None:
        from magcla_ros.core.learning.policy import export_target_problem

        # Before hours of training, not after them.
        if problem := export_target_problem(export_dir):
            raise ConfigError(f'cannot export there: {problem}')
    last_epoch = config.epochs if stop_after_epoch is None else min(config.epochs,
                                                                    stop_after_epoch)
    run = TrainingRun(config, run_dir, preset, env_threads, recorded, collect, lifeboat)
    try:
        run.open(resume, init_from, progress_bar)  # fresh, warm-started or resumed
        for epoch in range(run.progress.epoch, last_epoch):
            for cycle in range(config.cycles_per_epoch):
                with run.cycle():
                    if collect:
                        episodes = run.collect(epoch, cycle)  # actors + exploration noise
                        run.store(episodes)                   # replay buffer D, normalizers
                        run.prefetch(epoch, cycle + 1)        # overlapped: the next cycle's
                    for _ in range(config.batches_per_cycle):
                        run.update(run.sample())              # (S)HER minibatch; eq. 4, 5
                    run.update_targets()                      # eq. 6
            run.progress.epoch = epoch + 1
            validation = run.validate()
            wall_time = run.log_epoch(validation)
            if run.progress.epoch % config.checkpoint_every == 0 \
                    or run.progress.epoch == last_epoch:
                run.checkpoint(wall_time)
    finally:
        run.close()
        run.leave_lifeboat()  # also when stopped: the last checkpoint's, if newer
    return run.finish(export_dir)


@dataclasses.dataclass
class TrainResult:
    """What a training run did."""

    run_dir: pathlib.Path
    epochs_completed: int
    episodes: int
    env_steps: int
    updates: int
    wall_time_s: float
    validation_success: float | None
    export_dir: pathlib.Path | None
    collect_time_s: float
    """Seconds this process spent collecting training episodes (in line or in the background)."""
    update_time_s: float
    """Seconds this process spent storing, normalizing, sampling and updating."""
    steps_collected: int
    """Env steps this process collected (this worker; a resumed run counts from its start)."""
    updates_done: int
    """Updates this process ran."""
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    """Seconds per section of this process's training (the epoch profile); 'collector: ...'
    sections ran on the background collector's thread, at the same time as the others."""
    process_time_s: float = 0.0
    """Seconds this process trained (``wall_time_s`` also counts a resumed run's past)."""
    learner: MultiAgentDDPG | None = dataclasses.field(default=None, repr=False)
    """The trained learner (this worker's copy)."""
    session: dict[str, Any] = dataclasses.field(default_factory=dict)
    """How this process computed: its row of sessions.csv (``run_folder.SESSION_FIELDS``)."""

    @property
    def env_steps_per_s(self) -> float:
        """Env steps per second of collection (this worker)."""
        return self.steps_collected / self.collect_time_s if self.collect_time_s else math.nan

    @property
    def updates_per_s(self) -> float:
        """Updates per second of update time."""
        return self.updates_done / self.update_time_s if self.update_time_s else math.nan


def _rng(seed: int, rank: int, purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence((seed, rank, purpose)))


class TrainingRun:
    """One worker's run: envs, learner, replay buffer, sampler, RNGs, run folder and log.

    Made with the parts a fresh run starts with (offline, the env only gives the dimensions);
    :meth:`open` then starts the run folder or restores its last checkpoint.
    """

    def __init__(self, config: TrainConfig, run_dir: str | os.PathLike[str],
                 preset: str | None, env_threads: int | None,
                 recorded: RecordedEpisodes | None, collect: bool,
                 lifeboat: str | os.PathLike[str] | None = None) -> None:
        self.config, self.preset, self.collect_online = config, preset, collect
        self.lifeboat = None if lifeboat is None else pathlib.Path(lifeboat)
        self.restored_from = 'new'
        """How this process started the run: sessions.csv's ``restored_from``."""
        self.workers = workers = start_workers(config)
        if recorded is not None and recorded.episodes.n_episodes < workers.world_size:
            raise ConfigError(f'{recorded.episodes.n_episodes} recorded episodes for '
                              f'{workers.world_size} workers: every worker needs at least one')
        if not collect and recorded is None:
            raise ConfigError('training without collecting needs recorded episodes (bags)')
        self.recorded = recorded
        self.my_recorded = recorded.for_worker(workers.rank, workers.world_size) \
            if recorded else None
        self.horizon = horizon = evaluate.episode_steps(config.task)
        self.timer = SectionTimer()
        self.explore_rng = _rng(config.seed, workers.rank, EXPLORE_RNG)
        self.sample_rng = _rng(config.seed, workers.rank, SAMPLE_RNG)
        self.episodes = TrainingEpisodes(config, workers, config.total_episodes_per_cycle
                                         if collect else 0, env_threads, self.explore_rng,
                                         self.timer)
        env = self.episodes.env
        self.layout = ObservationLayout(env.partition, config.algo, env.obs_dim, env.goal_dim,
                                        fault_input=config.fault_input)
        torch.manual_seed(config.seed)
        self.learner = MultiAgentDDPG(self.layout, config, device=workers.device,
                                      horizon=horizon)
        self.buffer = EpisodeReplayBuffer(config.total_buffer_transitions, horizon, env.obs_dim,
                                          env.goal_dim, env.action_dim)
        self.sampler = HindsightSampler(evaluate.reward_function(config.task), config.replay_k,
                                        synchronized=config.replay == 'sher',
                                        n_agents=self.layout.n_agents)
        self.validation = Validation(config, workers, env_threads)
        self.folder = RunFolder(run_dir, workers)
        self.manifest = run_manifest(config, preset, workers, recorded, collect, self.layout)
        self.progress = Progress()
        self.log: EpochLog | None = None
        self.update_time = 0.0
        self._cycle_start = 0.0
        self._successes: list[float] = []
        self._losses: dict[str, list[float]] = {}

    # ------------------------------------------------------------------------- the set-up

    def open(self, resume: bool, init_from: str | os.PathLike[str] | None,
             progress_bar: bool) -> None:
        """Resume from the last checkpoint, or start a new run (warm-started from init_from)."""
        folder = self.folder
        init_path = init_checkpoint_path(init_from) if init_from is not None else None
        saved = folder.saved_run()
        if resume and folder.has_checkpoint():
            if saved is None:
                raise CheckpointError(f'{folder.run_file}: missing beside the checkpoint')
            folder.check_resumable(saved, self.config, self.manifest, init_path)
            # The run's own checkpoint holds the learner: the init source is not read again.
            self.manifest['init'] = saved.get('init')
            self.progress = folder.restore_checkpoint(self.learner, self.buffer,
                                                      self.explore_rng, self.sample_rng,
                                                      self.my_recorded)
            if self.workers.is_main:
                folder.truncate_faults(self.progress.epoch)  # rows after the checkpoint go
            self.restored_from = 'checkpoint'
        elif resume and self.lifeboat is not None and self.lifeboat.exists():
            # A new machine: the run folder went with the old one, its lifeboat did not.
            self._board(read_lifeboat(self.lifeboat), init_path)
        else:
            if folder.has_checkpoint() and not resume:
                raise CheckpointError(f'{folder.path} already holds a run; pass --resume to '
                                      'continue it or choose a new --run-dir')
            if resume and init_path is None and saved is not None:
                # Killed before its first checkpoint: start over from the same source.
                saved_init = saved.get('init')
                init_path = pathlib.Path(saved_init['path']) if saved_init else None
            self._start(init_path)
        self.log = EpochLog(folder, self.config, self.progress,
                            None if self.recorded is None else self.recorded.episodes.n_episodes,
                            self.collect_online, progress_bar)
        self.started = time.perf_counter()
        # The export reports the wall time of the last logged epoch (progress.csv's last row,
        # the checkpoint's), so a finished run exported again, or by `magcla export`, says the
        # same; the time this process took to load a finished run is no training.
        self.logged_wall_time = self.progress.wall_time_s
        self.updates_at_start = self.learner.n_updates
        self.session = self.session_record()
        folder.append_session(self.session)

    def session_record(self) -> dict[str, Any]:
        """Where and how this process trains: precision 'auto' differs between machines."""
        import mujoco

        return {
            'started_utc': datetime.datetime.now(datetime.timezone.utc).strftime(
                '%Y-%m-%d %H:%M:%S'),
            'from_epoch': self.progress.epoch,
            'precision': precision_name(self.learner.amp_dtype),
            'device': str(self.learner.device), 'torch_threads': torch.get_num_threads(),
            'env_threads': getattr(self.episodes.env, 'n_threads', ''), 'cpu': cpu_model(),
            'cpu_capability': torch.backends.cpu.get_cpu_capability(),
            'torch': torch.__version__, 'mujoco': mujoco.__version__,
            'package_version': magcla_ros.__version__, 'host': socket.gethostname(),
            'restored_from': self.restored_from,
        }

    def _start(self, init_path: pathlib.Path | None) -> None:
        """Start a new run: warm start, run.json, then the recorded episodes into the buffer."""
        learner, workers, recorded = self.learner, self.workers, self.recorded
        seen_by_normalizers: set[str] = set()
        if init_path is None and self.config.anchor_l2 > 0:
            raise ConfigError('anchor_l2: keeps the actors near a warm start\'s source; give '
                              'the source with --init-from (or set anchor_l2=0)')
        if init_path is not None:
            init = read_init_source(init_path)
            warm_start(learner, init, self.config)
            if self.config.anchor_l2 > 0:
                learner.set_anchor()
            self.manifest['init'] = init.manifest()
            seen_by_normalizers = init.normalized_sources()
        own_sources = recorded.sha256s() if recorded is not None else set()
        if own_sources or seen_by_normalizers:
            # For a later warm start from this run: the files the normalizers hold.
            self.manifest['normalized_sources'] = sorted(seen_by_normalizers | own_sources)
        if workers.distributed:
            # Every worker starts from rank 0's parameters (equal by seeding; made sure here).
            learner.load_state_dict(workers.broadcast_state(learner.state_dict()))
        self.folder.start(self.manifest)
        if self.my_recorded is not None:
            # Recorded episodes are episodes 0..n-1 of the ring; the chunks start after them.
            self.buffer.store(self.my_recorded)
            # The normalizers keep learning from new data, also after a warm start (as online
            # training does); episodes they already saw through the source are not added twice.
            normalize_recorded(learner, recorded, seen_by_normalizers, workers)
            self.progress.chunk_start = self.buffer.episodes_stored
        if init_path is not None and self.config.init_refill_epochs:
            with self.timer('warm-start refill'):
                self._refill_replay(self.config.init_refill_epochs, 0)

    def _board(self, boat: Lifeboat, init_path: pathlib.Path | None) -> None:
        """Go on from a lifeboat: text files, learner and RNGs, then refill replay and Adam."""
        config, folder, workers = self.config, self.folder, self.workers
        if workers.world_size != 1:
            raise CheckpointError(f'{boat.path}: lifeboats resume single-process runs only')
        saved = boat.run_manifest
        folder.check_resumable(saved, config, self.manifest, init_path)
        self.manifest = saved
        folder.start(saved)
        boat.write_text_files(folder.path)
        for epoch in range(boat.epoch):  # faults.csv is a function of (seed, epoch, cycle)
            if self.episodes.fault_agents is not None:
                folder.append_faults(self.episodes.fault_rows(epoch, workers.world_size))
        boat.restore_learner(self.learner)
        boat.restore_rngs(self.explore_rng, self.sample_rng, self.learner.normalizer_rng)
        meta = boat.metadata
        self.progress = Progress(epoch=boat.epoch, episodes=int(meta['episodes']),
                                 env_steps=int(meta['env_steps']),
                                 wall_time_s=float(meta['wall_time_s']),
                                 validation_success=meta.get('validation_success'))
        if self.my_recorded is not None:
            self.buffer.store(self.my_recorded)  # the normalizers saw them before
        with self.timer('lifeboat refill'):
            self._refill_replay(config.lifeboat_refill_epochs, boat.epoch)
        refilled = self.buffer.episodes_stored
        warmup = 0
        if boat.contents != 'full' and self.buffer.n_episodes:
            warmup = config.lifeboat_adam_warmup
            with self.timer('lifeboat Adam warm-up'), denormals_flushed(config.flush_denormals):
                self.learner.refill_optimizer_moments(self.sample, warmup)
        self.restored_from = (f'lifeboat {boat.path.name} (epoch {boat.epoch}, '
                              f'{boat.contents}; {refilled} episodes refilled, Adam warmed '
                              f'by {warmup} updates)')

    def _refill_replay(self, epochs: int, epoch: int) -> None:
        """Store ``epochs`` epochs' worth of exploring episodes of the learner as it stands."""
        if not self.collect_online:
            return
        for k in range(epochs * self.config.cycles_per_epoch):
            # Seeds of cycles past the epoch's last: episodes no training cycle collects.
            episodes, _ = self.episodes.collect(self.learner, epoch,
                                                self.config.cycles_per_epoch + k)
            self.buffer.store(episodes)  # the normalizers keep the sums they had

    # ---------------------------------------------------------------------------- a cycle

    @contextlib.contextmanager
    def cycle(self) -> Iterator[None]:
        """Count a cycle's time (update time: after collection), episodes and steps."""
        self._cycle_start = time.perf_counter()
        yield
        self.update_time += time.perf_counter() - self._cycle_start
        n = self.episodes.n_episodes * self.workers.world_size
        self.progress.episodes += n
        self.progress.env_steps += n * self.horizon
        self.log.cycle_done()

    def collect(self, epoch: int, cycle: int) -> EpisodeBatch:
        """Explore: this worker's episodes of the cycle, from fresh seeded resets."""
        episodes, success = self.episodes.collect(self.learner, epoch, cycle)
        self._successes.extend(success.tolist())
        self._cycle_start = time.perf_counter()
        return episodes

    def store(self, episodes: EpisodeBatch) -> None:
        """Store the episodes in the replay buffer and update the normalizers from them."""
        with self.timer('store + normalizers'):
            self.buffer.store(episodes)
            self.learner.update_normalizers(episodes, self.workers.all_reduce)

    def prefetch(self, epoch: int, cycle: int) -> None:
        """Overlapped: start collecting ``cycle`` on the collector thread during the updates."""
        self.episodes.prefetch(self.learner, epoch, cycle)

    def sample(self) -> TransitionBatch:
        """One hindsight minibatch (SHER: one shared start state for all agents; HER: each)."""
        with self.timer('sample'):
            return self.sampler.sample(self.buffer, self.config.total_batch_size,
                                       self.sample_rng)

    def update(self, batch: TransitionBatch) -> None:
        """Update every critic and actor on ``batch``; keep the losses for the epoch's log."""
        with self.timer('update'), denormals_flushed(self.config.flush_denormals):
            stats = self.learner.update(batch, self.workers.all_reduce)
        for key, value in stats.items():
            self._losses.setdefault(key, []).append(value)

    def update_targets(self) -> None:
        """Move the target networks towards the learned ones (once per cycle)."""
        with self.timer('update targets'), denormals_flushed(self.config.flush_denormals):
            self.learner.update_targets()

    # --------------------------------------------------------------------- end of an epoch

    def validate(self) -> float | None:
        """Run the validation trials if the epoch is due; their success rate, else None."""
        validation = None
        tick = time.perf_counter()
        epoch = self.progress.epoch
        if self.validation.all_seeds and (epoch % self.config.validate_every == 0
                                          or epoch == self.config.epochs):
            validation = self.validation.success(self.learner)
            self.progress.validation_success = validation
        self.timer.add('validation', time.perf_counter() - tick)
        return validation

    def log_epoch(self, validation: float | None) -> float:
        """Log the epoch (rank 0), start the next one's counts; return the run's wall time."""
        tick = time.perf_counter()
        train_total, train_count = self.workers.sum([sum(self._successes),
                                                     len(self._successes)])
        # Offline there are no training episodes, so no training success.
        train_success = train_total / train_count if train_count else math.nan
        wall_time = self.logged_wall_time = self.wall_time()
        self.log.epoch_done(self.progress, self.learner.n_updates, wall_time, train_success,
                            validation, self._losses, bool(self.episodes.collect_time),
                            bool(self.update_time))
        if self.episodes.fault_agents is not None and self.workers.is_main:
            self.folder.append_faults(self.episodes.fault_rows(self.progress.epoch - 1,
                                                               self.workers.world_size))
        self._successes, self._losses = [], {}
        self.timer.add('log', time.perf_counter() - tick)
        return wall_time

    def checkpoint(self, wall_time: float) -> None:
        """Write this worker's replay chunk, then (rank 0) the checkpoint file."""
        with self.timer('checkpoint'):
            self.folder.save_checkpoint(self.learner, self.buffer, self.progress,
                                        self.explore_rng, self.sample_rng, wall_time)
        epoch = self.progress.epoch
        if self.lifeboat is not None and self.workers.is_main and (
                epoch % self.config.lifeboat_every == 0 or epoch == self.config.epochs):
            with self.timer('lifeboat'):
                write_lifeboat(self.folder.path, self.lifeboat)

    def leave_lifeboat(self) -> None:
        """Write the lifeboat of the last checkpoint if the one at the path is older.

        Runs on the way out of :func:`train`, also when it is stopped or fails: a failure to
        write is reported, never raised over what stopped the run.
        """
        if self.lifeboat is None or not self.workers.is_main or \
                not self.folder.has_checkpoint():
            return
        try:
            epoch = int(load_metadata(self.folder.checkpoint_file)['epoch'])
            if epoch > (lifeboat_epoch(self.lifeboat) or -1):
                write_lifeboat(self.folder.path, self.lifeboat)
        except (OSError, CheckpointError) as error:
            print(f'magcla train: could not write the lifeboat {self.lifeboat}: {error}',
                  file=sys.stderr)

    # ----------------------------------------------------------------------------- the end

    def wall_time(self) -> float:
        """Seconds the run has trained, with a resumed run's past."""
        return self.progress.wall_time_s + time.perf_counter() - self.started

    def close(self) -> None:
        """Stop the collector, close the log and the envs."""
        self.episodes.close()
        if self.log is not None:
            self.log.close()
        self.validation.close()

    def finish(self, export_dir: str | os.PathLike[str] | None) -> TrainResult:
        """Export the policy if the run is complete (rank 0); what the run did."""
        config, progress, learner, workers = self.config, self.progress, self.learner, \
            self.workers
        wall_time = self.wall_time()
        exported = None
        if export_dir is not None and progress.epoch == config.epochs and workers.is_main:
            exported = self.export(export_dir, self.logged_wall_time)
        workers.barrier()
        return TrainResult(self.folder.path, progress.epoch, progress.episodes,
                           progress.env_steps, learner.n_updates, wall_time,
                           progress.validation_success, exported, self.episodes.collect_time,
                           self.update_time, self.episodes.steps_collected,
                           learner.n_updates - self.updates_at_start, self.timer.seconds,
                           time.perf_counter() - self.started, learner, self.session)

    def export(self, export_dir: str | os.PathLike[str], wall_time: float) -> pathlib.Path:
        """Export the policy with the manifest's ``training`` block."""
        from magcla_ros.core.learning.policy import export_policy

        progress = self.progress
        return export_policy(self.learner, export_dir, export_manifest(
            self.config, self.manifest, run_dir=str(self.folder.path),
            validation_success=progress.validation_success, epochs=progress.epoch,
            episodes=progress.episodes, env_steps=progress.env_steps,
            updates=self.learner.n_updates, wall_time_s=wall_time,
            world_size=self.workers.world_size, fault_agents=self.episodes.fault_agents))
