"""Warm start: a new run whose learner is another run's checkpoint, bit for bit.

A warm-started run (``init_from``: another run's folder or its ``checkpoint.safetensors``)
starts with the source's actors, critics, targets, both Adam states and the normalizers'
running sums instead of a fresh initialization. Everything else is the new run's own: epoch,
episode, step and update counters start at 0, the replay buffer starts empty (offline: only the
recorded episodes), and the seed (exploration, sampling, normalizer draws) is its config's. The
source file is read once, as safetensors bytes (never unpickled), next to its run.json; a
source of another task, algorithm, observation layout, network sizes or normalizer clipping is
refused (:data:`INIT_STRUCTURE`, :class:`CheckpointError`). run.json and the exported
manifest's ``training`` block record the source (``init``: path, size, SHA-256, its epoch and
updates, and the source's own ``init``, so a chain of warm starts keeps its lineage). A
warm-started run resumes from its own checkpoint like any other (the source is not read again;
it may have changed since); killed before its first checkpoint, it starts over from the source
named in run.json.

A run with ``fault_input`` may start from a source without it (not the other way round): the
actors' first layers, in the networks, their targets and both Adam moments, get zero rows for
the disabled-mask columns (:func:`with_mask_columns`), so at the start the policy acts exactly
as the source's whatever the mask, and learns from there how to use it. Adam's step count goes
on, so with zero moments the new weights' first steps are up to a few times ``actor_lr``
(the bias correction of a long run no longer divides them up).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
from typing import Any

import torch

from magcla_ros.core.evaluation import evaluate
from magcla_ros.core.files.checkpoint import CheckpointError, decode_tensors
from magcla_ros.core.files.config import from_mapping
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.train_config import LEGACY_DEFAULTS, TrainConfig
from magcla_ros.core.training.run_folder import (CHECKPOINT_FILE, CHECKPOINT_FORMAT,
                                                 export_manifest, RUN_FILE)

# Config fields a warm-started run must share with its source: what the networks' weights and
# the normalizers' sums mean (task, actor inputs, widths, how observations are normalized).
INIT_STRUCTURE = ('task', 'algo', 'hidden_sizes', 'clip_obs', 'norm_clip', 'norm_eps')
SNAPSHOT_FILE = 'snapshot.json'
"""Beside a copied checkpoint (``magcla loop --init-run``): where and when it was copied from."""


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
    source_sees_faults = source_fault_input(init)
    if source_sees_faults and not config.fault_input:
        raise CheckpointError(f'{init.checkpoint}: cannot start this run from it: the source '
                              'was trained with fault_input (its actors read the disabled '
                              'mask), this run without it; set fault_input=true')
    ours = json.loads(json.dumps(dataclasses.asdict(config)))
    for key in INIT_STRUCTURE:
        theirs = source_config.get(key, init.run.get(key))
        if theirs != ours[key]:
            raise CheckpointError(
                f'{init.checkpoint}: cannot start this run from it: the source has '
                f'{key}={theirs!r}, this run {key}={ours[key]!r} (a warm start needs the same '
                f'{", ".join(INIT_STRUCTURE)})')
    if layout is not None and 'layout' in init.run:
        # The source's own actor input: a mask it lacks is padded in by warm_start.
        source_layout = layout.with_fault_input(source_sees_faults)
        if init.run['layout'] != json.loads(json.dumps(source_layout.manifest())):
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
    # A source's own anchor is its source's policy, not this run's (set_anchor sets ours).
    tensors = {name: tensor for name, tensor in init.tensors.items()
               if not name.startswith('anchor_actor.')}
    if learner.layout.fault_input and not source_fault_input(init):
        tensors = with_mask_columns(tensors, learner)
    try:
        learner.load_state_dict(tensors)
    except (KeyError, ValueError) as error:
        raise CheckpointError(f'{init.checkpoint}: cannot start this run from it: '
                              f'{error}') from error
    learner.n_updates = 0


def source_fault_input(init: InitSource) -> bool:
    """Whether the source's actors read the disabled mask (runs from before: no)."""
    config = init.run.get('config') or {}
    return bool(config.get('fault_input', LEGACY_DEFAULTS['fault_input']))


def with_mask_columns(tensors: dict[str, torch.Tensor], learner: MultiAgentDDPG
                      ) -> dict[str, torch.Tensor]:
    """Return a source state without the mask columns as ``learner``'s, acting the same.

    The actor's and target actor's first-layer weights ``(n, in, out)`` get
    ``layout.n_fault_columns`` zero input rows at the end of ``in`` (where the layout puts the
    mask), and so do the actor Adam's moments of that weight; ``meta.dims`` gets the wider
    actor input. A zero row multiplies its input by nothing, so every output is the source's
    for every mask. A state of another shape is returned as it is, for
    :meth:`MultiAgentDDPG.load_state_dict` to refuse.
    """
    added = learner.layout.n_fault_columns
    first_weight = learner.actor.layer_tensors()[0][0]
    source_shape = (first_weight.shape[0], first_weight.shape[1] - added, first_weight.shape[2])
    if 'actor.0.weight' not in tensors or tuple(tensors['actor.0.weight'].shape) != source_shape:
        return tensors
    index = next((k for k, p in enumerate(learner.actor.parameters()) if p is first_weight),
                 None)     # None: a per-agent ('loop') actor, whose Adam state does not transfer
    dims = tensors['meta.dims'].clone()
    dims[1] += added
    padded = dict(tensors, **{'meta.dims': dims})
    for name, value in tensors.items():
        if ((name in ('actor.0.weight', 'target_actor.0.weight')
             or (index is not None and name.startswith(f'actor_optim.{index}.')))
                and tuple(value.shape) == source_shape):
            zeros = value.new_zeros(value.shape[0], added, value.shape[2])
            padded[name] = torch.cat([value, zeros], 1)
    return padded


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
        layout = ObservationLayout(env.partition, config.algo, env.obs_dim, env.goal_dim,
                                   fault_input=config.fault_input)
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
    """Export the policy of a run's checkpoint as the trainer would have exported it there.

    The manifest is the trainer's (:func:`~.run_folder.export_manifest`), with the
    checkpoint's epoch and counters, plus ``training.exported_from_checkpoint``: the file's
    path, size, SHA-256 and epoch. The run folder is only read, so a run that is training can
    be exported between two of its checkpoints.
    """
    from magcla_ros.core.learning.faults import fault_candidates
    from magcla_ros.core.learning.policy import export_policy

    init = path if isinstance(path, InitSource) else read_init_source(path)
    learner = learner_from_checkpoint(init)
    config = learner.config
    meta = init.metadata
    fault_agents = (fault_candidates(config.train_fault_agents, learner.layout.partition)
                    if config.train_faults > 0 else None)
    return export_policy(learner, export_dir, export_manifest(
        config, init.run, run_dir=str(init.checkpoint.parent),
        validation_success=meta.get('validation_success'), epochs=init.epoch,
        episodes=meta.get('episodes'), env_steps=meta.get('env_steps'), updates=init.updates,
        wall_time_s=meta.get('wall_time_s'),
        world_size=int(meta.get('world_size', init.run.get('world_size', 1))),
        fault_agents=fault_agents,
        exported_from_checkpoint={k: v for k, v in init.manifest().items()
                                  if k in ('path', 'bytes', 'sha256', 'epoch')}))
