"""Training hyperparameters: one typed dataclass, loaded from ``config/train.yaml``.

The defaults are the paper's, which are those of Plappert et al. 2018 and OpenAI baselines' HER
for the Shadow hand (3 x 256 ReLU, Adam 1e-3, batch 256 per worker, 1e6 transitions, polyak
0.95, gamma 1 - 1/T, 'future' relabelling with k = 4, 400 epochs x 25 cycles x 25 batches).
``config/train.yaml`` holds ``defaults:`` and named ``presets:`` (``paper``, ``paper-4w``,
``short``, ``smoke``); :func:`load_train_config` merges defaults, a preset and overrides, in
that order, and every wrong value raises :class:`ConfigError` naming its key.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Literal, Mapping

from magcla_ros.core.files.config import ConfigError, from_mapping, load_yaml
from magcla_ros.core.learning.faults import check_fault_agents_spec, FINGERS

ALGOS: tuple[str, ...] = ('magcla', 'maddpg', 'ddpg')
REPLAYS: tuple[str, ...] = ('sher', 'her')
PRECISIONS: tuple[str, ...] = ('fp32', 'bf16', 'auto')
RANDOM_SCOPES: tuple[str, ...] = ('joint', 'agent')
FAULT_LEARNERS: tuple[str, ...] = ('all', 'critics', 'actors')
LEGACY_DEFAULTS: dict[str, Any] = {'random_scope': 'agent', 'train_faults': 0.0,
                                   'train_fault_agents': FINGERS, 'init_refill_epochs': 0,
                                   'fault_input': False, 'fault_learners': 'all',
                                   'anchor_l2': 0.0}
"""Values of fields that run.json files written before the field existed were trained with."""
DEFAULT_PRESET = 'paper'
TRAIN_YAML = 'train.yaml'
MAX_SEED = 2 ** 64 - 1
"""The largest seed torch takes (``manual_seed``); numpy takes any non-negative one."""


@dataclasses.dataclass
class TrainConfig:
    """Every hyperparameter of a training run; the defaults are the paper's."""

    task: str = 'block'
    """Task name: 'block', 'egg', 'egg-xyz' (the hand) or 'toy' (the cheap test task)."""
    algo: Literal['magcla', 'maddpg', 'ddpg'] = 'magcla'
    """magcla: actors see neighbours' previous actions; maddpg: obs + goal; ddpg: one agent."""
    replay: Literal['sher', 'her'] = 'sher'
    """sher: one relabelled minibatch shared by all agents; her: one per agent."""
    seed: int = 0
    """Seed of network initialization, exploration noise and replay sampling."""

    epochs: int = 400
    """Training epochs."""
    cycles_per_epoch: int = 25
    """Collect-then-train cycles per epoch."""
    batches_per_cycle: int = 25
    """Gradient updates per cycle; target networks move once after them (eq. 6)."""
    episodes_per_cycle: int = 2
    """Episodes collected per cycle per worker (baselines' rollout_batch_size)."""
    emulated_workers: int = 1
    """N baselines MPI workers emulated in one process: N x episodes per cycle, N x batch."""
    validate_every: int = 5
    """Epochs between validations. 5: 50 trials of 100 steps cost about as much collection as
    a whole epoch (50 training episodes), so validating every epoch would double the collection
    time; every 5 epochs gives 80 points on a 400-epoch curve for 10 % more collection."""
    validation_trials: int = 50
    """Deterministic (noise-free) episodes per validation."""
    checkpoint_every: int = 1
    """Epochs between checkpoints (the trainer also writes one at the end)."""
    lifeboat_every: int = 10
    """With a lifeboat path (``magcla train --lifeboat``): epochs between lifeboats, the compact
    resumable state a run leaves in the repository (:mod:`~.training.lifeboat`); also written
    at the end and when the run is stopped."""
    lifeboat_refill_epochs: int = 10
    """Resuming from a lifeboat: epochs' worth of exploring episodes the restored policy
    collects into the empty replay buffer before updates go on (not counted as training)."""
    lifeboat_adam_warmup: int = 100
    """Resuming from a lifeboat without Adam states: updates at learning rate 0 that
    re-estimate Adam's moments before training goes on."""
    init_refill_epochs: int = 0
    """Warm start (``init_from``): epochs' worth of exploring episodes the source's policy
    collects into the empty replay buffer before the first update (not counted as training).
    0: the first updates see the first cycle's few episodes only, which overfits the critic
    and costs a trained policy part of its success; a few epochs, as a lifeboat refills."""

    batch_size: int = 256
    """Minibatch size per worker and per update."""
    buffer_transitions: int = 1_000_000
    """Replay capacity per worker, in transitions (whole episodes are stored)."""
    hidden_sizes: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of every actor and critic (ReLU)."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actors."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critics."""
    polyak: float = 0.95
    """Soft target update: target = polyak * target + (1 - polyak) * main (eq. 6)."""
    gamma: float | None = None
    """Discount; None means 1 - 1/T for the task's horizon T (0.99 on the hand)."""
    clip_return: bool = True
    """Clip critic targets to [-1/(1 - gamma), 0], the range of the sparse 0/-1 returns."""
    action_l2: float = 1.0
    """Weight of the penalty mean(actor output ** 2) on each actor's own (tanh) output."""
    replay_k: int = 4
    """'future' relabelling ratio: a goal is replaced with p = 1 - 1/(1 + k) (0.8)."""
    random_eps: float = 0.3
    """Exploration: probability of a uniform random action (per env; see ``random_scope``)."""
    random_scope: Literal['joint', 'agent'] = 'joint'
    """What one ``random_eps`` draw replaces. joint (as baselines): the whole action vector,
    every agent at once, so every algorithm explores alike (30 % fully random steps). agent:
    each agent draws on its own, so with six agents 88 % of steps (1 - 0.7 ** 6) have at least
    one random finger; runs started before this field existed were trained that way."""
    noise_eps: float = 0.2
    """Exploration: std of the Gaussian noise added to the actor output."""
    clip_obs: float = 200.0
    """Observations and goals are clipped to +-clip_obs before normalization."""
    norm_clip: float = 5.0
    """Normalized observations and goals are clipped to +-norm_clip."""
    norm_eps: float = 0.01
    """Lower bound of the normalizers' std."""
    grad_clip: float | None = None
    """If set, each agent's actor and critic gradient norm (its own slice) is clipped to it."""
    train_faults: float = 0.0
    """Fault-aware training (:mod:`magcla_ros.core.learning.faults`): the probability that an
    exploration episode has one agent disabled (held open, as the malfunction tests do) from a
    random step to its end. 0, the default, is the paper's healthy training, bit for bit."""
    train_fault_agents: str = FINGERS
    """Which agents a training fault disables: 'fingers' (every agent but the wrist), 'all',
    or a comma list such as 'thumb,index'."""
    train_fault_last_start: int | None = None
    """The latest step a training fault starts at: uniform in [0, this]. None (the default):
    anywhere in the episode; 0: from the first step, as in the paper's malfunction test."""
    fault_input: bool = False
    """Tell the actors which agents are disabled: every actor's input gets one more column per
    agent of the partition (the fingers and the wrist), 1.0 where that agent is held open by a
    fault at that step, as ``/fault`` tells the graph. Without it a fault-aware policy cannot
    tell a broken finger from a healthy one and hedges. The critics' input is unchanged (they
    see the executed actions). False, the default, is the paper's actor input."""
    fault_learners: Literal['all', 'critics', 'actors'] = 'all'
    """Which networks learn from a transition touched by a fault (an agent held open at t or
    t + 1): 'all' (the default); 'critics': the actors learn from healthy transitions only;
    'actors': the critics learn the healthy hand only (``learner.py``). Without faults in the
    batch it changes nothing."""
    anchor_l2: float = 0.0
    """Keep the healthy policy near the warm start's source: on transitions no fault touches,
    each actor's loss adds this weight times the mean squared distance of its output from the
    source actor's (normalized as ``action_l2``). Needs ``--init-from``; 0 (the default): off."""

    overlap_collection: bool = False
    """Collect the next cycle's episodes on a second thread while this cycle's updates run,
    with a frozen copy of the policy from before those updates (so one cycle older than in the
    sequential schedule of the paper). Each epoch's first cycle collects in line, so
    checkpoints and resume stay exact. Off by default: it needs the learner on one thread, and
    on the 2-core machine that was 1.3x slower than the sequential schedule on two threads
    (bench/bench_train.py: 28.7 against 21.8 s/epoch)."""

    precision: Literal['fp32', 'bf16', 'auto'] = 'auto'
    """Matmul precision: bf16 autocast (fp32 master weights) or fp32; auto: bf16 on CPUs with
    AMX and on GPUs with bf16, fp32 elsewhere."""
    device: str = 'cpu'
    """Torch device of the learner: 'cpu', 'cuda' or 'cuda:N'."""
    flush_denormals: bool = True
    """CPU updates treat subnormal floats (below 1.2e-38) as zero (x86 FTZ/DAZ), only while
    the learner updates: never while MuJoCo steps (nor, on one thread, while a policy acts;
    torch's extra intra-op threads flush throughout). Adam's moments of units
    whose gradient stays zero decay through the subnormal range for thousands of updates, and
    arithmetic on subnormals is many times slower: in block MAGCLA+SHER at epoch 176 a fifth of
    the optimizer state was subnormal and the update ran 2.1x faster with this on
    (bench/denormals.py, docs/training.md). A machine setting like ``threads``: a run may
    change it on resume."""
    threads: int | None = None
    """torch intra-op threads; None (the default) keeps torch's default, all cores. On the
    2-core machine with nothing else running, 2 threads made an epoch of the paper's schedule
    1.4x faster than 1 (bench/bench_train.py); on cores shared with other work (the ROS graph,
    a second run, tests) use 1: two OpenMP threads then stall at barriers and updates ran
    5-15x slower."""

    @property
    def total_batch_size(self) -> int:
        """Minibatch size of one update over all emulated workers."""
        return self.batch_size * self.emulated_workers

    @property
    def total_episodes_per_cycle(self) -> int:
        """Episodes collected per cycle over all emulated workers."""
        return self.episodes_per_cycle * self.emulated_workers

    @property
    def total_buffer_transitions(self) -> int:
        """Replay capacity over all emulated workers (each baselines worker has its own)."""
        return self.buffer_transitions * self.emulated_workers

    def discount(self, horizon: int) -> float:
        """Return gamma: the configured value, or 1 - 1/horizon as in baselines' HER."""
        return self.gamma if self.gamma is not None else 1.0 - 1.0 / horizon

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first invalid field."""
        choices = {'algo': ALGOS, 'replay': REPLAYS, 'precision': PRECISIONS,
                   'random_scope': RANDOM_SCOPES, 'fault_learners': FAULT_LEARNERS}
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ConfigError(f'{key}: {getattr(self, key)!r} is not one of {list(allowed)}')
        positive = ('epochs', 'cycles_per_epoch', 'batches_per_cycle', 'episodes_per_cycle',
                    'emulated_workers', 'validate_every', 'checkpoint_every', 'lifeboat_every',
                    'batch_size',
                    'buffer_transitions', 'actor_lr', 'critic_lr', 'clip_obs', 'norm_clip',
                    'norm_eps')
        for key in positive:
            if getattr(self, key) <= 0:
                raise ConfigError(f'{key}: must be positive, got {getattr(self, key)!r}')
        non_negative = ('replay_k', 'validation_trials', 'action_l2', 'anchor_l2', 'noise_eps',
                        'lifeboat_refill_epochs', 'lifeboat_adam_warmup', 'init_refill_epochs')
        for key in non_negative:
            if getattr(self, key) < 0:
                raise ConfigError(f'{key}: must not be negative, got {getattr(self, key)!r}')
        if not self.hidden_sizes or any(size <= 0 for size in self.hidden_sizes):
            raise ConfigError(f'hidden_sizes: expected positive widths, got {self.hidden_sizes}')
        if not 0.0 <= self.polyak <= 1.0:
            raise ConfigError(f'polyak: must lie in [0, 1], got {self.polyak}')
        if not 0.0 <= self.random_eps <= 1.0:
            raise ConfigError(f'random_eps: must lie in [0, 1], got {self.random_eps}')
        if not 0.0 <= self.train_faults <= 1.0:
            raise ConfigError(f'train_faults: must lie in [0, 1], got {self.train_faults}')
        try:
            check_fault_agents_spec(self.train_fault_agents)
        except ValueError as error:
            raise ConfigError(f'train_fault_agents: {error}') from None
        if self.gamma is not None and not 0.0 <= self.gamma < 1.0:
            raise ConfigError(f'gamma: must lie in [0, 1), got {self.gamma}')
        if self.train_fault_last_start is not None and self.train_fault_last_start < 0:
            raise ConfigError('train_fault_last_start: must be a step >= 0 or null, got '
                              f'{self.train_fault_last_start!r}')
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ConfigError(f'grad_clip: must be positive or null, got {self.grad_clip}')
        if self.threads is not None and self.threads <= 0:
            raise ConfigError(f'threads: must be positive or null, got {self.threads}')
        if not (self.device == 'cpu' or self.device == 'cuda' or self.device.startswith('cuda:')):
            raise ConfigError(f"device: expected 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        if not self.task:
            raise ConfigError('task: must not be empty')
        if not 0 <= self.seed <= MAX_SEED:
            # numpy's SeedSequence refuses a negative seed, torch one past 64 bits, both deep
            # in the trainer's set-up, with a traceback.
            raise ConfigError(f'seed: must lie in 0..2**64-1, got {self.seed}')


def load_train_config(preset: str | None = None, overrides: Mapping[str, Any] | None = None,
                      path: str | None = None) -> TrainConfig:
    """Load ``train.yaml``: ``defaults``, then ``presets[preset]``, then ``overrides``.

    ``preset`` None means :data:`DEFAULT_PRESET`. ``path`` replaces ``config/train.yaml``.
    Unknown presets, unknown keys and bad values raise :class:`ConfigError` naming the key.
    """
    name = path or TRAIN_YAML
    data = load_yaml(name)
    unknown = sorted(set(data) - {'defaults', 'presets'})
    if unknown:
        raise ConfigError(f'{name}: unknown top-level key(s) {unknown}; '
                          "expected 'defaults' and 'presets'")
    defaults = data.get('defaults') or {}
    presets = data.get('presets') or {}
    if not isinstance(defaults, dict):
        raise ConfigError(f'{name}: defaults: expected a mapping')
    if not isinstance(presets, dict):
        raise ConfigError(f'{name}: presets: expected a mapping of name -> settings')
    preset = preset or DEFAULT_PRESET
    if preset not in presets:
        raise ConfigError(f'{name}: presets: unknown preset {preset!r}; '
                          f'known: {", ".join(sorted(presets))}')
    chosen = presets[preset] or {}
    if not isinstance(chosen, dict):
        raise ConfigError(f'{name}: presets.{preset}: expected a mapping')
    # Each layer is checked on its own first, so that a bad key names the layer that holds it.
    from_mapping(TrainConfig, {**defaults}, f'{name}:defaults')
    from_mapping(TrainConfig, {**defaults, **chosen}, f'{name}:presets.{preset}')
    merged = {**defaults, **chosen, **dict(overrides or {})}
    return from_mapping(TrainConfig, merged, 'overrides' if overrides else f'{name}:{preset}')
