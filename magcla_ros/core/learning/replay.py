"""Episode-major replay buffer and hindsight sampling (HER, and SHER for all agents at once).

The buffer stores whole episodes in arrays shaped ``(episodes, T + 1, ...)``, a ring over
episodes: only finished episodes are ever written, so sampling can never see an unfinished
episode, and an index ``(episode, t)`` never crosses an episode's end. Slots ``[0, n_episodes)``
are always valid (the ring fills from slot 0; once full, every slot holds a whole episode).

Relabelling happens at sample time, as baselines' ``make_sample_her_transitions`` and
Stable-Baselines3's ``HerReplayBuffer``: draw ``episode``, ``t`` uniform in ``[0, T)``, and with
probability ``future_p = 1 - 1/(1 + k)`` replace the goal with ``achieved_goal[future_t]``,
``future_t = t + 1 + floor(U * (T - t))`` in ``[t + 1, T]``; then recompute every reward in one
vectorized ``reward_fn(achieved_goal[t + 1], goal)`` call.

- SHER (``synchronized=True``): one sample of ``(episode, t, future_t, relabel)`` per update,
  shared by every agent: batch arrays have a leading group axis of size 1.
- HER (``synchronized=False``): each agent draws its own sample: group axis ``n_agents``,
  gathered from the shared buffer at sample time (no per-agent copies of stored data).

Previous actions (the MAGCLA actor input) are not stored: they are ``actions[t - 1]``, zeros at
``t = 0``.

Fault-aware training (:mod:`magcla_ros.core.learning.faults`) and faulted bags add a per-step,
per-agent ``disabled`` mask (the agent's actuators were held open, its actor's output not
executed). The buffer keeps one from the first episode that has one (earlier and later episodes
without a mask count as healthy), and then a sampled batch carries the mask at ``t`` and at
``t + 1``; a buffer that never saw a mask stores, saves and samples exactly what it did before
masks existed.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import numpy as np

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``compute_reward(achieved, desired)`` vectorized over leading axes (0 / -1)."""


