"""The run folder: its layout, run.json, progress.csv, checkpoints and the resume checks.

A run folder holds::

    run.json                       task, algorithm, replay, seed, the whole config
    progress.csv                   one row per epoch (rank 0)
    tb/                            TensorBoard events: charts/, losses/, eval/ (rank 0)
    checkpoint.safetensors         learner state + metadata of the last checkpoint (rank 0)
    replay/rank<r>/<epoch>.safetensors
                                   episodes worker r added since the previous checkpoint, and
                                   its RNG states at that checkpoint (append-only chunks); with
                                   a disabled mask in the buffer also ``episodes.disabled``
    faults.csv                     fault-aware training only: every faulted training episode
                                   (rank 0,
                                   :data:`~magcla_ros.core.learning.faults.FAULTS_CSV_FIELDS`)
    sessions.csv                   one row per start or resume: where and how it computed
                                   (:data:`SESSION_FIELDS`: the precision 'auto' resolved to,
                                   threads, CPU, versions), since a long run may be resumed on
                                   other machines (rank 0)

Resuming gives bit-identical results to an uninterrupted run with the same seed: the learner
(networks, targets, Adam, normalizers), every RNG and the replay contents are restored, and no env
state has to be: each cycle starts from fresh resets seeded by ``(seed, rank, epoch, cycle)``
(:func:`~magcla_ros.core.evaluation.evaluate.training_seeds`). Every file is written atomically
(:mod:`~magcla_ros.core.files.checkpoint`), the main checkpoint last, so a crash at any moment
leaves the previous consistent checkpoint; rows, events and chunks written after it are discarded
on resume. Recorded episodes are not copied into the chunks: a resumed run is given them again and
refuses sources that changed.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import pathlib
import shutil
from typing import Any, Mapping, Sequence

import numpy as np
import torch

import magcla_ros
from magcla_ros.core.files.atomic_files import atomic_write_json, atomic_write_text
from magcla_ros.core.files.checkpoint import (
    CheckpointError,
    flatten_state,
    generator_state,
    load_metadata,
    load_tensors,
    save_tensors,
    set_generator_state,
    unflatten_state,
)
from magcla_ros.core.files.run_files import (  # noqa: F401 (re-exported)
    CHECKPOINT_FILE, PROGRESS_FILE, REPLAY_DIR, RUN_FILE, SESSIONS_FILE, TENSORBOARD_DIR)
from magcla_ros.core.learning.faults import FAULTS_CSV_FIELDS, FAULTS_FILE
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.replay import EpisodeBatch, EpisodeReplayBuffer
from magcla_ros.core.learning.train_config import LEGACY_DEFAULTS, TrainConfig
from magcla_ros.core.training.workers import Workers

CHECKPOINT_FORMAT = 'magcla-checkpoint/1'
CSV_FIELDS = ('epoch', 'episodes', 'env_steps', 'updates', 'wall_time_s', 'train_success',
              'validation_success', 'critic_loss', 'actor_loss', 'q_mean')
"""progress.csv columns; everything but wall_time_s is identical for a resumed run."""
# Config fields a resumed run may change: how far to train, how often to log, where to run.
RESUMABLE_CHANGES = ('epochs', 'validate_every', 'checkpoint_every', 'device', 'threads',
                     'flush_denormals', 'lifeboat_every', 'lifeboat_refill_epochs',
                     'lifeboat_adam_warmup')
SESSION_FIELDS = ('started_utc', 'from_epoch', 'precision', 'device', 'torch_threads',
                  'env_threads', 'cpu', 'cpu_capability', 'torch', 'mujoco', 'package_version',
                  'host', 'restored_from')
"""sessions.csv columns: one row per process that trained the run, for its provenance only
(nothing reads them back; a run resumed elsewhere continues whatever they say).
``restored_from``: 'new', 'checkpoint', or 'lifeboat' with what the resume refilled (a file
written before the column existed gets it, empty in its old rows, at the next append)."""
# What a replay chunk keeps of each episode (EpisodeReplayBuffer arrays of the same names).
EPISODE_FIELDS = ('obs', 'achieved_goal', 'desired_goal', 'actions')


@dataclasses.dataclass
class Progress:
    """Counters that a checkpoint carries over."""

    epoch: int = 0                 # epochs completed
    episodes: int = 0              # episodes collected, all workers
    env_steps: int = 0             # env steps, all workers
    wall_time_s: float = 0.0       # training time before this process started
    validation_success: float | None = None
    episodes_stored: int = 0       # episodes this worker ever stored
    chunk_start: int = 0           # first episode this worker stored after the last checkpoint


def run_manifest(config: TrainConfig, preset: str | None, workers: Workers,
                 recorded: Any, collect: bool, layout: ObservationLayout) -> dict[str, Any]:
    """Return run.json for a new run (``recorded``: :class:`~.recorded.RecordedEpisodes`)."""
    return {
        'task': config.task, 'algo': config.algo, 'replay': config.replay, 'seed': config.seed,
        'preset': preset, 'world_size': workers.world_size,
        'package_version': magcla_ros.__version__,
        'config': json.loads(json.dumps(dataclasses.asdict(config))),
        'collect': collect,
        'recorded': recorded.manifest() if recorded is not None else None,
        # What a warm start from this run checks the new run's layout against.
        'layout': json.loads(json.dumps(layout.manifest())),
        'init': None,
    }


def export_manifest(config: TrainConfig, run: Mapping[str, Any], *, run_dir: str,
                    validation_success: float | None, epochs: int, episodes: int | None,
                    env_steps: int | None, updates: int, wall_time_s: float | None,
                    world_size: int, fault_agents: Sequence[str] | None,
                    **training: Any) -> dict[str, Any]:
    """Return the fields an exported policy's manifest adds about the run that trained it.

    One function for both exports, the trainer's at the end of a run and
    :func:`~.warm_start.export_checkpoint_policy`'s from any checkpoint, so that a model
    exported mid-run says everything a finished one says. ``run`` is the run's run.json
    (preset, collect, recorded, init); ``training`` adds entries to the ``training`` block.
    """
    faults = {} if fault_agents is None else {'train_faults': {
        'rate': config.train_faults, 'agents': list(fault_agents)}}
    return {
        'task': config.task, 'replay': config.replay, 'seed': config.seed,
        'preset': run.get('preset'), 'validation_success': validation_success,
        'run_dir': run_dir,
        'training': {
            'epochs': epochs, 'cycles_per_epoch': config.cycles_per_epoch,
            'batches_per_cycle': config.batches_per_cycle,
            'episodes_per_cycle': (config.total_episodes_per_cycle * world_size
                                   if run.get('collect', True) else 0),
            'episodes': episodes, 'env_steps': env_steps,
            'updates': updates,
            'wall_time_s': None if wall_time_s is None else round(wall_time_s, 3),
            'workers': world_size,
            'emulated_workers': config.emulated_workers,
            'batch_size': config.total_batch_size,
            'collect': run.get('collect', True),
            'recorded': run.get('recorded'),
            'init': run.get('init'),
            **faults,
            **training,
        },
    }


class RunFolder:
    """One worker's view of a run folder: every path in it, and every read and write."""

    def __init__(self, path: str | os.PathLike[str], workers: Workers) -> None:
        self.path = pathlib.Path(path)
        self.workers = workers
        self.run_file = self.path / RUN_FILE
        self.progress_file = self.path / PROGRESS_FILE
        self.checkpoint_file = self.path / CHECKPOINT_FILE
        self.tensorboard_dir = self.path / TENSORBOARD_DIR
        self.replay_dir = self.path / REPLAY_DIR
        self.faults_file = self.path / FAULTS_FILE
        self.sessions_file = self.path / SESSIONS_FILE

    # --------------------------------------------------------------------------- run.json

    def has_checkpoint(self) -> bool:
        """Whether a checkpoint was written (the run can be resumed)."""
        return self.checkpoint_file.exists()

    def saved_run(self) -> dict[str, Any] | None:
        """Return the run.json of the run in this folder, or None if there is none."""
        return json.loads(self.run_file.read_text()) if self.run_file.exists() else None

    def start(self, manifest: Mapping[str, Any]) -> None:
        """Write run.json of a new run (rank 0); every worker waits for it.

        A run killed before its first checkpoint starts over: its rows, events and chunks go.
        """
        if self.workers.is_main:
            self.path.mkdir(parents=True, exist_ok=True)
            if self.run_file.exists():
                self.progress_file.unlink(missing_ok=True)
                self.faults_file.unlink(missing_ok=True)
                self.sessions_file.unlink(missing_ok=True)
                shutil.rmtree(self.replay_dir, ignore_errors=True)
                shutil.rmtree(self.tensorboard_dir, ignore_errors=True)
            atomic_write_json(self.run_file, manifest)
        self.workers.barrier()

    def check_resumable(self, saved: Mapping[str, Any], config: TrainConfig,
                        manifest: Mapping[str, Any], init_path: pathlib.Path | None) -> None:
        """Refuse to resume the run ``saved`` (its run.json) otherwise than it was started.

        ``manifest`` is run.json as this process would write it; ``init_path`` the warm-start
        source given now (None: none named, which is always fine).
        """
        if saved.get('collect', True) != manifest['collect']:
            raise CheckpointError(f'{self.path}: the run was started with collect='
                                  f'{saved.get("collect", True)}; resume it the same way')
        self._check_same_sources(saved.get('recorded'), manifest['recorded'])
        if saved.get('world_size') != self.workers.world_size:
            raise CheckpointError(f'{self.path}: the run had {saved.get("world_size")} '
                                  f'workers, this one has {self.workers.world_size}; resume '
                                  'with the same number')
        now = json.loads(json.dumps(dataclasses.asdict(config)))
        # A run.json older than a field was trained with that field's legacy value.
        for key, value in {**LEGACY_DEFAULTS, **saved.get('config', {})}.items():
            if key not in RESUMABLE_CHANGES and now.get(key) != value:
                raise CheckpointError(f'{self.path}: cannot resume with {key}={now.get(key)!r}, '
                                      f'the run was started with {key}={value!r}')
        self._check_same_init(saved.get('init'), init_path)

    def _check_same_sources(self, saved: Mapping[str, Any] | None,
                            now: Mapping[str, Any] | None) -> None:
        """Refuse to resume with recorded data other than the run started with."""
        def files(recorded: Mapping[str, Any] | None) -> list[tuple[str, int, str]]:
            sources = (recorded or {}).get('sources', [])
            return [(s['path'], int(s['bytes']), s['sha256']) for s in sources]

        before, after = files(saved), files(now)
        if before == after and (saved or {}).get('episodes') == (now or {}).get('episodes'):
            return
        changed = [path for path, size, digest in before
                   if (path, size, digest) not in after]
        added = [path for path, _, _ in after if path not in {p for p, _, _ in before}]
        raise CheckpointError(
            f'{self.path}: the recorded episodes differ from the ones the run started with '
            f'(changed or missing: {changed or "none"}; new: {added or "none"}); resume with '
            'the same bags, unchanged')

    def _check_same_init(self, saved: Mapping[str, Any] | None,
                         init_path: pathlib.Path | None) -> None:
        """Refuse an ``init_from`` other than the one the run was started from."""
        if init_path is None:
            return
        if saved is None:
            raise CheckpointError(f'{self.path}: the run was started from scratch, not from '
                                  f'{init_path}; resume it without an init source')
        if pathlib.Path(saved['path']) != init_path.resolve():
            raise CheckpointError(f'{self.path}: the run was started from {saved["path"]}, '
                                  f'not from {init_path}; resume it with the same (or no) init '
                                  'source')

    # ------------------------------------------------------------------------ progress.csv

    def truncate_progress(self, epoch: int) -> None:
        """Keep the header and the rows of epochs <= ``epoch`` (later ones were never saved)."""
        if not self.progress_file.exists():
            return
        with open(self.progress_file, newline='') as stream:
            rows = [row for row in csv.DictReader(stream) if int(row['epoch']) <= epoch]
        atomic_write_text(self.progress_file, _csv_text(rows, header=True))

    def append_progress(self, row: Mapping[str, Any]) -> None:
        """Append one epoch's row (the header first, in a new file), synced to disk."""
        _append_rows(self.progress_file, [row], CSV_FIELDS)

    # -------------------------------------------------------------------------- faults.csv

    def truncate_faults(self, epochs_done: int) -> None:
        """Keep the fault rows of the first ``epochs_done`` epochs (0-based ``epoch`` below)."""
        if not self.faults_file.exists():
            return
        with open(self.faults_file, newline='') as stream:
            rows = [row for row in csv.DictReader(stream) if int(row['epoch']) < epochs_done]
        atomic_write_text(self.faults_file, _csv_text(rows, header=True,
                                                      fields=FAULTS_CSV_FIELDS))

    def append_faults(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Append one epoch's faulted episodes (the file starts with its header)."""
        _append_rows(self.faults_file, rows, FAULTS_CSV_FIELDS)

    # ------------------------------------------------------------------------ sessions.csv

    def append_session(self, row: Mapping[str, Any]) -> None:
        """Append the row of the process that starts training now (rank 0), synced to disk."""
        if not self.workers.is_main:
            return
        if self.sessions_file.exists():
            with open(self.sessions_file, newline='') as stream:
                reader = csv.DictReader(stream)
                rows = list(reader)
            if tuple(reader.fieldnames or ()) != SESSION_FIELDS:
                # Columns added since the file was started: rewritten once, old rows kept.
                atomic_write_text(self.sessions_file,
                                  _csv_text(rows, header=True, fields=SESSION_FIELDS))
        _append_rows(self.sessions_file, [row], SESSION_FIELDS)

    # ------------------------------------------------------------------------- checkpoints

    def chunk_path(self, epoch: int) -> pathlib.Path:
        """Return this worker's replay chunk of the checkpoint after ``epoch``."""
        return self.replay_dir / f'rank{self.workers.rank}' / f'{epoch:06d}.safetensors'

    def chunks(self) -> list[pathlib.Path]:
        """List this worker's replay chunk files in epoch order (temporary files left out)."""
        folder = self.replay_dir / f'rank{self.workers.rank}'
        return sorted(p for p in folder.glob('*.safetensors') if not p.name.startswith('.'))

    def save_checkpoint(self, learner: MultiAgentDDPG, buffer: EpisodeReplayBuffer,
                        progress: Progress, explore_rng: np.random.Generator,
                        sample_rng: np.random.Generator, wall_time_s: float) -> None:
        """Write this worker's replay chunk, then (rank 0, after all chunks) the checkpoint."""
        workers = self.workers
        # 1. The episodes stored since the last checkpoint, and this worker's RNGs.
        first, stored = progress.chunk_start, buffer.episodes_stored
        episodes = _newest_episodes(buffer, first, stored)
        rng_tensors, rng_skeleton = flatten_state({'torch': torch.get_rng_state()}, 'rng')
        save_tensors(self.chunk_path(progress.epoch),
                     {**{f'episodes.{k}': v for k, v in episodes.items()}, **rng_tensors},
                     {'epoch': progress.epoch, 'first_episode': first, 'end_episode': stored,
                      'rng': _rng_states(explore_rng, sample_rng, learner),
                      'torch_rng': rng_skeleton})
        workers.barrier()
        # 2. The learner and the counters: written last, so it only names complete chunks.
        if workers.is_main:
            metadata = {
                'format': CHECKPOINT_FORMAT, 'epoch': progress.epoch,
                'episodes': progress.episodes, 'env_steps': progress.env_steps,
                'wall_time_s': wall_time_s, 'validation_success': progress.validation_success,
                'episodes_stored': stored, 'world_size': workers.world_size,
            }
            save_tensors(self.checkpoint_file,
                         {f'learner.{k}': v for k, v in learner.state_dict().items()}, metadata)
        workers.barrier()
        progress.chunk_start = stored
        # 3. Chunks wholly overwritten in the ring are never needed again (the current one
        # holds the RNG states, so it stays).
        oldest_kept = stored - buffer.capacity
        if oldest_kept > 0:
            for path in self.chunks():
                meta = load_metadata(path)
                if meta['end_episode'] <= oldest_kept and meta['epoch'] < progress.epoch:
                    path.unlink()

    def restore_checkpoint(self, learner: MultiAgentDDPG, buffer: EpisodeReplayBuffer,
                           explore_rng: np.random.Generator, sample_rng: np.random.Generator,
                           recorded: EpisodeBatch | None) -> Progress:
        """Load the checkpoint, rebuild this worker's ring from its chunks, restore the RNGs.

        ``recorded`` (this worker's recorded episodes) were stored first, as episodes
        ``0..len-1``; they are stored again here instead of being read from chunks.
        """
        tensors, meta = load_tensors(self.checkpoint_file)
        if not isinstance(meta, dict) or meta.get('format') != CHECKPOINT_FORMAT:
            raise CheckpointError(f'{self.checkpoint_file}: not a {CHECKPOINT_FORMAT} file')
        learner.load_state_dict({k[len('learner.'):]: v for k, v in tensors.items()
                                 if k.startswith('learner.')})
        epoch, stored = int(meta['epoch']), int(meta['episodes_stored'])
        # The ring after storing episodes 0..stored-1 holds episode e in slot e % capacity.
        covered = max(0, stored - buffer.capacity)
        if recorded is not None:
            buffer.store(recorded)
            covered = max(covered, recorded.n_episodes)
        last_meta: dict[str, Any] | None = None
        last_tensors: dict[str, torch.Tensor] = {}
        for path in self.chunks():
            chunk_meta = load_metadata(path)
            if chunk_meta['epoch'] > epoch:
                path.unlink()  # written after the checkpoint by a run that was then killed
                continue
            if chunk_meta['end_episode'] <= covered and chunk_meta['epoch'] < epoch:
                continue  # wholly overwritten in the ring
            chunk_tensors, _ = load_tensors(path)
            if chunk_meta['epoch'] == epoch:
                last_meta, last_tensors = chunk_meta, chunk_tensors
            numbers = chunk_tensors['episodes.numbers'].numpy()
            keep = numbers >= covered
            if not keep.any():
                continue
            if numbers[keep][0] != covered:
                raise CheckpointError(f'{path}: replay chunks leave a gap at episode {covered}')
            slots = numbers[keep] % buffer.capacity
            for name in EPISODE_FIELDS:
                getattr(buffer, name)[slots] = chunk_tensors[f'episodes.{name}'].numpy()[keep]
            if 'episodes.disabled' in chunk_tensors:
                disabled = chunk_tensors['episodes.disabled'].numpy()
                buffer.keep_disabled_mask(disabled.shape[-1])
                buffer.disabled[slots] = disabled[keep]
            elif buffer.disabled is not None:
                buffer.disabled[slots] = False   # a chunk without a mask: healthy episodes
            covered = int(numbers[keep][-1]) + 1
        if covered != stored or last_meta is None:
            raise CheckpointError(f'{self.path}: replay chunks of rank {self.workers.rank} '
                                  f'cover episodes up to {covered}, the checkpoint needs '
                                  f'{stored} (chunk of epoch {epoch} '
                                  f'{"found" if last_meta else "missing"})')
        buffer.n_episodes = min(stored, buffer.capacity)
        buffer.next_slot = stored % buffer.capacity
        buffer.episodes_stored = stored
        set_generator_state(explore_rng, last_meta['rng']['explore'])
        set_generator_state(sample_rng, last_meta['rng']['sample'])
        set_generator_state(learner.normalizer_rng, last_meta['rng']['normalizer'])
        torch.set_rng_state(unflatten_state(last_meta['torch_rng'], last_tensors)['torch'])
        return Progress(epoch=epoch, episodes=int(meta['episodes']),
                        env_steps=int(meta['env_steps']),
                        wall_time_s=float(meta['wall_time_s']),
                        validation_success=meta.get('validation_success'),
                        episodes_stored=stored, chunk_start=stored)


def _rng_states(explore_rng: np.random.Generator, sample_rng: np.random.Generator,
                learner: MultiAgentDDPG) -> dict[str, Any]:
    return {'explore': generator_state(explore_rng), 'sample': generator_state(sample_rng),
            'normalizer': generator_state(learner.normalizer_rng)}


def _newest_episodes(buffer: EpisodeReplayBuffer, first: int, end: int
                     ) -> dict[str, np.ndarray]:
    """Episodes ``[first, end)`` (numbered in storing order) still in the ring, in order."""
    first = max(first, end - buffer.capacity)
    slots = np.arange(first, end) % buffer.capacity
    episodes = {**{name: getattr(buffer, name)[slots] for name in EPISODE_FIELDS},
                'numbers': np.arange(first, end, dtype=np.int64)}
    if buffer.disabled is not None:
        # Only a buffer that keeps a mask writes one: chunks of healthy runs stay as they were.
        episodes['disabled'] = buffer.disabled[slots]
    return episodes


def _csv_text(rows: Sequence[Mapping[str, Any]], header: bool,
              fields: Sequence[str] = CSV_FIELDS) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator='\n')
    if header:
        writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k, '') for k in fields})
    return buffer.getvalue()


def _append_rows(path: pathlib.Path, rows: Sequence[Mapping[str, Any]],
                 fields: Sequence[str]) -> None:
    """Append CSV rows (the header first, in a new file), synced to disk."""
    new = not path.exists()
    with open(path, 'a', newline='') as stream:
        stream.write(_csv_text(rows, header=new, fields=fields))
        stream.flush()
        os.fsync(stream.fileno())
