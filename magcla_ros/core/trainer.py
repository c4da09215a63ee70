"""The training loop: collect, store, normalize, sample, update, validate, log, checkpoint.

:func:`train` reads top to bottom in the order it runs (Algorithm 1, with baselines' HER
schedule): per epoch, per cycle, every worker collects ``episodes_per_cycle`` exploring
episodes (actors fed the actions executed at the previous step), stores them, updates the
normalizers, runs ``batches_per_cycle`` x (hindsight sample, update) and moves the targets once.
Every ``validate_every`` epochs the deterministic policy runs the 50 validation trials.

With ``overlap_collection`` (off by default) the next cycle's episodes are collected on a second
thread while this cycle's updates run (:class:`BackgroundCollector`), so the envs step on one
core while the learner updates on the other; the episodes then come from the policy as it was
one cycle earlier. :class:`SectionTimer` records where the time goes (the epoch profile that
``magcla train`` prints and ``bench/bench_train.py`` reports).

A run folder holds::

    run.json                       task, algorithm, replay, seed, the whole config
    progress.csv                   one row per epoch (rank 0)
    tb/                            TensorBoard events: charts/, losses/, eval/ (rank 0)
    checkpoint.safetensors         learner state + metadata of the last checkpoint (rank 0)
    replay/rank<r>/<epoch>.safetensors
                                   episodes worker r added since the previous checkpoint, and
                                   its RNG states at that checkpoint (append-only chunks)

Recorded episodes (``recorded``: episodes read from ROS 2 bags by
:mod:`magcla_ros.bag.episodes`, which the caller does, so the core stays ROS-free) fill the replay
buffer before the first cycle, and the normalizers are updated from them once. With
``collect=False`` the cycles only sample and update (offline training); with ``collect=True``
online episodes are added to the same buffer. The sampler relabels recorded episodes like
collected ones (HER/SHER). run.json lists every recorded source with its size and SHA-256;
recorded episodes are not copied into the replay chunks: a resumed run is given them again and
refuses sources that changed.

Resuming (``resume=True``) gives bit-identical results to an uninterrupted run with the same
seed: the learner (networks, targets, Adam, normalizers), every RNG and the replay contents are
restored, and no env state has to be: each cycle starts from fresh resets seeded by
``(seed, rank, epoch, cycle)`` (:func:`~magcla_ros.core.evaluate.training_seeds`). Every file is
written atomically (:mod:`~magcla_ros.core.checkpoint`), the main checkpoint last, so a crash
at any moment leaves the previous consistent checkpoint; rows, events and chunks written after
it are discarded on resume.

Warm start (``init_from``: another run's folder or its ``checkpoint.safetensors``): a *new* run
whose learner (actors, critics, targets, both Adam states, the normalizers' running sums) is
the source checkpoint's, bit for bit, instead of a fresh initialization. Everything else is the
new run's own: epoch, episode, step and update counters start at 0, the replay buffer starts
empty (offline: only the recorded episodes), and the seed (exploration, sampling, normalizer
draws) is its config's. The source file is read once, as safetensors bytes (never unpickled),
next to its run.json; a source of another task, algorithm, observation layout, network sizes
or normalizer clipping is refused (:data:`INIT_STRUCTURE`, :class:`CheckpointError`). run.json
and the exported manifest's ``training`` block record the source (``init``: path, size,
SHA-256, its epoch and updates, and the source's own ``init``, so a chain of warm starts keeps
its lineage). A warm-started run resumes from its own checkpoint like any other (the source is
not read again; it may have changed since); killed before its first checkpoint, it starts over
from the source named in run.json.

Several workers (``torchrun --nproc_per_node N -m magcla_ros.core.trainer ...``, or
``magcla train`` under torchrun) each collect their own episodes with their own seeds and keep
their own replay buffer, as baselines' MPI workers; gradients are averaged and normalizer sums
added with ``torch.distributed.all_reduce`` (gloo on CPU, nccl on CUDA), so every worker holds
the same parameters. Rank 0 logs, checkpoints and exports.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import pathlib
import shutil
import sys
import time
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch

import magcla_ros
from magcla_ros.core import evaluate
from magcla_ros.core.checkpoint import (
    atomic_write_json,
    atomic_write_text,
    CheckpointError,
    decode_tensors,
    flatten_state,
    generator_state,
    load_metadata,
    load_tensors,
    save_tensors,
    set_generator_state,
    unflatten_state,
)
from magcla_ros.core.config import ConfigError, from_mapping
from magcla_ros.core.layout import ObservationLayout
from magcla_ros.core.learner import configure_torch, MultiAgentDDPG
from magcla_ros.core.replay import EpisodeBatch, EpisodeReplayBuffer, HindsightSampler
from magcla_ros.core.train_config import TrainConfig

RUN_FILE = 'run.json'
PROGRESS_FILE = 'progress.csv'
CHECKPOINT_FILE = 'checkpoint.safetensors'
TENSORBOARD_DIR = 'tb'
REPLAY_DIR = 'replay'
CHECKPOINT_FORMAT = 'magcla-checkpoint/1'
CSV_FIELDS = ('epoch', 'episodes', 'env_steps', 'updates', 'wall_time_s', 'train_success',
              'validation_success', 'critic_loss', 'actor_loss', 'q_mean')
"""progress.csv columns; everything but wall_time_s is identical for a resumed run."""
# Config fields a resumed run may change: how far to train, how often to log, where to run.
RESUMABLE_CHANGES = ('epochs', 'validate_every', 'checkpoint_every', 'device', 'threads')
# Config fields a warm-started run must share with its source: what the networks' weights and
# the normalizers' sums mean (task, actor inputs, widths, how observations are normalized).
INIT_STRUCTURE = ('task', 'algo', 'hidden_sizes', 'clip_obs', 'norm_clip', 'norm_eps')
AllReduce = Callable[[torch.Tensor], None]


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
        e = self.episodes
        return EpisodeBatch(e.obs[rank::world_size], e.achieved_goal[rank::world_size],
                            e.desired_goal[rank::world_size], e.actions[rank::world_size])

    def manifest(self) -> dict[str, Any]:
        """Describe the data for run.json: episode count and the sources."""
        return {'episodes': self.episodes.n_episodes,
                'sources': [{k: source[k] for k in ('path', 'bytes', 'sha256', 'episodes')
                             if k in source} for source in self.sources]}


# ------------------------------------------------------------------------ reproducibility

def fix_cpu_thread_count() -> None:
    """Keep MKL from choosing its thread count per call (``MKL_DYNAMIC``), for repeatability.

    With dynamic threading on (MKL's default) a busy machine makes MKL split a matmul over
    fewer threads, which changes the summation order, so two runs with the same seed drift
    apart in the last bits (observed on the 2-core machine while others were busy). The
    environment variable only works before MKL starts, so it is also switched off through
    MKL's C API in the MKL that torch links.
    """
    os.environ.setdefault('MKL_DYNAMIC', 'FALSE')  # for child processes
    try:
        import ctypes

        library = pathlib.Path(torch.__file__).parent / 'lib' / 'libtorch_cpu.so'
        if torch.backends.mkl.is_available() and library.exists():
            ctypes.CDLL(str(library)).MKL_Set_Dynamic(ctypes.c_int(0))
    except (OSError, AttributeError):
        pass  # another build of torch: nothing to switch off, or nothing we can reach


# ------------------------------------------------------------------------ distributed setup

@dataclasses.dataclass
class Workers:
    """This process's place among the training workers."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device('cpu'))

    @property
    def distributed(self) -> bool:
        """Whether there is more than one worker."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0 logs, checkpoints and exports."""
        return self.rank == 0

    def all_reduce(self, tensor: torch.Tensor) -> None:
        """Sum ``tensor`` in place over all workers (the learner's hook; it divides itself)."""
        if not self.distributed:
            return
        import torch.distributed as dist

        if tensor.device == self.device:
            dist.all_reduce(tensor)
            return
        # nccl only reduces device tensors: round-trip through the device.
        on_device = tensor.to(self.device)
        dist.all_reduce(on_device)
        tensor.copy_(on_device.to(tensor.device))

    def sum(self, values: Sequence[float]) -> list[float]:
        """Sum a few numbers over all workers (float64)."""
        tensor = torch.tensor(list(values), dtype=torch.float64)
        self.all_reduce(tensor)
        return tensor.tolist()

    def barrier(self) -> None:
        """Wait for every worker."""
        if self.distributed:
            import torch.distributed as dist

            dist.barrier()

    def broadcast_state(self, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Rank 0's tensors, on every worker."""
        if not self.distributed:
            return state
        import torch.distributed as dist

        out = {}
        for name in sorted(state):
            tensor = state[name].to(self.device).contiguous()
            dist.broadcast(tensor, 0)
            out[name] = tensor.cpu()
        return out


def init_workers(device: str) -> Workers:
    """Join the torchrun process group if ``WORLD_SIZE`` > 1 (gloo on CPU, nccl on CUDA)."""
    world_size = int(os.environ.get('WORLD_SIZE', '1'))
    torch_device = torch.device(device)
    if world_size <= 1:
        return Workers(0, 1, torch_device)
    import torch.distributed as dist

    if torch_device.type == 'cuda':
        local_rank = int(os.environ.get('LOCAL_RANK', '0'))
        torch_device = torch.device('cuda', local_rank)
        torch.cuda.set_device(torch_device)
    if not dist.is_initialized():
        dist.init_process_group('nccl' if torch_device.type == 'cuda' else 'gloo')
    return Workers(dist.get_rank(), dist.get_world_size(), torch_device)


# ------------------------------------------------------------------------------- collection

@contextlib.contextmanager
def single_torch_thread() -> Iterator[None]:
    """Run torch on one intra-op thread inside the block (restored afterwards).

    Acting on a handful of envs gains nothing from threads, and torch's OpenMP threads spin
    against the env stepping threads for the same cores: on the 2-core machine one act()
    took 45 ms with 2 threads and 1 ms with 1.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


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


def collect_episodes(env: Any, learner: MultiAgentDDPG, seeds: Sequence[int], steps: int,
                     explore: bool, rng: np.random.Generator | None,
                     timer: SectionTimer | None = None) -> tuple[EpisodeBatch, np.ndarray]:
    """Run one episode per env from seeded resets; returns the episodes and last-step success.

    The actors see the actions executed at the previous step (zeros at t = 0). ``timer``
    receives the time spent choosing actions ('act') and stepping the envs ('env step').
    """
    with single_torch_thread():
        return _collect(env, learner, seeds, steps, explore, rng, timer or SectionTimer())


def _collect(env: Any, learner: MultiAgentDDPG, seeds: Sequence[int], steps: int,
             explore: bool, rng: np.random.Generator | None, timer: SectionTimer
             ) -> tuple[EpisodeBatch, np.ndarray]:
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
    for t in range(steps):
        observations[:, t] = obs['observation']
        achieved[:, t] = obs['achieved_goal']
        desired[:, t] = obs['desired_goal']
        tick = clock()
        action = learner.act(obs['observation'], obs['desired_goal'], previous, explore, rng)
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
    return EpisodeBatch(observations, achieved, desired, actions), success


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

    def start(self, *args: Any) -> None:
        """Start ``collect_episodes(*args)`` (no timer argument) in the background."""
        if self._pending is not None:
            raise RuntimeError('BackgroundCollector.start: the previous collection is pending')
        self._pending = self._pool.submit(collect_episodes, *args, self.timer)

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


# ------------------------------------------------------------------------------- the run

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

    @property
    def env_steps_per_s(self) -> float:
        """Env steps per second of collection (this worker)."""
        return self.steps_collected / self.collect_time_s if self.collect_time_s else math.nan

    @property
    def updates_per_s(self) -> float:
        """Updates per second of update time."""
        return self.updates_done / self.update_time_s if self.update_time_s else math.nan


@dataclasses.dataclass
class _Progress:
    """Counters that a checkpoint carries over."""

    epoch: int = 0                 # epochs completed
    episodes: int = 0              # episodes collected, all workers
    env_steps: int = 0             # env steps, all workers
    wall_time_s: float = 0.0       # training time before this process started
    validation_success: float | None = None
    episodes_stored: int = 0       # episodes this worker ever stored
    chunk_start: int = 0           # first episode this worker stored after the last checkpoint


def _rng(seed: int, rank: int, purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence((seed, rank, purpose)))


EXPLORE_RNG, SAMPLE_RNG = 11, 12


def _run_manifest(config: TrainConfig, preset: str | None, workers: Workers,
                  recorded: RecordedEpisodes | None, collect: bool,
                  layout: ObservationLayout) -> dict[str, Any]:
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


def _check_resumable(saved: Mapping[str, Any], config: TrainConfig, workers: Workers,
                     run_dir: pathlib.Path, now_manifest: Mapping[str, Any]) -> None:
    if saved.get('collect', True) != now_manifest['collect']:
        raise CheckpointError(f'{run_dir}: the run was started with collect='
                              f'{saved.get("collect", True)}; resume it the same way')
    _check_same_sources(saved.get('recorded'), now_manifest['recorded'], run_dir)
    if saved.get('world_size') != workers.world_size:
        raise CheckpointError(f'{run_dir}: the run had {saved.get("world_size")} workers, '
                              f'this one has {workers.world_size}; resume with the same number')
    now = json.loads(json.dumps(dataclasses.asdict(config)))
    for key, value in saved.get('config', {}).items():
        if key not in RESUMABLE_CHANGES and now.get(key) != value:
            raise CheckpointError(f'{run_dir}: cannot resume with {key}={now.get(key)!r}, the '
                                  f'run was started with {key}={value!r}')


def _check_same_sources(saved: Mapping[str, Any] | None, now: Mapping[str, Any] | None,
                        run_dir: pathlib.Path) -> None:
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
        f'{run_dir}: the recorded episodes differ from the ones the run started with '
        f'(changed or missing: {changed or "none"}; new: {added or "none"}); resume with the '
        'same bags, unchanged')


def _chunk_path(run_dir: pathlib.Path, rank: int, epoch: int) -> pathlib.Path:
    return run_dir / REPLAY_DIR / f'rank{rank}' / f'{epoch:06d}.safetensors'


def _rng_states(explore_rng: np.random.Generator, sample_rng: np.random.Generator,
                learner: MultiAgentDDPG) -> dict[str, Any]:
    return {'explore': generator_state(explore_rng), 'sample': generator_state(sample_rng),
            'normalizer': generator_state(learner.normalizer_rng)}


def _save_checkpoint(run_dir: pathlib.Path, workers: Workers, learner: MultiAgentDDPG,
                     buffer: EpisodeReplayBuffer, progress: _Progress,
                     explore_rng: np.random.Generator, sample_rng: np.random.Generator,
                     wall_time_s: float) -> None:
    """Write this worker's replay chunk, then (rank 0, after all chunks) the main checkpoint."""
    # 1. The episodes stored since the last checkpoint, and this worker's RNGs.
    first, stored = progress.chunk_start, buffer.episodes_stored
    episodes = _newest_episodes(buffer, first, stored)
    rng_tensors, rng_skeleton = flatten_state({'torch': torch.get_rng_state()}, 'rng')
    save_tensors(_chunk_path(run_dir, workers.rank, progress.epoch),
                 {**{f'episodes.{k}': v for k, v in episodes.items()}, **rng_tensors},
                 {'epoch': progress.epoch, 'first_episode': first, 'end_episode': stored,
                  'rng': _rng_states(explore_rng, sample_rng, learner),
                  'torch_rng': rng_skeleton})
    workers.barrier()
    # 2. The learner and the counters: written last, so it only ever names complete chunks.
    if workers.is_main:
        metadata = {
            'format': CHECKPOINT_FORMAT, 'epoch': progress.epoch,
            'episodes': progress.episodes, 'env_steps': progress.env_steps,
            'wall_time_s': wall_time_s, 'validation_success': progress.validation_success,
            'episodes_stored': stored, 'world_size': workers.world_size,
        }
        save_tensors(run_dir / CHECKPOINT_FILE,
                     {f'learner.{k}': v for k, v in learner.state_dict().items()}, metadata)
    workers.barrier()
    progress.chunk_start = stored
    # 3. Chunks wholly overwritten in the ring are never needed again (the current one holds
    # the RNG states, so it stays).
    oldest_kept = stored - buffer.capacity
    if oldest_kept > 0:
        for path in _chunks(run_dir, workers.rank):
            meta = load_metadata(path)
            if meta['end_episode'] <= oldest_kept and meta['epoch'] < progress.epoch:
                path.unlink()


def _chunks(run_dir: pathlib.Path, rank: int) -> list[pathlib.Path]:
    """List this worker's replay chunk files in epoch order (temporary files left out)."""
    folder = run_dir / REPLAY_DIR / f'rank{rank}'
    return sorted(p for p in folder.glob('*.safetensors') if not p.name.startswith('.'))


def _newest_episodes(buffer: EpisodeReplayBuffer, first: int, end: int
                     ) -> dict[str, np.ndarray]:
    """Episodes ``[first, end)`` (numbered in storing order) still in the ring, in order."""
    first = max(first, end - buffer.capacity)
    slots = np.arange(first, end) % buffer.capacity
    return {'obs': buffer.obs[slots], 'achieved_goal': buffer.achieved_goal[slots],
            'desired_goal': buffer.desired_goal[slots], 'actions': buffer.actions[slots],
            'numbers': np.arange(first, end, dtype=np.int64)}


def _restore_checkpoint(run_dir: pathlib.Path, workers: Workers, learner: MultiAgentDDPG,
                        buffer: EpisodeReplayBuffer, explore_rng: np.random.Generator,
                        sample_rng: np.random.Generator,
                        recorded: EpisodeBatch | None) -> _Progress:
    """Load the main checkpoint, rebuild this worker's ring from its chunks, restore RNGs.

    ``recorded`` (this worker's recorded episodes) were stored first, as episodes
    ``0..len-1``; they are stored again here instead of being read from chunks.
    """
    tensors, meta = load_tensors(run_dir / CHECKPOINT_FILE)
    if not isinstance(meta, dict) or meta.get('format') != CHECKPOINT_FORMAT:
        raise CheckpointError(f'{run_dir / CHECKPOINT_FILE}: not a {CHECKPOINT_FORMAT} file')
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
    for path in _chunks(run_dir, workers.rank):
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
        for name in ('obs', 'achieved_goal', 'desired_goal', 'actions'):
            getattr(buffer, name)[slots] = chunk_tensors[f'episodes.{name}'].numpy()[keep]
        covered = int(numbers[keep][-1]) + 1
    if covered != stored or last_meta is None:
        raise CheckpointError(f'{run_dir}: replay chunks of rank {workers.rank} cover episodes '
                              f'up to {covered}, the checkpoint needs {stored} '
                              f'(chunk of epoch {epoch} {"found" if last_meta else "missing"})')
    buffer.n_episodes = min(stored, buffer.capacity)
    buffer.next_slot = stored % buffer.capacity
    buffer.episodes_stored = stored
    set_generator_state(explore_rng, last_meta['rng']['explore'])
    set_generator_state(sample_rng, last_meta['rng']['sample'])
    set_generator_state(learner.normalizer_rng, last_meta['rng']['normalizer'])
    torch.set_rng_state(unflatten_state(last_meta['torch_rng'], last_tensors)['torch'])
    return _Progress(epoch=epoch, episodes=int(meta['episodes']),
                     env_steps=int(meta['env_steps']), wall_time_s=float(meta['wall_time_s']),
                     validation_success=meta.get('validation_success'),
                     episodes_stored=stored, chunk_start=stored)


# ------------------------------------------------------------------------------ warm start

@dataclasses.dataclass
class InitSource:
    """A run's checkpoint that a new run starts from, read once (safetensors, never pickle).

    Attributes:
        checkpoint: the ``checkpoint.safetensors`` file.
        sha256, bytes: of the file's bytes as read (the tensors come from these bytes).
        metadata: the checkpoint's JSON metadata (epoch, episodes, env steps, ...).
        run: the source's run.json (task, algorithm, config, its own ``init``).
        tensors: the learner's state (:meth:`MultiAgentDDPG.state_dict` names).
    """

    checkpoint: pathlib.Path
    sha256: str
    bytes: int
    metadata: dict[str, Any]
    run: dict[str, Any]
    tensors: dict[str, torch.Tensor] = dataclasses.field(repr=False)

    @property
    def epoch(self) -> int:
        """Epochs the source had completed at this checkpoint."""
        return int(self.metadata['epoch'])

    @property
    def updates(self) -> int:
        """Updates the source's learner had made at this checkpoint."""
        return int(self.tensors['meta.n_updates'][0])

    def manifest(self) -> dict[str, Any]:
        """Describe the source: the ``init`` entry of run.json and the exported manifest."""
        about = {
            'path': str(self.checkpoint.resolve()), 'bytes': self.bytes, 'sha256': self.sha256,
            'epoch': self.epoch, 'updates': self.updates,
            'episodes': self.metadata.get('episodes'), 'env_steps': self.metadata.get('env_steps'),
            'validation_success': self.metadata.get('validation_success'),
            'task': self.run.get('task'), 'algo': self.run.get('algo'),
            'replay': self.run.get('replay'), 'seed': self.run.get('seed'),
            'collect': self.run.get('collect', True),
            'recorded_episodes': (self.run.get('recorded') or {}).get('episodes'),
            # The source's own start: a chain of warm starts keeps its whole lineage.
            'init': self.run.get('init'),
        }
        snapshot = self.checkpoint.parent / SNAPSHOT_FILE
        if snapshot.is_file():
            about['copied_from'] = json.loads(snapshot.read_text()).get('source')
        return about

    def normalized_sources(self) -> set[str]:
        """SHA-256 of every recorded file whose episodes are already in the normalizers."""
        if 'normalized_sources' in self.run:
            return set(self.run['normalized_sources'])
        sources = (self.run.get('recorded') or {}).get('sources', [])
        return {source['sha256'] for source in sources}


SNAPSHOT_FILE = 'snapshot.json'
"""Beside a copied checkpoint (``magcla loop --init-run``): where and when it was copied from."""


def init_checkpoint_path(path: str | os.PathLike[str]) -> pathlib.Path:
    """Return the checkpoint file of ``path``: a run folder or the file itself."""
    path = pathlib.Path(path)
    return path / CHECKPOINT_FILE if path.is_dir() else path


def read_init_source(path: str | os.PathLike[str]) -> InitSource:
    """Read a run's checkpoint (``path``: the run folder or the file) and its run.json.

    The bytes are read once, so the SHA-256 describes exactly the tensors loaded, even while
    the source run goes on writing checkpoints (each written atomically). Nothing is
    unpickled: a pickle (``torch.save``) file is refused as not being safetensors.
    """
    checkpoint = init_checkpoint_path(path)
    try:
        data = checkpoint.read_bytes()
    except OSError as error:
        raise CheckpointError(f'cannot read the init checkpoint {checkpoint}: {error}') from error
    tensors, metadata = decode_tensors(data, checkpoint)
    if not isinstance(metadata, dict) or metadata.get('format') != CHECKPOINT_FORMAT:
        raise CheckpointError(f'{checkpoint}: not a {CHECKPOINT_FORMAT} file (give a run '
                              f'folder or its {CHECKPOINT_FILE}, as the trainer writes it)')
    run_file = checkpoint.parent / RUN_FILE
    try:
        run = json.loads(run_file.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise CheckpointError(f'{checkpoint}: a warm start needs the run.json beside it (task, '
                              f'algorithm, config): {error}') from error
    learner_tensors = {k[len('learner.'):]: v for k, v in tensors.items()
                       if k.startswith('learner.')}
    if 'meta.dims' not in learner_tensors or 'meta.n_updates' not in learner_tensors:
        raise CheckpointError(f'{checkpoint}: holds no learner state')
    return InitSource(checkpoint, hashlib.sha256(data).hexdigest(), len(data), metadata, run,
                      learner_tensors)


def check_init_source(init: InitSource, config: TrainConfig,
                      layout: ObservationLayout | None = None) -> None:
    """Refuse a source whose task, algorithm, layout, widths or normalizing differ from ours.

    ``layout`` is compared with the source's run.json ``layout`` where it has one (runs
    started before it was written have none; their tensor shapes are still checked when the
    learner is loaded).
    """
    source_config = init.run.get('config') or {}
    ours = json.loads(json.dumps(dataclasses.asdict(config)))
    for key in INIT_STRUCTURE:
        theirs = source_config.get(key, init.run.get(key))
        if theirs != ours[key]:
            raise CheckpointError(
                f'{init.checkpoint}: cannot start this run from it: the source has '
                f'{key}={theirs!r}, this run {key}={ours[key]!r} (a warm start needs the same '
                f'{", ".join(INIT_STRUCTURE)})')
    if layout is not None and 'layout' in init.run:
        if init.run['layout'] != json.loads(json.dumps(layout.manifest())):
            raise CheckpointError(
                f'{init.checkpoint}: cannot start this run from it: its observation layout '
                '(agents, actuators, observed neighbour actions) differs from this run\'s '
                '(config/hand.yaml changed?)')


def warm_start(learner: MultiAgentDDPG, init: InitSource, config: TrainConfig) -> None:
    """Load ``init``'s learner state into ``learner`` (checked); the update count starts at 0.

    Networks, targets, Adam moments and steps and the normalizers' running sums become the
    source's, bit for bit. ``n_updates`` is reset: it counts this run's updates (the source's
    are in ``init``); Adam's own step counts go on, so its bias correction continues as in an
    uninterrupted run.
    """
    check_init_source(init, config, learner.layout)
    try:
        learner.load_state_dict(init.tensors)
    except (KeyError, ValueError) as error:
        raise CheckpointError(f'{init.checkpoint}: cannot start this run from it: '
                              f'{error}') from error
    learner.n_updates = 0


def learner_from_checkpoint(path: str | os.PathLike[str] | InitSource,
                            device: str = 'cpu') -> MultiAgentDDPG:
    """Rebuild a run's learner from its checkpoint, with the run's config (``n_updates`` kept).

    For exporting a checkpoint's policy without training (``magcla loop --init-run``).
    """
    init = path if isinstance(path, InitSource) else read_init_source(path)
    config = from_mapping(TrainConfig, {**(init.run.get('config') or {}), 'device': device},
                          f'{init.checkpoint.parent / RUN_FILE}:config')
    env = evaluate.make_batched_env(config.task, 1, 1)
    try:
        layout = ObservationLayout(env.partition, config.algo, env.obs_dim, env.goal_dim)
    finally:
        env.close()
    learner = MultiAgentDDPG(layout, config, device=device,
                             horizon=evaluate.episode_steps(config.task))
    updates = init.updates
    warm_start(learner, init, config)
    learner.n_updates = updates
    return learner


def export_checkpoint_policy(path: str | os.PathLike[str] | InitSource,
                             export_dir: str | os.PathLike[str]) -> pathlib.Path:
    """Export the policy of a run's checkpoint as the trainer would have exported it there."""
    from magcla_ros.core.policy import export_policy

    init = path if isinstance(path, InitSource) else read_init_source(path)
    learner = learner_from_checkpoint(init)
    config = learner.config
    meta = init.metadata
    return export_policy(learner, export_dir, {
        'task': config.task, 'replay': config.replay, 'seed': config.seed,
        'preset': init.run.get('preset'),
        'validation_success': meta.get('validation_success'),
        'run_dir': str(init.checkpoint.parent),
        'training': {
            'epochs': init.epoch, 'cycles_per_epoch': config.cycles_per_epoch,
            'batches_per_cycle': config.batches_per_cycle,
            'episodes': meta.get('episodes'), 'env_steps': meta.get('env_steps'),
            'updates': init.updates, 'wall_time_s': meta.get('wall_time_s'),
            'collect': init.run.get('collect', True),
            'recorded': init.run.get('recorded'),
            'init': init.run.get('init'),
            'exported_from_checkpoint': {k: v for k, v in init.manifest().items()
                                         if k in ('path', 'bytes', 'sha256', 'epoch')},
        },
    })


def _new_recorded_mask(recorded: RecordedEpisodes, seen: set[str]) -> np.ndarray:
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


def _select(episodes: EpisodeBatch, keep: np.ndarray) -> EpisodeBatch:
    return EpisodeBatch(episodes.obs[keep], episodes.achieved_goal[keep],
                        episodes.desired_goal[keep], episodes.actions[keep])


def _normalize_recorded(learner: MultiAgentDDPG, recorded: RecordedEpisodes,
                        seen: set[str], workers: Workers) -> int:
    """Update the normalizers from the recorded episodes they have not seen; return how many.

    The normalizers go on learning from new data after a warm start, as in online training,
    where every episode enters their running sums once, when it is collected: episodes of a
    file the source already normalized (its run.json ``normalized_sources``, else its recorded
    sources) are left out, so a chain of warm starts on a growing set of bags (``magcla
    loop``) counts each bag once instead of once per round. The replay buffer still holds every
    recorded episode.
    """
    mask = _new_recorded_mask(recorded, seen)
    if not mask.any():
        return 0
    mine = _select(recorded.for_worker(workers.rank, workers.world_size),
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


def _check_same_init(saved: Mapping[str, Any] | None, init_path: pathlib.Path | None,
                     run_dir: pathlib.Path) -> None:
    """On resume, refuse an ``init_from`` other than the one the run was started from."""
    if init_path is None:
        return
    if saved is None:
        raise CheckpointError(f'{run_dir}: the run was started from scratch, not from '
                              f'{init_path}; resume it without an init source')
    if pathlib.Path(saved['path']) != init_path.resolve():
        raise CheckpointError(f'{run_dir}: the run was started from {saved["path"]}, not from '
                              f'{init_path}; resume it with the same (or no) init source')


def _truncate_progress_csv(path: pathlib.Path, epoch: int) -> None:
    """Keep the header and the rows of epochs <= ``epoch`` (later ones were never saved)."""
    if not path.exists():
        return
    with open(path, newline='') as stream:
        rows = [row for row in csv.DictReader(stream) if int(row['epoch']) <= epoch]
    atomic_write_text(path, _csv_text(rows, header=True))


def _csv_text(rows: Sequence[Mapping[str, Any]], header: bool) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS, lineterminator='\n')
    if header:
        writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k, '') for k in CSV_FIELDS})
    return buffer.getvalue()


