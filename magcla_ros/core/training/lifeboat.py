"""Lifeboats: a run's compact resumable state, small enough to commit, for a lost machine.

A run folder's checkpoint is exact but lives on one machine: its replay chunks (gigabytes) are
never committed, and the learner alone is 30 MB for six agents (networks, targets and Adam's two
moments, fp32). A lifeboat is one file, written from the run folder's last checkpoint, with

- the actors and critics (float16 by default: half of fp32's bytes; its relative rounding,
  2^-11, is a few percent of one Adam step of a typical weight),
- the normalizers' running sums (float64, exact) and the update counter,
- the counters and every RNG state of the checkpoint (exploration, sampling, normalizer, torch),
- the run's text files: run.json, progress.csv and sessions.csv (faults.csv is a function of
  the seed and is written again on resume),

and, with ``contents='full'``, the target networks and both Adam states as the checkpoint holds
them (for the measurement in docs/training.md that decided what the default keeps).

Resuming from a lifeboat (``TrainingRun._board`` in :mod:`~.loop`) rebuilds the run folder's
text files, restores the learner (targets start equal to the networks; Adam starts fresh) and
the RNGs, then the trainer refills the replay buffer by exploring with the restored policy and
re-estimates Adam's moments with updates at learning rate 0 before training goes on. It is
**not** a bit-exact resume: the replay buffer holds new episodes instead of the lost ones, the
targets and Adam restart, and the weights were rounded; docs/training.md measures how far such a
run ends from the uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Any, Literal, Mapping

import numpy as np
import torch

from magcla_ros.core.files.atomic_files import atomic_write_text
from magcla_ros.core.files.checkpoint import (
    CheckpointError,
    load_metadata,
    load_tensors,
    save_tensors,
    set_generator_state,
    unflatten_state,
)
from magcla_ros.core.files.run_files import CHECKPOINT_FILE, PROGRESS_FILE, RUN_FILE, SESSIONS_FILE
from magcla_ros.core.learning.learner import MultiAgentDDPG

LIFEBOAT_FORMAT = 'magcla-lifeboat/1'
LifeboatContents = Literal['weights', 'full']
LIFEBOAT_CONTENTS: tuple[str, ...] = ('weights', 'full')
ONLINE_NETWORKS = ('actor', 'critic')
"""The networks every lifeboat keeps (``learner.state_dict`` prefixes)."""
KEPT_NETWORKS = (*ONLINE_NETWORKS, 'anchor_actor')
"""... and, in the same dtype, the frozen actors of a run with ``anchor_l2``."""
EXACT_PREFIXES = ('obs_norm.', 'goal_norm.', 'meta.')
"""Learner tensors a lifeboat keeps as they are: normalizer sums (float64) and counters."""
TEXT_FILES = (RUN_FILE, PROGRESS_FILE, SESSIONS_FILE)
"""The run folder's text files a lifeboat carries."""


@dataclasses.dataclass
class Lifeboat:
    """A lifeboat read from its file: the learner's tensors, counters, RNGs and text files."""

    path: pathlib.Path
    tensors: dict[str, torch.Tensor]
    metadata: dict[str, Any]

    @property
    def epoch(self) -> int:
        """Epochs completed when the lifeboat was written."""
        return int(self.metadata['epoch'])

    @property
    def contents(self) -> str:
        """'weights' (networks only) or 'full' (with targets and Adam states)."""
        return str(self.metadata['contents'])

    @property
    def run_manifest(self) -> dict[str, Any]:
        """The run's run.json."""
        return json.loads(self.metadata['files'][RUN_FILE])

    def text(self, name: str) -> str | None:
        """One of the run's text files (:data:`TEXT_FILES`), None if the run had none."""
        return self.metadata['files'].get(name)

    def restore_learner(self, learner: MultiAgentDDPG) -> None:
        """Load the networks into ``learner``; targets copy them unless the lifeboat has its own.

        Without Adam states (``contents='weights'``) the optimizers keep the fresh state they
        were made with; :meth:`MultiAgentDDPG.refill_optimizer_moments` re-estimates them.
        """
        state = {name: tensor.to(torch.float32) if tensor.dtype == torch.float16 else tensor
                 for name, tensor in self.tensors.items() if not name.startswith('rng.')}
        for network in ONLINE_NETWORKS:
            for name in [k for k in state if k.startswith(f'{network}.')]:
                state.setdefault(f'target_{name}', state[name])
        learner.load_state_dict(state)

    def restore_rngs(self, explore_rng: np.random.Generator, sample_rng: np.random.Generator,
                     normalizer_rng: np.random.Generator) -> None:
        """Set the RNGs to their states at the lifeboat's checkpoint."""
        rng = self.metadata['rng']
        set_generator_state(explore_rng, rng['explore'])
        set_generator_state(sample_rng, rng['sample'])
        set_generator_state(normalizer_rng, rng['normalizer'])
        torch.set_rng_state(unflatten_state(self.metadata['torch_rng'], self.tensors)['torch'])

    def write_text_files(self, run_dir: pathlib.Path) -> None:
        """Write the run's text files into ``run_dir`` (progress.csv up to its epoch)."""
        for name in TEXT_FILES:
            text = self.text(name)
            if text is not None:
                atomic_write_text(run_dir / name, text)