@dataclasses.dataclass
class EpisodeBatch:
    """``n`` whole episodes of ``T`` steps, float32.

    Attributes:
        obs: (n, T + 1, obs_dim), the observation before each step and the final one.
        achieved_goal: (n, T + 1, goal_dim), the achieved goal alongside each observation.
        desired_goal: (n, T, goal_dim), the goal the actors were given at each step.
        actions: (n, T, n_actuators), the executed actions (after any fault override).
        disabled: (n, T, n_agents) bool or None, whether each agent of the env's partition was
            disabled (held open) at each step; None: no agent ever was.
    """

    obs: np.ndarray
    achieved_goal: np.ndarray
    desired_goal: np.ndarray
    actions: np.ndarray
    disabled: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.obs = np.asarray(self.obs, dtype=np.float32)
        self.achieved_goal = np.asarray(self.achieved_goal, dtype=np.float32)
        self.desired_goal = np.asarray(self.desired_goal, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        n, steps = self.actions.shape[:2]
        expected = {'obs': (n, steps + 1), 'achieved_goal': (n, steps + 1),
                    'desired_goal': (n, steps)}
        for name, leading in expected.items():
            value = getattr(self, name)
            if value.ndim != 3 or value.shape[:2] != leading:
                raise ValueError(f'EpisodeBatch.{name}: expected shape {leading} + (dim,) '
                                 f'for actions of shape {self.actions.shape}, got {value.shape}')
        if self.disabled is not None:
            self.disabled = np.asarray(self.disabled, dtype=bool)
            if self.disabled.ndim != 3 or self.disabled.shape[:2] != (n, steps):
                raise ValueError(f'EpisodeBatch.disabled: expected shape {(n, steps)} + '
                                 f'(n_agents,), got {self.disabled.shape}')

    def select(self, index: Any) -> EpisodeBatch:
        """Return the episodes ``index`` picks (a slice, a mask or indices), mask included."""
        return EpisodeBatch(self.obs[index], self.achieved_goal[index], self.desired_goal[index],
                            self.actions[index],
                            None if self.disabled is None else self.disabled[index])

    @property
    def n_episodes(self) -> int:
        """Number of episodes ``n``."""
        return self.actions.shape[0]

    @property
    def horizon(self) -> int:
        """Steps per episode ``T``."""
        return self.actions.shape[1]


class TransitionBatch(NamedTuple):
    """Relabelled transitions, shaped ``(G, B, ...)``: G = 1 under SHER, n_agents under HER.

    Under HER, group ``i`` is agent ``i``'s own minibatch.
    """

    obs: np.ndarray            # (G, B, obs_dim) observation at t
    goal: np.ndarray           # (G, B, goal_dim) relabelled goal
    actions: np.ndarray        # (G, B, n_actuators) executed at t
    prev_actions: np.ndarray   # (G, B, n_actuators) executed at t - 1, zeros at t = 0
    next_obs: np.ndarray       # (G, B, obs_dim) observation at t + 1
    rewards: np.ndarray        # (G, B) reward_fn(achieved_goal[t + 1], goal)
    episode: np.ndarray        # (G, B) int64 buffer slot
    t: np.ndarray              # (G, B) int64 step in [0, T)
    future_t: np.ndarray       # (G, B) int64 in [t + 1, T], where the goal came from if relabelled
    relabelled: np.ndarray     # (G, B) bool, goal replaced by achieved_goal[future_t]
    disabled: np.ndarray | None = None       # (G, B, n_agents) bool at t; None: no mask kept
    next_disabled: np.ndarray | None = None  # (G, B, n_agents) bool at t + 1 (at t if t = T - 1)


class HindsightIndices(NamedTuple):
    """Where each sampled transition and its goal come from, all ``shape``-shaped int64/bool."""

    episode: np.ndarray
    t: np.ndarray
    future_t: np.ndarray
    relabelled: np.ndarray


def sample_hindsight_indices(rng: np.random.Generator, n_episodes: int, horizon: int,
                             shape: tuple[int, ...], future_p: float) -> HindsightIndices:
    """Draw ``(episode, t, future_t, relabelled)`` as baselines' 'future' strategy does."""
    if n_episodes <= 0:
        raise ValueError('cannot sample from an empty replay buffer')
    episode = rng.integers(0, n_episodes, size=shape)
    t = rng.integers(0, horizon, size=shape)
    relabelled = rng.random(size=shape) < future_p
    future_t = t + 1 + np.floor(rng.random(size=shape) * (horizon - t)).astype(np.int64)
    return HindsightIndices(episode, t, np.minimum(future_t, horizon), relabelled)


def future_probability(replay_k: int) -> float:
    """Probability of relabelling a goal: 1 - 1/(1 + k) (0.8 for k = 4)."""
    return 1.0 - 1.0 / (1.0 + replay_k)


class EpisodeReplayBuffer:
    """A ring of whole episodes: ``capacity_transitions // horizon`` slots of ``T`` steps."""

    def __init__(self, capacity_transitions: int, horizon: int, obs_dim: int, goal_dim: int,
                 action_dim: int):
        self.horizon = horizon
        self.capacity = max(1, capacity_transitions // horizon)
        # np.zeros maps pages lazily: a 1e6-transition buffer only costs what has been stored.
        self.obs = np.zeros((self.capacity, horizon + 1, obs_dim), dtype=np.float32)
        self.achieved_goal = np.zeros((self.capacity, horizon + 1, goal_dim), dtype=np.float32)
        self.desired_goal = np.zeros((self.capacity, horizon, goal_dim), dtype=np.float32)
        self.actions = np.zeros((self.capacity, horizon, action_dim), dtype=np.float32)
        self.disabled: np.ndarray | None = None
        """(capacity, T, n_agents) bool once an episode with a mask was stored, else None."""
        self.n_episodes = 0
        """Whole episodes held (slots [0, n_episodes) are valid)."""
        self.next_slot = 0
        """Slot the next stored episode goes to (the oldest one once full)."""
        self.episodes_stored = 0
        """Episodes ever stored, overwritten ones included."""

    @property
    def n_transitions(self) -> int:
        """Transitions held."""
        return self.n_episodes * self.horizon

    @property
    def full(self) -> bool:
        """Whether the next store overwrites the oldest episodes."""
        return self.n_episodes == self.capacity

    def store(self, episodes: EpisodeBatch) -> None:
        """Store whole episodes, overwriting the oldest once full."""
        if episodes.horizon != self.horizon:
            raise ValueError(f'episodes have {episodes.horizon} steps, the buffer {self.horizon}')
        n = episodes.n_episodes
        keep = slice(max(0, n - self.capacity), n)  # more than capacity: only the newest fit
        slots = (self.next_slot + np.arange(n)[keep]) % self.capacity
        self.obs[slots] = episodes.obs[keep]
        self.achieved_goal[slots] = episodes.achieved_goal[keep]
        self.desired_goal[slots] = episodes.desired_goal[keep]
        self.actions[slots] = episodes.actions[keep]
        if episodes.disabled is not None:
            self.keep_disabled_mask(episodes.disabled.shape[-1])
        if self.disabled is not None:
            self.disabled[slots] = (False if episodes.disabled is None
                                    else episodes.disabled[keep])
        self.next_slot = int((self.next_slot + n) % self.capacity)
        self.n_episodes = min(self.capacity, self.n_episodes + n)
        self.episodes_stored += n

    def keep_disabled_mask(self, n_agents: int) -> None:
        """Start keeping a disabled mask (all healthy so far); its width cannot change."""
        if self.disabled is None:
            self.disabled = np.zeros((self.capacity, self.horizon, n_agents), dtype=bool)
        elif self.disabled.shape[-1] != n_agents:
            raise ValueError(f'disabled mask of {n_agents} agents, the buffer keeps '
                             f'{self.disabled.shape[-1]}')

    def state_dict(self) -> dict[str, np.ndarray]:
        """Return the stored episodes and ring position (arrays only: safetensors / npz).

        ``disabled`` is there only if the buffer keeps a mask.
        """
        n = self.n_episodes
        state = {
            'obs': self.obs[:n].copy(), 'achieved_goal': self.achieved_goal[:n].copy(),
            'desired_goal': self.desired_goal[:n].copy(), 'actions': self.actions[:n].copy(),
            'position': np.array([self.n_episodes, self.next_slot, self.episodes_stored],
                                 dtype=np.int64),
        }
        if self.disabled is not None:
            state['disabled'] = self.disabled[:n].copy()
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore what :meth:`state_dict` returned (same capacity and shapes)."""
        n, next_slot, stored = (int(v) for v in np.asarray(state['position']))
        if n > self.capacity:
            raise ValueError(f'replay state holds {n} episodes, capacity is {self.capacity}')
        self.disabled = None
        if 'disabled' in state:
            self.keep_disabled_mask(np.shape(state['disabled'])[-1])
        for name in ('obs', 'achieved_goal', 'desired_goal', 'actions', 'disabled'):
            if name == 'disabled' and self.disabled is None:
                continue
            value = np.asarray(state[name])
            if value.shape[1:] != getattr(self, name).shape[1:] or len(value) != n:
                raise ValueError(f'replay state {name}: shape {value.shape} does not fit '
                                 f'{getattr(self, name).shape}')
            getattr(self, name)[:n] = value
        self.n_episodes, self.next_slot, self.episodes_stored = n, next_slot, stored


class HindsightSampler:
    """Samples relabelled minibatches: shared by all agents (SHER) or one per agent (HER)."""

    def __init__(self, reward_fn: RewardFn, replay_k: int = 4, synchronized: bool = True,
                 n_agents: int = 6):
        self.reward_fn = reward_fn
        self.replay_k = replay_k
        self.future_p = future_probability(replay_k)
        self.synchronized = synchronized
        self.n_agents = n_agents

    @property
    def n_groups(self) -> int:
        """Leading axis of a sampled batch: 1 under SHER, n_agents under HER."""
        return 1 if self.synchronized else self.n_agents

    def sample(self, buffer: EpisodeReplayBuffer, batch_size: int,
               rng: np.random.Generator) -> TransitionBatch:
        """Draw ``n_groups`` minibatches of ``batch_size`` relabelled transitions."""
        index = sample_hindsight_indices(rng, buffer.n_episodes, buffer.horizon,
                                         (self.n_groups, batch_size), self.future_p)
        episode, t = index.episode, index.t
        goal = np.where(index.relabelled[..., None],
                        buffer.achieved_goal[episode, index.future_t],
                        buffer.desired_goal[episode, t])
        next_achieved = buffer.achieved_goal[episode, t + 1]
        goal_dim = goal.shape[-1]
        rewards = self.reward_fn(next_achieved.reshape(-1, goal_dim), goal.reshape(-1, goal_dim))
        rewards = np.asarray(rewards, dtype=np.float32).reshape(episode.shape)
        prev_actions = buffer.actions[episode, np.maximum(t - 1, 0)]
        prev_actions *= (t > 0)[..., None]
        disabled = next_disabled = None
        if buffer.disabled is not None:
            # No draw: the mask follows the sampled (episode, t), relabelled or not.
            disabled = buffer.disabled[episode, t]
            next_disabled = buffer.disabled[episode, np.minimum(t + 1, buffer.horizon - 1)]
        return TransitionBatch(
            obs=buffer.obs[episode, t], goal=goal.astype(np.float32, copy=False),
            actions=buffer.actions[episode, t], prev_actions=prev_actions,
            next_obs=buffer.obs[episode, t + 1], rewards=rewards, episode=episode, t=t,
            future_t=index.future_t, relabelled=index.relabelled, disabled=disabled,
            next_disabled=next_disabled)