def _append_csv_row(path: pathlib.Path, row: Mapping[str, Any]) -> None:
    new = not path.exists()
    with open(path, 'a', newline='') as stream:
        stream.write(_csv_text([row], header=new))
        stream.flush()
        os.fsync(stream.fileno())


def _format(value: float | None, digits: int = 6) -> str:
    return '' if value is None or (isinstance(value, float) and math.isnan(value)) \
        else f'{value:.{digits}g}'


def train(config: TrainConfig, run_dir: str | os.PathLike[str], resume: bool = False,
          export_dir: str | os.PathLike[str] | None = None, preset: str | None = None,
          progress_bar: bool = True, stop_after_epoch: int | None = None,
          env_threads: int | None = None, recorded: RecordedEpisodes | None = None,
          collect: bool = True, init_from: str | os.PathLike[str] | None = None
          ) -> TrainResult:
    """Train ``config`` into ``run_dir``; see the module docstring for the files and resume.

    ``stop_after_epoch`` ends the run after that epoch's checkpoint as if the process were
    killed there (no export): the resume tests use it; 0 returns right after the setup, as a
    run killed before its first checkpoint (``TrainResult.learner`` is the learner it starts
    with). ``env_threads`` sets the hand envs' stepping threads (default: all CPUs).
    ``recorded`` fills the replay buffer before the first cycle; ``collect=False`` trains on
    them alone (no env episodes, only updates and validation). ``init_from`` (a run folder or
    its checkpoint file) warm-starts a new run from that learner (module docstring); on resume
    it may be left out.
    """
    run_dir = pathlib.Path(run_dir)
    workers = init_workers(config.device)
    fix_cpu_thread_count()
    configure_torch(config)
    task = config.task
    horizon = evaluate.episode_steps(task)

    if recorded is not None and recorded.episodes.n_episodes < workers.world_size:
        raise ConfigError(f'{recorded.episodes.n_episodes} recorded episodes for '
                          f'{workers.world_size} workers: every worker needs at least one')
    if not collect and recorded is None:
        raise ConfigError('training without collecting needs recorded episodes (bags)')
    my_recorded = recorded.for_worker(workers.rank, workers.world_size) if recorded else None

    # Envs, layout, learner, buffer, sampler (offline, the env only gives the dimensions).
    n_episodes = config.total_episodes_per_cycle if collect else 0
    overlap = collect and config.overlap_collection
    # Overlapped, the envs step on the collector's thread only: the learner keeps the other core.
    env = evaluate.make_batched_env(task, max(1, n_episodes),
                                    1 if overlap and env_threads is None else env_threads)
    layout = ObservationLayout(env.partition, config.algo, env.obs_dim, env.goal_dim)
    torch.manual_seed(config.seed)
    learner = MultiAgentDDPG(layout, config, device=workers.device, horizon=horizon)
    buffer = EpisodeReplayBuffer(config.total_buffer_transitions, horizon, env.obs_dim,
                                 env.goal_dim, env.action_dim)
    sampler = HindsightSampler(evaluate.reward_function(task), config.replay_k,
                               synchronized=config.replay == 'sher', n_agents=layout.n_agents)
    explore_rng = _rng(config.seed, workers.rank, EXPLORE_RNG)
    sample_rng = _rng(config.seed, workers.rank, SAMPLE_RNG)
    all_validation = evaluate.validation_seeds(config.validation_trials) \
        if config.validation_trials else []
    my_validation = all_validation[workers.rank::workers.world_size]
    validation_env = None

    # The run folder: fresh, or resumed from its last checkpoint.
    run_manifest = _run_manifest(config, preset, workers, recorded, collect, layout)
    checkpoint_exists = (run_dir / CHECKPOINT_FILE).exists()
    init_path = init_checkpoint_path(init_from) if init_from is not None else None
    if resume and checkpoint_exists:
        saved = json.loads((run_dir / RUN_FILE).read_text())
        _check_resumable(saved, config, workers, run_dir, run_manifest)
        # The run's own checkpoint holds the learner: the init source is not read again.
        _check_same_init(saved.get('init'), init_path, run_dir)
        run_manifest['init'] = saved.get('init')
        state = _restore_checkpoint(run_dir, workers, learner, buffer, explore_rng, sample_rng,
                                    my_recorded)
    else:
        if checkpoint_exists and not resume:
            raise CheckpointError(f'{run_dir} already holds a run; pass --resume to continue '
                                  'it or choose a new --run-dir')
        state = _Progress()
        if resume and init_path is None and (run_dir / RUN_FILE).exists():
            # Killed before its first checkpoint: start over from the same source.
            saved_init = json.loads((run_dir / RUN_FILE).read_text()).get('init')
            init_path = pathlib.Path(saved_init['path']) if saved_init else None
        seen_by_normalizers: set[str] = set()
        if init_path is not None:
            init = read_init_source(init_path)
            warm_start(learner, init, config)
            run_manifest['init'] = init.manifest()
            seen_by_normalizers = init.normalized_sources()
        own_sources = {s['sha256'] for s in recorded.sources} if recorded is not None else set()
        if own_sources or seen_by_normalizers:
            # For a later warm start from this run: files the normalizers hold (see
            # _normalize_recorded).
            run_manifest['normalized_sources'] = sorted(seen_by_normalizers | own_sources)
        if workers.distributed:
            # Every worker starts from rank 0's parameters (equal by seeding; made sure here).
            learner.load_state_dict(workers.broadcast_state(learner.state_dict()))
        if workers.is_main:
            run_dir.mkdir(parents=True, exist_ok=True)
            if (run_dir / RUN_FILE).exists():
                # A run killed before its first checkpoint: start it over, from nothing.
                (run_dir / PROGRESS_FILE).unlink(missing_ok=True)
                shutil.rmtree(run_dir / REPLAY_DIR, ignore_errors=True)
                shutil.rmtree(run_dir / TENSORBOARD_DIR, ignore_errors=True)
            atomic_write_json(run_dir / RUN_FILE, run_manifest)
        workers.barrier()
        if my_recorded is not None:
            # Recorded episodes are episodes 0..n-1 of the ring; the chunks start after them.
            buffer.store(my_recorded)
            # The normalizers keep learning from new data, also after a warm start (as online
            # training does); episodes they already saw through the source are not added twice.
            _normalize_recorded(learner, recorded, seen_by_normalizers, workers)
            state.chunk_start = buffer.episodes_stored

    writer = None
    bar = None
    if workers.is_main:
        from torch.utils.tensorboard import SummaryWriter

        _truncate_progress_csv(run_dir / PROGRESS_FILE, state.epoch)
        # purge_step drops events a killed run wrote after its last checkpoint.
        writer = SummaryWriter(str(run_dir / TENSORBOARD_DIR),
                               purge_step=state.epoch + 1 if state.epoch else None)
        if progress_bar:
            from tqdm import tqdm

            bar = tqdm(total=config.epochs * config.cycles_per_epoch,
                       initial=state.epoch * config.cycles_per_epoch, unit='cycle',
                       desc=f'{task} {config.algo}+{config.replay} s{config.seed}'
                       + ('' if recorded is None else
                          f' +{recorded.episodes.n_episodes} recorded'
                          + ('' if collect else ' offline')),
                       dynamic_ncols=True, file=sys.stderr)

    started = time.perf_counter()
    timer = SectionTimer()
    collector = BackgroundCollector() if overlap else None
    collect_time = update_time = 0.0
    steps_collected = 0
    updates_at_start = learner.n_updates
    last_epoch = config.epochs if stop_after_epoch is None else min(config.epochs,
                                                                    stop_after_epoch)
    try:
        for epoch in range(state.epoch, last_epoch):
            epoch_successes, losses = [], {}
            for cycle in range(config.cycles_per_epoch):
                tick = time.perf_counter()
                if collect:
                    # Collect: fresh seeded resets, so no env state outlives a cycle. An epoch's
                    # first cycle collects in line, so no collection spans a checkpoint.
                    if collector is not None and collector.pending:
                        with timer('wait for the collector'):
                            episodes, success = collector.result()
                    else:
                        seeds = evaluate.training_seeds(config.seed, workers.rank, epoch, cycle,
                                                        n_episodes)
                        episodes, success = collect_episodes(env, learner, seeds, horizon, True,
                                                             explore_rng, timer)
                        collect_time += time.perf_counter() - tick
                    steps_collected += n_episodes * horizon
                    # Store and normalize.
                    tick = time.perf_counter()
                    with timer('store + normalizers'):
                        buffer.store(episodes)
                        learner.update_normalizers(episodes, workers.all_reduce)
                    epoch_successes.extend(success.tolist())
                    if collector is not None and cycle + 1 < config.cycles_per_epoch:
                        seeds = evaluate.training_seeds(config.seed, workers.rank, epoch,
                                                        cycle + 1, n_episodes)
                        collector.start(env, learner.acting_snapshot(), seeds, horizon, True,
                                        explore_rng)
                # Sample and update; the targets move once per cycle.
                for _ in range(config.batches_per_cycle):
                    with timer('sample'):
                        batch = sampler.sample(buffer, config.total_batch_size, sample_rng)
                    with timer('update'):
                        stats = learner.update(batch, workers.all_reduce)
                    for key, value in stats.items():
                        losses.setdefault(key, []).append(value)
                with timer('update targets'):
                    learner.update_targets()
                update_time += time.perf_counter() - tick
                state.episodes += n_episodes * workers.world_size
                state.env_steps += n_episodes * horizon * workers.world_size
                if bar is not None:
                    bar.update(1)
            state.epoch = epoch + 1

            # Validate: deterministic actions on the fixed validation trials.
            validation = None
            tick = time.perf_counter()
            if all_validation and (state.epoch % config.validate_every == 0
                                   or state.epoch == config.epochs):
                if validation_env is None and my_validation:
                    validation_env = evaluate.make_batched_env(task, len(my_validation),
                                                               env_threads)
                successes = 0.0
                if my_validation:
                    _, final = collect_episodes(validation_env, learner, my_validation,
                                                horizon, False, None)
                    successes = float(final.sum())
                total, count = workers.sum([successes, len(my_validation)])
                validation = total / count
                state.validation_success = validation
            timer.add('validation', time.perf_counter() - tick)
            tick = time.perf_counter()
            train_total, train_count = workers.sum([sum(epoch_successes), len(epoch_successes)])
            # Offline there are no training episodes, so no training success.
            train_success = train_total / train_count if train_count else math.nan
            wall_time = state.wall_time_s + time.perf_counter() - started

            # Log (rank 0).
            if workers.is_main:
                mean_losses = {k: float(np.mean(v)) for k, v in losses.items()}
                row = {
                    'epoch': state.epoch, 'episodes': state.episodes,
                    'env_steps': state.env_steps, 'updates': learner.n_updates,
                    'wall_time_s': f'{wall_time:.3f}', 'train_success': _format(train_success),
                    'validation_success': _format(validation),
                    'critic_loss': _format(mean_losses.get('losses/critic'), 10),
                    'actor_loss': _format(mean_losses.get('losses/actor'), 10),
                    'q_mean': _format(mean_losses.get('values/q_mean'), 10),
                }
                _append_csv_row(run_dir / PROGRESS_FILE, row)
                step = state.epoch
                if not math.isnan(train_success):
                    writer.add_scalar('charts/train_success', train_success, step)
                if recorded is not None:
                    writer.add_scalar('charts/recorded_episodes', recorded.episodes.n_episodes,
                                      step)
                writer.add_scalar('charts/env_steps', state.env_steps, step)
                writer.add_scalar('charts/updates', learner.n_updates, step)
                writer.add_scalar('charts/wall_time_s', wall_time, step)
                writer.add_scalar('charts/peak_rss_mb', peak_rss_mb(), step)
                if collect_time:
                    writer.add_scalar('charts/env_steps_per_s',
                                      state.env_steps / max(wall_time, 1e-9), step)
                if update_time:
                    writer.add_scalar('charts/updates_per_s',
                                      learner.n_updates / max(wall_time, 1e-9), step)
                for key, value in mean_losses.items():
                    tag = key if key.startswith('losses/') else 'charts/' + key.split('/')[-1]
                    writer.add_scalar(tag, value, step)
                if validation is not None:
                    writer.add_scalar('eval/validation_success', validation, step)
                writer.flush()
                if bar is not None:
                    bar.set_postfix(epoch=state.epoch, steps=state.env_steps,
                                    upd_s=f'{learner.n_updates / max(wall_time, 1e-9):.1f}',
                                    train='-' if math.isnan(train_success)
                                    else f'{train_success:.2f}',
                                    val='-' if state.validation_success is None
                                    else f'{state.validation_success:.2f}')

            timer.add('log', time.perf_counter() - tick)

            # Checkpoint.
            if state.epoch % config.checkpoint_every == 0 or state.epoch == last_epoch:
                with timer('checkpoint'):
                    _save_checkpoint(run_dir, workers, learner, buffer, state, explore_rng,
                                     sample_rng, wall_time)
    finally:
        if collector is not None:
            collector.close()
            timer.merge(collector.timer, 'collector: ')
            collect_time += sum(collector.timer.seconds.values())
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        env.close()
        if validation_env is not None:
            validation_env.close()

    wall_time = state.wall_time_s + time.perf_counter() - started
    exported = None
    if export_dir is not None and state.epoch == config.epochs and workers.is_main:
        from magcla_ros.core.policy import export_policy

        exported = export_policy(learner, export_dir, {
            'task': task, 'replay': config.replay, 'seed': config.seed, 'preset': preset,
            'validation_success': state.validation_success,
            'run_dir': str(run_dir),
            'training': {
                'epochs': state.epoch, 'cycles_per_epoch': config.cycles_per_epoch,
                'batches_per_cycle': config.batches_per_cycle,
                'episodes_per_cycle': n_episodes * workers.world_size,
                'episodes': state.episodes, 'env_steps': state.env_steps,
                'updates': learner.n_updates, 'wall_time_s': round(wall_time, 3),
                'workers': workers.world_size, 'emulated_workers': config.emulated_workers,
                'batch_size': config.total_batch_size,
                'collect': collect,
                'recorded': recorded.manifest() if recorded is not None else None,
                'init': run_manifest['init'],
            },
        })
    workers.barrier()
    return TrainResult(run_dir, state.epoch, state.episodes, state.env_steps,
                       learner.n_updates, wall_time, state.validation_success, exported,
                       collect_time, update_time, steps_collected,
                       learner.n_updates - updates_at_start, timer.seconds,
                       time.perf_counter() - started, learner)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m magcla_ros.core.trainer ...`` (what torchrun runs): ``magcla train ...``."""
    from magcla_ros.cli import main as cli_main

    return cli_main(['train', *(sys.argv[1:] if argv is None else argv)])


if __name__ == '__main__':
    sys.exit(main())