def write_lifeboat(run_dir: str | os.PathLike[str], path: str | os.PathLike[str],
                   contents: LifeboatContents = 'weights',
                   weights_dtype: torch.dtype = torch.float16) -> pathlib.Path:
    """Write the lifeboat of ``run_dir``'s last checkpoint to ``path``, atomically.

    Reads only the checkpoint file, the replay chunk of its epoch (for the RNG states) and the
    text files, so it may run while the run trains on (every file it reads is replaced
    atomically) or after it was stopped. Single-process runs only: a torchrun run's other ranks
    keep RNG states of their own.
    """
    if contents not in LIFEBOAT_CONTENTS:
        raise ValueError(f'lifeboat contents: {contents!r} is not one of {LIFEBOAT_CONTENTS}')
    run_dir = pathlib.Path(run_dir)
    tensors, meta = load_tensors(run_dir / CHECKPOINT_FILE)
    if meta.get('world_size', 1) != 1:
        raise CheckpointError(f'{run_dir}: lifeboats are written for single-process runs, this '
                              f'one has {meta["world_size"]} workers')
    epoch = int(meta['epoch'])
    chunk = run_dir / 'replay' / 'rank0' / f'{epoch:06d}.safetensors'
    chunk_tensors, chunk_meta = load_tensors(chunk)
    kept: dict[str, torch.Tensor] = {}
    for key, tensor in tensors.items():
        name = key.removeprefix('learner.')
        if name.startswith(EXACT_PREFIXES):
            kept[name] = tensor
        elif name.split('.')[0] in KEPT_NETWORKS:
            kept[name] = tensor.to(weights_dtype)
        elif contents == 'full':
            kept[name] = tensor
    kept.update({k: v for k, v in chunk_tensors.items() if k.startswith('rng.')})
    files = {}
    for name in TEXT_FILES:
        file = run_dir / name
        if file.exists():
            files[name] = file.read_text()
    if RUN_FILE not in files:
        raise CheckpointError(f'{run_dir}: no {RUN_FILE} beside the checkpoint')
    files[PROGRESS_FILE] = _rows_up_to(files.get(PROGRESS_FILE, ''), epoch)
    metadata = {
        'format': LIFEBOAT_FORMAT, 'contents': contents,
        'weights_dtype': str(weights_dtype).removeprefix('torch.'),
        **{k: meta[k] for k in ('epoch', 'episodes', 'env_steps', 'wall_time_s',
                                'validation_success')},
        'rng': chunk_meta['rng'], 'torch_rng': chunk_meta['torch_rng'], 'files': files,
    }
    return save_tensors(path, kept, metadata)


def read_lifeboat(path: str | os.PathLike[str]) -> Lifeboat:
    """Read a lifeboat; :class:`CheckpointError` for anything that is not a whole one.

    Checked before anything is loaded into a learner: the format, the metadata every resume
    needs, the run.json text, and that every network tensor is there.
    """
    path = pathlib.Path(path)
    metadata = load_metadata(path)
    if not isinstance(metadata, dict) or metadata.get('format') != LIFEBOAT_FORMAT:
        raise CheckpointError(f'{path}: not a {LIFEBOAT_FORMAT} file')
    missing = [key for key in ('contents', 'epoch', 'episodes', 'env_steps', 'wall_time_s',
                               'rng', 'torch_rng', 'files') if key not in metadata]
    if missing or metadata['contents'] not in LIFEBOAT_CONTENTS:
        raise CheckpointError(f'{path}: lifeboat metadata incomplete (missing {missing}, '
                              f'contents {metadata.get("contents")!r})')
    if not isinstance(metadata['files'], Mapping) or RUN_FILE not in metadata['files']:
        raise CheckpointError(f'{path}: the lifeboat carries no {RUN_FILE}')
    try:
        json.loads(metadata['files'][RUN_FILE])
    except json.JSONDecodeError as error:
        raise CheckpointError(f'{path}: its {RUN_FILE} is not JSON: {error}') from error
    tensors, _ = load_tensors(path)
    networks = [k for k in tensors if k.split('.')[0] in ONLINE_NETWORKS]
    if not networks or 'meta.dims' not in tensors or 'rng.torch' not in tensors:
        raise CheckpointError(f'{path}: the lifeboat lacks its networks, dims or torch RNG')
    return Lifeboat(path, tensors, dict(metadata))


def lifeboat_epoch(path: str | os.PathLike[str]) -> int | None:
    """Return the epoch of the lifeboat at ``path`` (its header only), None if none."""
    try:
        metadata = load_metadata(path)
    except CheckpointError:
        return None
    if not isinstance(metadata, dict) or metadata.get('format') != LIFEBOAT_FORMAT:
        return None
    return int(metadata['epoch'])


def lifeboat_first_progress_row(path: str | os.PathLike[str]) -> bytes | None:
    """Return the first data row of the lifeboat's progress.csv (no header), None if none."""
    try:
        metadata = load_metadata(path)
        lines = metadata['files'][PROGRESS_FILE].encode().split(b'\n')
    except (CheckpointError, KeyError, TypeError, AttributeError):
        return None
    return lines[1] if len(lines) > 2 else None


def _rows_up_to(progress_csv: str, epoch: int) -> str:
    """progress.csv's header and rows of epochs <= ``epoch`` (later rows are not checkpointed)."""
    lines = progress_csv.splitlines(keepends=True)
    if not lines:
        return ''
    kept = [line for line in lines[1:] if line.strip() and int(line.split(',')[0]) <= epoch]
    return ''.join([lines[0], *kept])
