"""MultiAgentDDPG: MAGCLA, MADDPG and DDPG (Sec. III.B, eqs. 4-6) as one implementation.

Every agent *i* has a deterministic actor ``mu_i`` and a critic ``Q_i`` on the global
``[obs, goal, all actions]``; the :class:`~magcla_ros.core.learning.layout.ObservationLayout`
decides what the actors see (the only difference between the algorithms). All agents' actors run in
one batched pass, and all critics in another (``networks.StackedMLP``).

One update on a :class:`~magcla_ros.core.learning.replay.TransitionBatch` (group axis G = 1
under SHER, G = n_agents under HER, where agent *i* learns from group *i* only):

- critic target (eq. 5): ``y_i = clip(r + gamma * Q'_i(x', mu'_1(o'_1), ..., mu'_N(o'_N)),
  -1/(1 - gamma), 0)``; every next action comes from the target actors, and the next actor
  input uses the transition's executed actions as its 'previous actions';
- critic loss: ``mean((y_i - Q_i(x, a))**2)``;
- actor loss (eq. 4): ``-mean(Q_i(x, a_1, .., mu_i(o_i), .., a_N)) + action_l2 * mean(mu_i**2)``:
  only agent *i*'s slot is replaced by its actor's output, the others come from the
  transition, so agent *i*'s actor is moved by agent *i*'s critic alone;
- both gradients are taken at the current parameters (as baselines does), averaged over workers
  through ``all_reduce`` if given, optionally clipped per agent, then Adam steps;
- :meth:`MultiAgentDDPG.update_targets` (eq. 6) is the polyak average
  ``target = polyak * target + (1 - polyak) * main``, called after each cycle's batches.

Losses are summed over agents: agent *i*'s parameters only receive the gradient of its own
loss, unscaled.

Disabled agents (fault-aware training, faulted bags: the batch's ``disabled`` mask): the
transitions hold the executed actions, so the critics learn from them unchanged, and in the
critic target an agent disabled at ``t + 1`` (``next_disabled``) holds the open pose instead of
its target actor's output, as it would on the hand. Agent *i*'s actor gets no gradient from a
transition where an actuator of it was disabled (its output was not executed): such a slot of
the actor loss keeps the executed action and leaves the action penalty, while every other
sample and agent is computed as without a mask (the mean stays over the whole batch, so each
kept sample weighs what it weighed before). Under DDPG's single agent the mask acts per
actuator. A batch without a mask runs exactly the update described above.

``config.fault_learners`` says which networks learn from a transition touched by a fault (an
agent held open at t or at t + 1): 'all' (the default, as above), 'critics' (no actor gets a
gradient from it: the actors learn from healthy transitions only) or 'actors' (it leaves every
critic loss: the critics learn the healthy hand only). Either way the mean stays over the whole
batch, as for the per-agent mask.

An anchor (``config.anchor_l2`` > 0, a warm-started run: :meth:`MultiAgentDDPG.set_anchor`
freezes a copy of the actors as the source left them) adds to each actor's loss
``anchor_l2 * mean((mu_i(o_i) - anchor_i(o_i))**2)`` over its action slots and the
transitions no fault touches, normalized as the action penalty: the actors may learn what to
do with a finger broken while the healthy hand keeps the source's policy.

With ``layout.fault_input`` the actors also *see* the mask (``layout.py``): the actor loss
feeds each actor the ``disabled`` mask at t, the critic target feeds the target actors
``next_disabled`` at t + 1, and acting feeds the current one; a batch or call without a mask is
the healthy hand (zeros).

Precision: with ``precision`` bf16 (or 'auto' on an AMX CPU / bf16 GPU) the update's hidden
layers run in bf16: each network's hidden weights are cast once per update (the targets' once
after each change of theirs), not once per op as autocast does, while the fp32 master weights,
Adam moments, normalizers, losses and every output layer stay fp32. bf16 vs fp32 on one batch:
critic losses within 0.1 %, actor losses within 1e-3 (test_learner). Measured on the loaded
2-core AMX machine (bench/README.md): ~2x fp32 updates/s with 3 x 256 networks.
:meth:`MultiAgentDDPG.act` always runs fp32.
"""
from __future__ import annotations

import copy
from typing import Callable, Literal

import numpy as np
import torch

from magcla_ros.core.files.config import ConfigError
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.networks import AgentMLP, BoundMLP, load_layer_tensors_, make_mlp
from magcla_ros.core.learning.normalizer import AllReduce, Normalizer
from magcla_ros.core.learning.replay import (EpisodeBatch, future_probability,
                                             sample_hindsight_indices, TransitionBatch)
from magcla_ros.core.learning.torch_settings import resolve_precision
from magcla_ros.core.learning.train_config import TrainConfig


class MultiAgentDDPG:
    """Actors, critics, their targets, optimizers and normalizers of all agents.

    Args:
        layout: what each network sees (algorithm and partition).
        config: hyperparameters (lr, polyak, gamma, action_l2, exploration, precision, ...).
        device: torch device; None means ``config.device``.
        horizon: the task's episode length T, for gamma = 1 - 1/T when ``config.gamma`` is None.
        network: 'stacked' (batched, the default) or 'loop' (reference per-agent modules, for
            tests and the benchmark).
    """

    def __init__(self, layout: ObservationLayout, config: TrainConfig,
                 device: str | torch.device | None = None, horizon: int = 100,
                 network: Literal['stacked', 'loop'] = 'stacked'):
        self.layout = layout
        self.config = config
        self.device = torch.device(device if device is not None else config.device)
        if self.device.type == 'cuda' and not torch.cuda.is_available():
            raise ConfigError(f'device: {self.device} requested but torch sees no CUDA device')
        self.network = network
        self.amp_dtype = resolve_precision(config.precision, self.device)
        self.gamma = config.discount(horizon)
        self.clip_return = 1.0 / (1.0 - self.gamma) if config.clip_return else float('inf')
        self.action_l2 = config.action_l2
        self.n_updates = 0

        # A private generator: building a learner never touches torch's global RNG, and the
        # same seed gives the same networks.
        generator = torch.Generator().manual_seed(config.seed)
        n, hidden = layout.n_agents, tuple(config.hidden_sizes)
        self.actor: AgentMLP = make_mlp(network, n, layout.actor_input_dim, hidden,
                                        layout.max_action_size, 'tanh', generator).to(self.device)
        self.critic: AgentMLP = make_mlp(network, n, layout.critic_input_dim, hidden, 1,
                                         'none', generator).to(self.device)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # Adam is element-wise: one optimizer over the stacked tensors is one per agent.
        # fused: one kernel for all tensors (4x less optimizer time than the default on CPU).
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr,
                                            fused=True)
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr,
                                             fused=True)

        norm_args = dict(eps=config.norm_eps, clip_range=config.norm_clip,
                         clip_obs=config.clip_obs, device=self.device)
        self.obs_norm = Normalizer(layout.obs_dim, **norm_args)
        self.goal_norm = Normalizer(layout.goal_dim, **norm_args)
        self.future_p = future_probability(config.replay_k)
        # Draws the hindsight samples the normalizers learn from (see update_normalizers).
        self.normalizer_rng = np.random.default_rng([config.seed, 1])

        def as_tensor(array: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.as_tensor(np.array(array), dtype=dtype, device=self.device)

        self._prev_mask = as_tensor(layout.prev_action_mask)[:, None, :]      # (n, 1, A)
        self._own_mask = as_tensor(layout.own_action_mask)[:, None, :]        # (n, 1, A)
        self._valid = as_tensor(layout.action_valid)[:, None, :]              # (n, 1, max_a)
        self._action_sizes = as_tensor(np.array(layout.action_sizes))         # (n,)
        self._owner_agent = as_tensor(layout.owner_agent, torch.int64)        # (A,)
        self._owner_slot = as_tensor(layout.owner_slot, torch.int64)          # (A,)
        self._owner_agent_np = np.asarray(layout.owner_agent)
        self._fault_owner = as_tensor(layout.fault_owner, torch.int64)        # (A,)
        self._open_action = as_tensor(layout.open_action)                     # (A,)
        self._slot_index = as_tensor(layout.action_index, torch.int64)[:, None, :]  # (n, 1, a)
        # (weight versions, bound target networks): see _bound_targets.
        self._target_cache: tuple[tuple[int, ...], tuple[BoundMLP, BoundMLP]] | None = None
        # The frozen actors that anchor_l2 keeps the healthy policy near (set_anchor).
        self.anchor_actor: AgentMLP | None = None

    # ----------------------------------------------------------------------------------------
    # Inputs and outputs of the stacked networks

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array, dtype=torch.float32, device=self.device)

    def _obs_goal(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Return ``[normalized obs, normalized goal]`` along the last axis."""
        return torch.cat([self.obs_norm.normalize(obs), self.goal_norm.normalize(goal)], -1)

    def _actor_input(self, obs_goal: torch.Tensor, prev_actions: torch.Tensor,
                     disabled: torch.Tensor | None = None) -> torch.Tensor:
        """Stacked actor input ``(n_agents, N, actor_input_dim)``.

        ``obs_goal`` (1 or n_agents, N, obs + goal), ``prev_actions`` (1 or n_agents, N, A) and
        ``disabled`` (1 or n_agents, N, n_fault_agents) float, None: nobody disabled; a leading
        1 is shared by every agent. Previous actions enter as the full action vector times the
        agent's mask, so unobserved columns are exact zeros; the disabled mask enters only
        with ``layout.fault_input``, as it is (not normalized).
        """
        layout = self.layout
        obs_goal = obs_goal.expand(layout.n_agents, *obs_goal.shape[1:])
        if not (layout.observes_actions or layout.fault_input):
            return obs_goal
        if layout.fault_input:
            disabled = (obs_goal.new_zeros(*obs_goal.shape[:-1], layout.n_fault_columns)
                        if disabled is None else disabled.expand(*obs_goal.shape[:-1], -1))
        return torch.cat(layout.actor_input_parts(obs_goal, prev_actions * self._prev_mask,
                                                  disabled), -1)

    def _critic_input(self, obs_goal: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Stacked critic input ``(n_agents, N, critic_input_dim)`` (leading 1s broadcast)."""
        n = self.layout.n_agents
        actions = actions.expand(n, *actions.shape[1:])
        return torch.cat([obs_goal.expand(n, *obs_goal.shape[1:]), actions], -1)

    def _full_actions(self, padded: torch.Tensor) -> torch.Tensor:
        """Map padded per-agent outputs ``(n_agents, N, max_a)`` to action vectors ``(N, A)``."""
        return padded[self._owner_agent, :, self._owner_slot].t()

    # ----------------------------------------------------------------------------------------
    # Acting

    @torch.no_grad()
    def act(self, obs: np.ndarray, goal: np.ndarray, prev_actions: np.ndarray, explore: bool,
            rng: np.random.Generator | None = None, disabled: np.ndarray | None = None
            ) -> np.ndarray:
        """Actions ``(n, A)`` float32 of every agent for ``n`` envs (1-D inputs give ``(A,)``).

        ``prev_actions`` are the actions each env executed at the previous step (zeros at
        t = 0). ``disabled`` ``(n, n_fault_agents)`` (or 1-D): which agents each env holds
        open at this step, what the actors see with ``layout.fault_input`` (None: nobody;
        ignored without ``fault_input``). With ``explore``, as baselines: Gaussian noise
        ``noise_eps`` on the actor output, clipped to [-1, 1], then with probability
        ``random_eps`` a uniform random action instead; that choice is drawn per env for the
        whole action vector (``random_scope`` joint, as baselines) or per env *and per agent*
        (agent: each agent explores on its own). ``rng`` draws all exploration noise
        (reproducible with a seeded generator). Acting runs in fp32 whatever
        ``config.precision`` (only updates use bf16).
        """
        single = np.ndim(obs) == 1
        obs, goal, prev_actions = (np.atleast_2d(np.asarray(v, dtype=np.float32))
                                   for v in (obs, goal, prev_actions))
        obs_goal = self._obs_goal(self._tensor(obs), self._tensor(goal))[None]
        mask = None
        if disabled is not None and self.layout.fault_input:
            mask = self._disabled_agents(np.atleast_2d(disabled), obs.shape[:1])[None]
        # Always fp32: a few envs gain nothing from bf16, and acting then computes exactly
        # what an exported actor (agent_actor_tensors, fp32) computes.
        padded = self.actor(self._actor_input(obs_goal, self._tensor(prev_actions)[None], mask))
        actions = self._full_actions(padded).cpu().numpy()
        if explore:
            if rng is None:
                raise ValueError('act(explore=True) needs a numpy Generator for the noise')
            n = actions.shape[0]
            noise = rng.normal(0.0, self.config.noise_eps, size=actions.shape)
            random_actions = rng.uniform(-1.0, 1.0, size=actions.shape)
            # joint draws one choice per env (as baselines); agent one per env and agent.
            n_choices = self.layout.n_agents if self.config.random_scope == 'agent' else 1
            take_random = rng.random(size=(n, n_choices)) < self.config.random_eps
            if n_choices > 1:
                take_random = take_random[:, self._owner_agent_np]    # agent -> actuators
            actions = np.clip(actions + noise, -1.0, 1.0)
            actions = np.where(take_random, random_actions, actions)
        actions = actions.astype(np.float32)
        return actions[0] if single else actions

    def acting_snapshot(self) -> MultiAgentDDPG:
        """Return a copy that acts exactly as this learner does now and never changes.

        Only the actors and the normalizers are copied (what :meth:`act` reads); the copy has
        no critics, targets or optimizers and cannot update. The background collector acts with
        it while this learner keeps updating.
        """
        snapshot = copy.copy(self)
        snapshot.actor = copy.deepcopy(self.actor).requires_grad_(False)
        snapshot.obs_norm = copy.deepcopy(self.obs_norm)
        snapshot.goal_norm = copy.deepcopy(self.goal_norm)
        for name in ('critic', 'target_actor', 'target_critic', 'actor_optim', 'critic_optim',
                     '_target_cache'):
            setattr(snapshot, name, None)
        return snapshot

    # ----------------------------------------------------------------------------------------
    # Learning

    def update_normalizers(self, episodes: EpisodeBatch,
                           all_reduce: AllReduce | None = None) -> None:
        """Update obs / goal statistics from newly collected episodes, as baselines.

        Baselines feeds its normalizers ``T x n_episodes`` hindsight-relabelled transitions of
        the new episodes, so the goal statistics describe the goals the networks are trained
        on (80 % achieved goals), not only the desired ones; we do the same, drawing from
        ``normalizer_rng`` (seeded from ``config.seed``).
        """
        n, horizon = episodes.n_episodes, episodes.horizon
        index = sample_hindsight_indices(self.normalizer_rng, n, horizon, (n * horizon,),
                                         self.future_p)
        obs = episodes.obs[index.episode, index.t]
        goal = np.where(index.relabelled[:, None],
                        episodes.achieved_goal[index.episode, index.future_t],
                        episodes.desired_goal[index.episode, index.t])
        self.obs_norm.update(obs, all_reduce)
        self.goal_norm.update(goal, all_reduce)

    def _losses(self, batch: TransitionBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-agent critic and actor losses ``(n_agents,)`` and the mean Q of the batch."""
        obs, goal, actions, prev_actions, next_obs = (
            self._tensor(v) for v in (batch.obs, batch.goal, batch.actions, batch.prev_actions,
                                      batch.next_obs))
        rewards = self._tensor(batch.rewards)                     # (G, B)
        n, groups = self.layout.n_agents, rewards.shape[0]
        if groups not in (1, n):
            raise ValueError(f'batch has {groups} groups; expected 1 (SHER) or {n} (HER)')
        disabled = None
        if batch.disabled is not None:
            if batch.next_disabled is None:
                raise ValueError('a batch with a disabled mask needs next_disabled too')
            disabled = tuple(self._disabled_agents(mask, rewards.shape)
                             for mask in (batch.disabled, batch.next_disabled))
        return self._loss_graph(obs, goal, actions, prev_actions, next_obs, rewards, disabled)

    def _disabled_agents(self, mask: np.ndarray, shape: tuple[int, ...]) -> torch.Tensor:
        """Check a per-agent disabled mask ``(*shape, n_fault_agents)``; float, 1: held open."""
        mask = torch.as_tensor(np.asarray(mask, dtype=bool), device=self.device)
        expected = (*shape, len(self.layout.fault_agents))
        if tuple(mask.shape) != expected:
            raise ValueError(f'disabled mask of shape {tuple(mask.shape)}, expected {expected} '
                             f'(agents {", ".join(self.layout.fault_agents)})')
        return mask.float()

    def _bound_targets(self) -> tuple[BoundMLP, BoundMLP]:
        """Target actor and critic in the compute dtype, cast again only once they changed.

        The targets move once per cycle (:meth:`update_targets`) but are read every update;
        any in-place change of their weights (polyak, loading, a test) bumps the tensors'
        version counters, which invalidates the cast copies.
        """
        nets = (self.target_actor, self.target_critic)
        versions = tuple(p._version for net in nets for p in net.parameters())
        if self._target_cache is None or self._target_cache[0] != versions:
            with torch.no_grad():
                bound = tuple(net.bind(self.amp_dtype) for net in nets)
            self._target_cache = (versions, bound)
        return self._target_cache[1]

    def _loss_graph(self, obs: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor,
                    prev_actions: torch.Tensor, next_obs: torch.Tensor, rewards: torch.Tensor,
                    disabled: tuple[torch.Tensor, torch.Tensor] | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`_losses` on tensors ``(G, B, ...)``.

        ``disabled``: the agents (``layout.fault_agents``) held open at t and at t + 1,
        ``(G, B, n_fault_agents)`` float each.
        """
        agents_now = agents_next = held_now = held_next = None
        untouched = None       # (G, B): 1 where nobody is held open at t nor at t + 1
        learners = self.config.fault_learners
        if disabled is not None:
            agents_now, agents_next = disabled
            # Per actuator: 1 where its agent is held open.
            held_now, held_next = (mask[..., self._fault_owner] for mask in disabled)
            if learners != 'all' or self.config.anchor_l2 > 0:
                untouched = 1.0 - torch.maximum(agents_now.amax(-1), agents_next.amax(-1))
        groups, batch_size = rewards.shape
        obs_goal = self._obs_goal(obs, goal)                      # (G, B, o + g)
        next_obs_goal = self._obs_goal(next_obs, goal)
        # Each network's weights cast to the compute dtype once for this update (bf16 or fp32).
        actor, critic = self.actor.bind(self.amp_dtype), self.critic.bind(self.amp_dtype)

        target_actor, target_critic = self._bound_targets()
        with torch.no_grad():
            # Every agent's target actor acts on every group's next state: the next actor
            # input's 'previous actions' are the actions executed at t.
            flat = (1, groups * batch_size)
            next_padded = target_actor(self._actor_input(
                next_obs_goal.reshape(*flat, -1), actions.reshape(*flat, -1),
                None if agents_next is None else agents_next.reshape(*flat, -1)))
            next_actions = self._full_actions(next_padded)
            next_actions = next_actions.reshape(groups, batch_size, -1)
            if held_next is not None:
                # What the hand would execute next: a disabled agent stays open.
                next_actions = torch.where(held_next > 0, self._open_action, next_actions)
            next_q = target_critic(self._critic_input(next_obs_goal, next_actions))
            target = rewards + self.gamma * next_q.squeeze(-1)   # (n, B)
            target = target.clamp(-self.clip_return, 0.0)

        q = critic(self._critic_input(obs_goal, actions)).squeeze(-1)
        critic_errors = (target - q).pow(2)
        if untouched is not None and learners == 'actors':
            critic_errors = critic_errors * untouched
        critic_losses = critic_errors.mean(1)
        actor_input = self._actor_input(obs_goal, prev_actions, agents_now)
        policy = actor(actor_input)
        live_slots = self._valid
        if held_now is None:
            # eq. 4: agent i's slots get its actor's output, the others the executed actions.
            own = policy[:, :, self._owner_slot] * self._own_mask
            actor_actions = actions * (1.0 - self._own_mask) + own
        else:
            # ... except where agent i was disabled: there its slots keep the executed (open)
            # action and its output enters neither Q nor the penalty, so it gets no gradient.
            acting = self._own_mask * (1.0 - held_now)               # (n, B, A)
            actor_actions = actions * (1.0 - acting) + policy[:, :, self._owner_slot] * acting
            n = self.layout.n_agents
            held = held_now.expand(n, batch_size, -1).gather(
                2, self._slot_index.expand(n, batch_size, -1))       # (n, B, max_a)
            live_slots = self._valid * (1.0 - held)
        # The critics as constants: the actor loss moves the actors only, so one backward
        # pass of the summed losses gives both gradients.
        q_policy = critic.detached()(self._critic_input(obs_goal, actor_actions)).squeeze(-1)
        if untouched is not None and learners == 'critics':
            q_policy = q_policy * untouched
            live_slots = live_slots * untouched[..., None]
        action_penalty = ((policy * live_slots).pow(2).sum((1, 2))
                          / (batch_size * self._action_sizes))
        actor_losses = -q_policy.mean(1) + self.action_l2 * action_penalty
        if self.config.anchor_l2 > 0:
            actor_losses = actor_losses + self.config.anchor_l2 * self._anchor_drift(
                actor_input, policy, untouched)
        return critic_losses, actor_losses, q.mean()

    def set_anchor(self) -> None:
        """Freeze a copy of the actors as they are now: what ``anchor_l2`` keeps them near."""
        self.anchor_actor = copy.deepcopy(self.actor).requires_grad_(False)

    def _anchor_drift(self, actor_input: torch.Tensor, policy: torch.Tensor,
                      untouched: torch.Tensor | None) -> torch.Tensor:
        """Per agent, the mean squared distance of ``policy`` from the anchor's (module doc)."""
        if self.anchor_actor is None:
            raise ConfigError('anchor_l2: the run has no anchor: it needs a warm start '
                              '(--init-from), whose actors become the anchor')
        with torch.no_grad():
            anchored = self.anchor_actor.bind(self.amp_dtype)(actor_input)
        slots = self._valid if untouched is None else self._valid * untouched[..., None]
        return ((policy - anchored).pow(2) * slots).sum((1, 2)) / (
            policy.shape[1] * self._action_sizes)

    def update(self, batch: TransitionBatch, all_reduce: AllReduce | None = None
               ) -> dict[str, float]:
        """One gradient step of every actor and critic on ``batch``; returns the losses.

        ``all_reduce`` (sums a tensor in place across workers) averages the gradients, as
        baselines' MpiAdam. Returned keys: ``losses/critic``, ``losses/actor``,
        ``values/q_mean`` and per agent ``losses/critic/<agent>``, ``losses/actor/<agent>``.
        """
        critic_losses, actor_losses, q_mean = self._losses(batch)
        critic_params = list(self.critic.parameters())
        actor_params = list(self.actor.parameters())
        # Both gradients at the current parameters, in one backward pass: the critic loss does
        # not depend on the actors, and the actor loss sees the critics as constants.
        params = critic_params + actor_params
        grads = torch.autograd.grad(critic_losses.sum() + actor_losses.sum(), params)
        for param, grad in zip(params, grads):
            param.grad = grad
        if all_reduce is not None:
            self._average_grads(critic_params + actor_params, all_reduce)
        if self.config.grad_clip is not None:
            for net in (self.critic, self.actor):
                norms = net.per_agent_grad_norms()
                net.scale_grads_((self.config.grad_clip / (norms + 1e-6)).clamp(max=1.0))
        self.critic_optim.step()
        self.actor_optim.step()
        self.n_updates += 1

        values = torch.cat([critic_losses.detach(), actor_losses.detach(),
                            q_mean.detach().view(1)]).tolist()
        n = self.layout.n_agents
        stats = {'losses/critic': float(np.mean(values[:n])),
                 'losses/actor': float(np.mean(values[n:2 * n])),
                 'values/q_mean': values[-1]}
        for i, agent in enumerate(self.layout.agents):
            stats[f'losses/critic/{agent}'] = values[i]
            stats[f'losses/actor/{agent}'] = values[n + i]
        return stats

    @staticmethod
    def _average_grads(params: list[torch.Tensor], all_reduce: AllReduce) -> None:
        """Sum gradients across workers with one call and divide by the number of workers."""
        grads = [p.grad for p in params]
        # A trailing 1 counts the workers in the same all_reduce call.
        flat = torch.cat([g.reshape(-1) for g in grads] + [grads[0].new_ones(1)])
        all_reduce(flat)
        flat = flat[:-1] / flat[-1]
        offset = 0
        for g in grads:
            g.copy_(flat[offset:offset + g.numel()].view_as(g))
            offset += g.numel()

    @torch.no_grad()
    def update_targets(self) -> None:
        """Polyak-average the target networks towards the main ones (eq. 6)."""
        weight = 1.0 - self.config.polyak
        for main, target in ((self.actor, self.target_actor), (self.critic, self.target_critic)):
            torch._foreach_lerp_(list(target.parameters()), list(main.parameters()), weight)

    def refill_optimizer_moments(self, sample: Callable[[], TransitionBatch], updates: int
                                 ) -> None:
        """Re-estimate both Adams' moments from ``updates`` minibatches, moving no weight.

        For a learner restored without its optimizer state (a lifeboat): a fresh Adam's first
        steps are bias-corrected to about ``lr`` per weight whatever the gradient's noise, many
        times the steps of a trained run. Updates at learning rate 0 fill the moments (and step
        counts, so bias correction goes on from them) first; ``n_updates`` is left as it was.
        """
        optimizers = (self.actor_optim, self.critic_optim)
        rates = [[group['lr'] for group in optim.param_groups] for optim in optimizers]
        n_updates = self.n_updates
        try:
            for optim in optimizers:
                for group in optim.param_groups:
                    group['lr'] = 0.0
            for _ in range(updates):
                self.update(sample())
        finally:
            for optim, lrs in zip(optimizers, rates):
                for group, lr in zip(optim.param_groups, lrs):
                    group['lr'] = lr
            self.n_updates = n_updates

    # ----------------------------------------------------------------------------------------
    # Checkpoints and export

    def _networks(self) -> dict[str, AgentMLP]:
        networks = {'actor': self.actor, 'critic': self.critic,
                    'target_actor': self.target_actor, 'target_critic': self.target_critic}
        if self.anchor_actor is not None:
            networks['anchor_actor'] = self.anchor_actor
        return networks

    def _dims(self) -> torch.Tensor:
        layout = self.layout
        return torch.tensor([layout.n_agents, layout.actor_input_dim, layout.critic_input_dim,
                             layout.max_action_size, *self.config.hidden_sizes])

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Return every learner tensor as a flat ``name -> tensor`` dict (CPU, contiguous).

        Loadable by safetensors or ``torch.load(weights_only=True)`` (no pickled objects).
        Holds every network and target (stacked ``<net>.<k>.weight`` (n, in, out) /
        ``<net>.<k>.bias`` (n, 1, out)), the anchor's actors if set (``anchor_actor``), both
        optimizers' Adam moments and steps
        (``<optim>.<param>.<key>``), the normalizers' running sums and ``meta.*``.
        """
        state: dict[str, torch.Tensor] = {'meta.dims': self._dims(),
                                          'meta.n_updates': torch.tensor([self.n_updates])}
        for name, net in self._networks().items():
            for k, (weight, bias) in enumerate(net.layer_tensors()):
                state[f'{name}.{k}.weight'] = weight.detach().cpu().clone().contiguous()
                state[f'{name}.{k}.bias'] = bias.detach().cpu().clone().contiguous()
        for name, optim in (('actor_optim', self.actor_optim),
                            ('critic_optim', self.critic_optim)):
            for index, param_state in optim.state_dict()['state'].items():
                for key, value in param_state.items():
                    state[f'{name}.{index}.{key}'] = torch.as_tensor(value).cpu().clone()
        for name, normalizer in (('obs_norm', self.obs_norm), ('goal_norm', self.goal_norm)):
            for key, value in normalizer.state_dict().items():
                state[f'{name}.{key}'] = value.cpu().clone()
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; ``ValueError`` if the layout or sizes differ.

        Adam moments transfer between learners of the same ``network`` kind only (a fresh
        learner has none, so weights alone move between 'stacked' and 'loop').
        """
        dims = state.get('meta.dims')
        if dims is None or not torch.equal(dims.cpu(), self._dims()):
            raise ValueError(f'checkpoint dims {None if dims is None else dims.tolist()} do not '
                             f'match this learner {self._dims().tolist()} '
                             '(n_agents, actor in, critic in, max action, hidden sizes)')
        self.n_updates = int(state['meta.n_updates'][0])
        if 'anchor_actor.0.weight' in state:
            self.set_anchor()       # its weights follow with the other networks'
        else:
            self.anchor_actor = None
        for name, net in self._networks().items():
            tensors = [(state[f'{name}.{k}.weight'].to(self.device),
                        state[f'{name}.{k}.bias'].to(self.device))
                       for k in range(len(net.layer_tensors()))]
            load_layer_tensors_(net, tensors)
        for name, optim in (('actor_optim', self.actor_optim),
                            ('critic_optim', self.critic_optim)):
            optim_state = optim.state_dict()
            per_param: dict[int, dict[str, torch.Tensor]] = {}
            for key, value in state.items():
                parts = key.split('.')
                if parts[0] == name:
                    per_param.setdefault(int(parts[1]), {})[parts[2]] = value
            optim_state['state'] = per_param
            optim.load_state_dict(optim_state)
        for name, normalizer in (('obs_norm', self.obs_norm), ('goal_norm', self.goal_norm)):
            normalizer.load_state_dict({key: state[f'{name}.{key}']
                                        for key in ('sum', 'sumsq', 'count')})

    def agent_actor_tensors(self, agent: str) -> dict[str, torch.Tensor]:
        """Agent ``agent``'s actor as plain ``nn.Linear`` tensors, sliced to what it observes.

        Keys ``layer{k}.weight`` (out, in) and ``layer{k}.bias`` (out,), ReLU between layers and
        tanh at the end (``networks.actor_from_tensors`` runs it). Layer 0 keeps only the input
        columns of ``layout.agent_actor_input_columns(agent)`` (obs, goal, then the observed
        previous actions in index order); the last layer keeps only the agent's own action
        size. The unobserved columns only ever multiply exact zeros and the padded outputs are
        never used, so this is exactly the local-observation actor.
        """
        i = self.layout.agent_index(agent)
        columns = torch.as_tensor(self.layout.agent_actor_input_columns(agent))
        size = self.layout.action_sizes[i]
        layers = self.actor.layer_tensors()
        tensors: dict[str, torch.Tensor] = {}
        for k, (weight, bias) in enumerate(layers):
            weight, bias = weight[i].detach().cpu(), bias[i, 0].detach().cpu()
            if k == 0:
                weight = weight[columns]
            if k == len(layers) - 1:
                weight, bias = weight[:, :size], bias[:size]
            tensors[f'layer{k}.weight'] = weight.t().contiguous().clone()
            tensors[f'layer{k}.bias'] = bias.contiguous().clone()
        return tensors

    def normalizer_tensors(self) -> dict[str, torch.Tensor]:
        """``obs_mean``, ``obs_std``, ``goal_mean``, ``goal_std`` and the clip values.

        An exported actor's input is
        ``clip((clip(x, +-clip_obs) - mean) / std, +-norm_clip)`` for obs and goal.
        """
        return {
            'obs_mean': self.obs_norm.mean.cpu().clone(),
            'obs_std': self.obs_norm.std.cpu().clone(),
            'goal_mean': self.goal_norm.mean.cpu().clone(),
            'goal_std': self.goal_norm.std.cpu().clone(),
            'clip_obs': torch.tensor(self.config.clip_obs, dtype=torch.float32),
            'norm_clip': torch.tensor(self.config.norm_clip, dtype=torch.float32),
        }
