"""MultiAgentDDPG: eqs. 4-6 per agent, layouts of MAGCLA / MADDPG / DDPG, checkpoints, config."""
import pathlib

import numpy as np
import pytest
import safetensors.torch
import torch

from magcla_ros.core.env.hand import build_partition, HandPartition, load_yaml
from magcla_ros.core.files.config import ConfigError
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.networks import actor_from_tensors
from magcla_ros.core.learning.replay import EpisodeBatch, TransitionBatch
from magcla_ros.core.learning.torch_settings import cpu_has_amx, resolve_precision
from magcla_ros.core.learning.train_config import load_train_config, TrainConfig

# The model's actuator order (docs/architecture.md); no MuJoCo needed for the partition.
HAND_ACTUATORS = ('A_WRJ1', 'A_WRJ0', 'A_FFJ3', 'A_FFJ2', 'A_FFJ1', 'A_MFJ3', 'A_MFJ2',
                  'A_MFJ1', 'A_RFJ3', 'A_RFJ2', 'A_RFJ1', 'A_LFJ4', 'A_LFJ3', 'A_LFJ2', 'A_LFJ1',
                  'A_THJ4', 'A_THJ3', 'A_THJ2', 'A_THJ1', 'A_THJ0')
OBS_DIM, GOAL_DIM, N_ACT = 61, 7, 20
BATCH = 32


@pytest.fixture(scope='module')
def hand() -> HandPartition:
    return build_partition(HAND_ACTUATORS, np.tile([-1.0, 1.0], (N_ACT, 1)),
                           load_yaml('hand.yaml'))


def small_config(**overrides) -> TrainConfig:
    values = dict(hidden_sizes=(32, 32), precision='fp32', seed=0)
    values.update(overrides)
    return TrainConfig(**values)


def make_learner(hand: HandPartition, algo: str = 'magcla', network: str = 'stacked',
                 **overrides) -> MultiAgentDDPG:
    config = small_config(**overrides)
    layout = ObservationLayout(hand, algo, OBS_DIM, GOAL_DIM, fault_input=config.fault_input)
    learner = MultiAgentDDPG(layout, config, network=network)
    rng = np.random.default_rng(11)
    # Non-trivial normalizer statistics, so normalization is part of what is compared.
    learner.update_normalizers(EpisodeBatch(
        rng.normal(1.0, 2.0, (3, 11, OBS_DIM)), rng.normal(0.0, 1.0, (3, 11, GOAL_DIM)),
        rng.normal(0.0, 1.0, (3, 10, GOAL_DIM)), rng.uniform(-1, 1, (3, 10, N_ACT))))
    return learner


def random_batch(groups: int, seed: int = 0, batch: int = BATCH) -> TransitionBatch:
    rng = np.random.default_rng(seed)

    def f(*shape):
        return rng.normal(size=(groups, batch, *shape)).astype(np.float32)

    zeros = np.zeros((groups, batch), dtype=np.int64)
    return TransitionBatch(
        obs=f(OBS_DIM), goal=f(GOAL_DIM), actions=np.clip(f(N_ACT), -1, 1),
        prev_actions=np.clip(f(N_ACT), -1, 1), next_obs=f(OBS_DIM),
        rewards=-(rng.random((groups, batch)) < 0.7).astype(np.float32),
        episode=zeros, t=zeros, future_t=zeros + 1, relabelled=zeros.astype(bool))


def actor_grads(learner: MultiAgentDDPG, batch: TransitionBatch) -> list[torch.Tensor]:
    _, actor_losses, _ = learner._losses(batch)
    return list(torch.autograd.grad(actor_losses.sum(), list(learner.actor.parameters())))


def agent_slice(tensors: list[torch.Tensor], i: int) -> torch.Tensor:
    return torch.cat([t[i].flatten() for t in tensors])


# --------------------------------------------------------------------------------------------
# Layouts: the three algorithms differ only in what the networks are fed


def test_layouts_of_the_three_algorithms(hand: HandPartition) -> None:
    magcla = ObservationLayout(hand, 'magcla', OBS_DIM, GOAL_DIM)
    assert magcla.agents == ('wrist', 'thumb', 'index', 'middle', 'ring', 'little')
    assert magcla.action_sizes == (2, 5, 3, 3, 3, 4) and magcla.max_action_size == 5
    assert magcla.actor_input_dim == 61 + 7 + 20 and magcla.critic_input_dim == 88
    thumb = magcla.agent_index('thumb')
    np.testing.assert_array_equal(np.flatnonzero(magcla.prev_action_mask[thumb]),
                                  hand.observed_actuators('thumb'))
    np.testing.assert_array_equal(magcla.prev_action_mask[magcla.agent_index('wrist')], 1.0)
    assert magcla.own_action_mask.sum(0).tolist() == [1.0] * 20   # a disjoint cover
    for i, agent in enumerate(magcla.agents):
        valid = magcla.action_valid[i]
        np.testing.assert_array_equal(magcla.action_index[i][valid], hand.actuators_of(agent))
    maddpg = ObservationLayout(hand, 'maddpg', OBS_DIM, GOAL_DIM)
    assert maddpg.actor_input_dim == 68 and maddpg.n_agents == 6
    assert maddpg.prev_action_mask.sum() == 0 and len(maddpg.observed_actuators('ring')) == 0
    ddpg = ObservationLayout(hand, 'ddpg', OBS_DIM, GOAL_DIM)
    assert ddpg.agents == ('all',) and ddpg.action_sizes == (20,)
    assert ddpg.actor_input_dim == 68 and ddpg.critic_input_dim == 88
    manifest = magcla.manifest()
    assert manifest['agents']['thumb']['observed_actuators'] == \
        hand.observed_actuators('thumb').tolist()
    with pytest.raises(ValueError, match='algo'):
        ObservationLayout(hand, 'td3', OBS_DIM, GOAL_DIM)


def test_ddpg_is_one_agent_over_all_actuators(hand: HandPartition) -> None:
    learner = make_learner(hand, 'ddpg')
    assert learner.layout.n_agents == 1
    assert learner.actor.weights[-1].shape == (1, 32, 20)
    assert learner.critic.weights[0].shape == (1, 88, 32)
    stats = learner.update(random_batch(1))
    assert set(stats) >= {'losses/critic/all', 'losses/actor/all'}


def test_maddpg_actors_ignore_previous_actions(hand: HandPartition) -> None:
    learner = make_learner(hand, 'maddpg')
    rng = np.random.default_rng(0)
    obs, goal = rng.normal(size=(4, OBS_DIM)), rng.normal(size=(4, GOAL_DIM))
    a = learner.act(obs, goal, rng.uniform(-1, 1, (4, N_ACT)), explore=False)
    b = learner.act(obs, goal, rng.uniform(-1, 1, (4, N_ACT)), explore=False)
    np.testing.assert_array_equal(a, b)
    assert learner.actor.weights[0].shape[1] == OBS_DIM + GOAL_DIM


def test_magcla_actors_see_exactly_their_own_and_neighbours_previous_actions(
        hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla')
    rng = np.random.default_rng(1)
    obs, goal = rng.normal(size=(1, OBS_DIM)), rng.normal(size=(1, GOAL_DIM))
    prev = rng.uniform(-1, 1, (1, N_ACT))
    base = learner.act(obs, goal, prev, explore=False)
    for k in range(N_ACT):
        changed_prev = prev.copy()
        changed_prev[0, k] += 0.5
        moved = np.abs(learner.act(obs, goal, changed_prev, explore=False) - base)[0] > 0
        for agent in learner.layout.agents:
            own = hand.actuators_of(agent)
            assert moved[own].any() == (k in hand.observed_actuators(agent)), (agent, k)


# --------------------------------------------------------------------------------------------
# The update: eq. 5 targets, eq. 4 actor gradients, eq. 6 polyak


def reference_losses(learner: MultiAgentDDPG, batch: TransitionBatch
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Eqs. 4 and 5 written agent by agent with the learner's own networks."""
    layout, hand = learner.layout, learner.layout.partition
    t = {name: torch.as_tensor(getattr(batch, name)) for name in
         ('obs', 'goal', 'actions', 'prev_actions', 'next_obs', 'rewards')}
    masks = torch.as_tensor(np.array(layout.prev_action_mask))

    def actor(net, j, obs, goal, prev):
        x = torch.cat([learner.obs_norm.normalize(obs), learner.goal_norm.normalize(goal)], -1)
        if layout.observes_actions:
            x = torch.cat([x, prev * masks[j]], -1)
        out = net(x[None].expand(layout.n_agents, -1, -1))[j]
        return out[:, :layout.action_sizes[j]]

    def critic(net, i, obs, goal, actions):
        x = torch.cat([learner.obs_norm.normalize(obs), learner.goal_norm.normalize(goal),
                       actions], -1)
        return net(x[None].expand(layout.n_agents, -1, -1))[i, :, 0]

    critic_losses, actor_losses = [], []
    for i, agent in enumerate(layout.agents):
        g = 0 if batch.obs.shape[0] == 1 else i     # agent i's own sample under HER
        obs, goal, actions = t['obs'][g], t['goal'][g], t['actions'][g]
        with torch.no_grad():
            next_actions = torch.zeros_like(actions)
            for j, other in enumerate(layout.agents):
                next_actions[:, hand.actuators_of(other)] = actor(
                    learner.target_actor, j, t['next_obs'][g], goal, actions)
            y = t['rewards'][g] + learner.gamma * critic(learner.target_critic, i,
                                                         t['next_obs'][g], goal, next_actions)
            y = y.clamp(-1.0 / (1.0 - learner.gamma), 0.0)
        q = critic(learner.critic, i, obs, goal, actions)
        critic_losses.append(((y - q) ** 2).mean())
        mine = actor(learner.actor, i, obs, goal, t['prev_actions'][g])
        replaced = actions.clone()
        replaced[:, hand.actuators_of(agent)] = mine
        actor_losses.append(-critic(learner.critic, i, obs, goal, replaced).mean()
                            + learner.action_l2 * (mine ** 2).mean())
    return torch.stack(critic_losses), torch.stack(actor_losses)


@pytest.mark.parametrize('algo, groups', [('magcla', 1), ('magcla', 6), ('maddpg', 1),
                                          ('ddpg', 1)])
def test_losses_are_eqs_4_and_5_agent_by_agent(
        hand: HandPartition, algo: str, groups: int) -> None:
    learner = make_learner(hand, algo)
    with torch.no_grad():   # targets differ from the main networks, as after training
        for p in learner.target_actor.parameters():
            p.mul_(0.9)
    batch = random_batch(groups if algo != 'ddpg' else 1)
    critic_losses, actor_losses, _ = learner._losses(batch)
    expected_critic, expected_actor = reference_losses(learner, batch)
    torch.testing.assert_close(critic_losses, expected_critic, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(actor_losses, expected_actor, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize('groups', [1, 6])
def test_actor_gradient_reaches_agent_i_only_from_critic_i(hand: HandPartition,
                                                           groups: int) -> None:
    learner = make_learner(hand, 'magcla')
    batch = random_batch(groups)
    before = actor_grads(learner, batch)
    i, j = 1, 3
    with torch.no_grad():    # perturb agent j's actor and agent j's critic
        for p in learner.actor.parameters():
            p[j].add_(0.3)
        for p in learner.critic.parameters():
            p[j].mul_(1.5)
    after = actor_grads(learner, batch)
    torch.testing.assert_close(agent_slice(after, i), agent_slice(before, i), rtol=0, atol=0)
    assert not torch.equal(agent_slice(after, j), agent_slice(before, j))
    with torch.no_grad():    # agent i's own critic does move agent i's actor gradient
        learner.critic.weights[-1][i].mul_(2.0)
    assert not torch.equal(agent_slice(actor_grads(learner, batch), i), agent_slice(after, i))


def test_actor_loss_does_not_move_the_critics(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla', critic_lr=0.0)
    critic_before = [p.detach().clone() for p in learner.critic.parameters()]
    actor_before = [p.detach().clone() for p in learner.actor.parameters()]
    learner.update(random_batch(1))
    for before, p in zip(critic_before, learner.critic.parameters()):
        torch.testing.assert_close(p.detach(), before, rtol=0, atol=0)
    assert any(not torch.equal(b, p) for b, p in zip(actor_before, learner.actor.parameters()))


@pytest.mark.parametrize('network', ['stacked', 'loop'])
def test_one_backward_pass_gives_each_loss_its_own_gradient(
        hand: HandPartition, network: str) -> None:
    """update() sums the losses for one backward pass; the critics get the critic loss only."""
    learner = make_learner(hand, 'magcla', network=network)
    batch = random_batch(1)
    critic_losses, actor_losses, _ = learner._losses(batch)
    critic_params = list(learner.critic.parameters())
    actor_params = list(learner.actor.parameters())
    expected = [*torch.autograd.grad(critic_losses.sum(), critic_params),
                *torch.autograd.grad(actor_losses.sum(), actor_params)]
    learner.update(batch)
    for param, grad in zip([*critic_params, *actor_params], expected):
        torch.testing.assert_close(param.grad, grad, rtol=1e-6, atol=1e-7)


def test_critic_targets_are_clipped_to_the_return_range(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla')
    batch = random_batch(1)
    q = learner.critic(learner._critic_input(
        learner._obs_goal(torch.as_tensor(batch.obs), torch.as_tensor(batch.goal)),
        torch.as_tensor(batch.actions))).detach().squeeze(-1)
    with torch.no_grad():
        learner.target_critic.biases[-1].fill_(1e4)     # Q' far above 0: target clipped to 0
    critic_losses, _, _ = learner._losses(batch)
    torch.testing.assert_close(critic_losses, q.pow(2).mean(1))
    with torch.no_grad():
        learner.target_critic.biases[-1].fill_(-1e6)    # far below: clipped to -1/(1 - gamma)
    critic_losses, _, _ = learner._losses(batch)
    torch.testing.assert_close(critic_losses, (q + 1.0 / (1.0 - learner.gamma)).pow(2).mean(1))
    assert learner.gamma == pytest.approx(0.99)


def test_polyak_update_of_the_targets(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla')
    learner.update(random_batch(1))
    pairs = [(learner.actor, learner.target_actor), (learner.critic, learner.target_critic)]
    before = [[p.detach().clone() for p in target.parameters()] for _, target in pairs]
    learner.update_targets()
    for (main, target), old in zip(pairs, before):
        for m, t, o in zip(main.parameters(), target.parameters(), old):
            assert not torch.equal(m, o)
            torch.testing.assert_close(t, 0.95 * o + 0.05 * m.detach())


def test_stacked_learner_matches_the_per_agent_loop(hand: HandPartition) -> None:
    stacked = make_learner(hand, 'magcla')
    loop = make_learner(hand, 'magcla', network='loop')
    loop.load_state_dict(stacked.state_dict())
    for step in range(3):
        batch = random_batch(6, seed=step)   # HER: every agent its own minibatch
        a, b = stacked.update(batch), loop.update(batch)
        assert a == pytest.approx(b, rel=1e-5, abs=1e-6)
        stacked.update_targets()
        loop.update_targets()
    for name in ('actor', 'critic', 'target_actor', 'target_critic'):
        for (w1, b1), (w2, b2) in zip(getattr(stacked, name).layer_tensors(),
                                      getattr(loop, name).layer_tensors()):
            torch.testing.assert_close(w1.detach(), w2, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(b1.detach(), b2, rtol=1e-5, atol=1e-6)


def test_grad_clip_is_per_agent(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla', grad_clip=1e-3)
    learner.update(random_batch(1))
    for net in (learner.actor, learner.critic):
        norms = net.per_agent_grad_norms()
        assert torch.all(norms <= 1e-3 * (1 + 1e-4)) and torch.all(norms > 5e-4)


def test_all_reduce_hook_averages_gradients_and_sums_statistics(hand: HandPartition) -> None:
    calls = []

    def two_identical_workers(tensor: torch.Tensor) -> None:
        calls.append(tensor.numel())
        tensor.mul_(2.0)

    alone, reduced = make_learner(hand), make_learner(hand)
    batch = random_batch(1)
    alone.update(batch)
    reduced.update(batch, all_reduce=two_identical_workers)
    assert len(calls) == 1     # one call for every gradient
    for net in ('actor', 'critic'):
        for p, q in zip(getattr(alone, net).parameters(), getattr(reduced, net).parameters()):
            torch.testing.assert_close(p.grad, q.grad)  # summed over two, divided by two
            torch.testing.assert_close(p, q)
    count = reduced.obs_norm.count.item()
    episodes = EpisodeBatch(np.ones((2, 11, OBS_DIM)), np.zeros((2, 11, GOAL_DIM)),
                            np.zeros((2, 10, GOAL_DIM)), np.zeros((2, 10, N_ACT)))
    reduced.update_normalizers(episodes, all_reduce=two_identical_workers)
    assert reduced.obs_norm.count.item() == count + 2 * 2 * 10


def test_all_reduce_hook_gives_every_worker_the_mean_of_different_gradients(
        hand: HandPartition) -> None:
    def flat_grads(learner) -> torch.Tensor:
        return torch.cat([p.grad.reshape(-1) for net in (learner.critic, learner.actor)
                          for p in net.parameters()])

    first, second, reduced = make_learner(hand), make_learner(hand), make_learner(hand)
    sent: list[torch.Tensor] = []
    first.update(random_batch(1))
    second.update(random_batch(1, seed=1), all_reduce=lambda flat: sent.append(flat.clone()))
    # The second worker's gradients (and its count of 1) arrive in the first one's all_reduce.
    reduced.update(random_batch(1), all_reduce=lambda flat: flat.add_(sent[0]))
    expected = (flat_grads(first) + flat_grads(second)) / 2
    assert not torch.allclose(flat_grads(first), flat_grads(second))
    torch.testing.assert_close(flat_grads(reduced), expected)


def test_normalizer_statistics_clip_and_eps(hand: HandPartition) -> None:
    learner = make_learner(hand)
    norm = learner.obs_norm
    mean = norm.sum / norm.count
    torch.testing.assert_close(norm.mean, mean.float())
    x = torch.full((1, OBS_DIM), 1e6)
    expected = ((200.0 - norm.mean) / norm.std).clamp(-5.0, 5.0)
    torch.testing.assert_close(norm.normalize(x)[0], expected)
    constant = EpisodeBatch(np.ones((1, 3, OBS_DIM)), np.ones((1, 3, GOAL_DIM)),
                            np.ones((1, 2, GOAL_DIM)), np.zeros((1, 2, N_ACT)))
    fresh = MultiAgentDDPG(learner.layout, small_config())
    fresh.update_normalizers(constant)
    torch.testing.assert_close(fresh.goal_norm.std, torch.full((GOAL_DIM,), 0.01))


# --------------------------------------------------------------------------------------------
# Acting


@pytest.mark.parametrize('scope', ['agent', 'joint'])
def test_act_exploration_is_reproducible_and_drawn_per_scope(hand: HandPartition,
                                                             scope: str) -> None:
    learner = make_learner(hand, 'magcla', noise_eps=0.0, random_eps=0.5, random_scope=scope)
    rng = np.random.default_rng(2)
    obs, goal = rng.normal(size=(64, OBS_DIM)), rng.normal(size=(64, GOAL_DIM))
    prev = np.zeros((64, N_ACT))
    greedy = learner.act(obs, goal, prev, explore=False)
    assert greedy.shape == (64, 20) and greedy.dtype == np.float32
    a = learner.act(obs, goal, prev, explore=True, rng=np.random.default_rng(5))
    b = learner.act(obs, goal, prev, explore=True, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a) <= 1.0)
    is_random = np.stack([np.any(a[:, hand.actuators_of(agent)]
                                 != greedy[:, hand.actuators_of(agent)], 1)
                          for agent in learner.layout.agents], 1)     # (env, agent)
    assert 0.35 < is_random.mean() < 0.65
    mixed = is_random.any(1) & ~is_random.all(1)
    if scope == 'agent':
        assert mixed.mean() > 0.8       # drawn per agent, not per env
    else:
        assert not mixed.any()          # one draw replaces the whole action vector
    single = learner.act(obs[0], goal[0], prev[0], explore=False)
    np.testing.assert_allclose(single, greedy[0], rtol=1e-5, atol=1e-6)
    noisy = make_learner(hand, 'magcla', noise_eps=0.2, random_eps=0.0)
    spread = noisy.act(obs, goal, prev, True, np.random.default_rng(0)) - \
        noisy.act(obs, goal, prev, False)
    unclipped = np.abs(noisy.act(obs, goal, prev, False)) < 0.4
    assert np.std(spread[unclipped]) == pytest.approx(0.2, rel=0.1)


def test_learner_is_deterministic_given_the_seed(hand: HandPartition) -> None:
    a, b = make_learner(hand), make_learner(hand)
    c = make_learner(hand, seed=1)
    for p, q, r in zip(a.actor.parameters(), b.actor.parameters(), c.actor.parameters()):
        assert torch.equal(p, q) and not torch.equal(p, r)
    assert a.update(random_batch(6)) == b.update(random_batch(6))


# --------------------------------------------------------------------------------------------
# Checkpoints and export


def test_state_dict_round_trip_through_weights_only_and_safetensors(
        hand: HandPartition, tmp_path: pathlib.Path) -> None:
    learner = make_learner(hand, 'magcla')
    for step in range(2):
        learner.update(random_batch(1, seed=step))
    learner.update_targets()
    state = learner.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    torch.save(state, tmp_path / 'ckpt.pt')
    safetensors.torch.save_file(state, tmp_path / 'ckpt.safetensors')
    for loaded in (torch.load(tmp_path / 'ckpt.pt', weights_only=True),
                   safetensors.torch.load_file(tmp_path / 'ckpt.safetensors')):
        restored = make_learner(hand, 'magcla', seed=7)
        restored.load_state_dict(loaded)
        rng = np.random.default_rng(3)
        obs, goal = rng.normal(size=(5, OBS_DIM)), rng.normal(size=(5, GOAL_DIM))
        prev = rng.uniform(-1, 1, (5, N_ACT))
        np.testing.assert_array_equal(restored.act(obs, goal, prev, False),
                                      learner.act(obs, goal, prev, False))
        assert restored.n_updates == 2
        # Optimizer moments and targets came along: the next update is identical too.
        twin = make_learner(hand, 'magcla', seed=9)
        twin.load_state_dict(state)
        assert restored.update(random_batch(1, seed=5)) == twin.update(random_batch(1, seed=5))
    with pytest.raises(ValueError, match='dims'):
        make_learner(hand, 'maddpg').load_state_dict(state)


@pytest.mark.parametrize('algo, precision', [('magcla', 'fp32'), ('maddpg', 'fp32'),
                                             ('ddpg', 'fp32'), ('magcla', 'bf16')])
def test_sliced_agent_actor_computes_what_the_stacked_actor_computes(
        hand: HandPartition, algo: str, precision: str) -> None:
    learner = make_learner(hand, algo, precision=precision)
    rng = np.random.default_rng(4)
    obs = rng.normal(size=(16, OBS_DIM)).astype(np.float32) * 3
    goal = rng.normal(size=(16, GOAL_DIM)).astype(np.float32)
    prev = rng.uniform(-1, 1, (16, N_ACT)).astype(np.float32)
    full = learner.act(obs, goal, prev, explore=False)
    norms = learner.normalizer_tensors()

    def normalize(x, mean, std):
        x = torch.as_tensor(x).clamp(-norms['clip_obs'], norms['clip_obs'])
        return ((x - mean) / std).clamp(-norms['norm_clip'], norms['norm_clip'])

    for agent in learner.layout.agents:
        tensors = learner.agent_actor_tensors(agent)
        observed = learner.layout.observed_actuators(agent)
        x = torch.cat([normalize(obs, norms['obs_mean'], norms['obs_std']),
                       normalize(goal, norms['goal_mean'], norms['goal_std']),
                       torch.as_tensor(prev[:, observed])], 1)
        assert tensors['layer0.weight'].shape[1] == OBS_DIM + GOAL_DIM + len(observed)
        own = learner.layout.partition.actuators_of(agent)
        assert tensors[f'layer{len(tensors) // 2 - 1}.weight'].shape[0] == len(own)
        np.testing.assert_allclose(actor_from_tensors(tensors, x).numpy(), full[:, own],
                                   rtol=1e-6, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Precision and devices


def test_bf16_update_runs_and_fp32_is_the_reference(hand: HandPartition) -> None:
    bf16 = make_learner(hand, 'magcla', precision='bf16')
    fp32 = make_learner(hand, 'magcla')
    assert bf16.amp_dtype == torch.bfloat16 and fp32.amp_dtype is None
    batch = random_batch(6)
    a, b = bf16.update(batch), fp32.update(batch)
    assert all(np.isfinite(v) for v in a.values())
    assert a['losses/critic'] == pytest.approx(b['losses/critic'], rel=0.1)
    assert bf16.actor.weights[0].dtype == torch.float32   # fp32 master weights
    auto = resolve_precision('auto', 'cpu')
    assert auto == (torch.bfloat16 if cpu_has_amx() else None)


@pytest.mark.parametrize('capability, flags, amx', [
    ('AVX2', 'flags\t: fpu sse avx2 fma', False),
    ('AVX512', 'flags\t: avx512f avx512_bf16', False),     # bf16 instructions, no AMX tiles
    ('AVX512', 'flags\t: avx512f amx_bf16 amx_tile', True),  # torch built without AMX kernels
    ('AMX_BF16', '', True)])                                # no /proc/cpuinfo
def test_auto_precision_is_bf16_only_with_amx(monkeypatch: pytest.MonkeyPatch, capability: str,
                                              flags: str, amx: bool) -> None:
    from magcla_ros.core.learning import torch_settings

    monkeypatch.setattr(torch.backends.cpu, 'get_cpu_capability', lambda: capability)
    monkeypatch.setattr(torch_settings, '_cpuinfo', lambda: flags)
    cpu_has_amx.cache_clear()
    try:
        assert cpu_has_amx() is amx
        assert resolve_precision('auto', 'cpu') == (torch.bfloat16 if amx else None)
    finally:
        cpu_has_amx.cache_clear()  # the real CPU's answer for the other tests


ZEN1_CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 23
model\t\t: 1
model name\t: AMD EPYC
flags\t\t: fpu avx2

processor\t: 1
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 17
model name\t: Other
"""


@pytest.mark.parametrize('cpuinfo, expected', [
    (ZEN1_CPUINFO, 'AMD EPYC (cpu family 23, model 1)'),     # the first processor's block
    ('model name\t: Some CPU\n', 'Some CPU'),                 # no numbers: the name alone
    ('cpu family\t: 6\nmodel\t: 143\nmodel name\t: Xeon\n', 'Xeon (cpu family 6, model 143)')])
def test_cpu_model_names_the_generation(monkeypatch: pytest.MonkeyPatch, cpuinfo: str,
                                        expected: str) -> None:
    from magcla_ros.core.learning import torch_settings

    monkeypatch.setattr(torch_settings, '_cpuinfo', lambda: cpuinfo)
    assert torch_settings.cpu_model() == expected


@pytest.mark.parametrize('processor, machine, expected', [
    ('Intel64 Family 6', 'x86_64', 'Intel64 Family 6'),  # what platform says of the CPU
    ('', 'aarch64', 'aarch64'),                          # Linux often says nothing: the machine
])
def test_cpu_model_without_cpuinfo_falls_back_to_platform(
        monkeypatch: pytest.MonkeyPatch, processor: str, machine: str, expected: str) -> None:
    import platform

    from magcla_ros.core.learning import torch_settings

    monkeypatch.setattr(torch_settings, '_cpuinfo', lambda: '')
    monkeypatch.setattr(platform, 'processor', lambda: processor)
    monkeypatch.setattr(platform, 'machine', lambda: machine)
    assert torch_settings.cpu_model() == expected


@pytest.mark.parametrize('groups', [1, 6])
def test_bf16_losses_and_gradients_agree_with_fp32_on_the_same_batch(
        hand: HandPartition, groups: int) -> None:
    """bf16 hidden layers change the losses by far less than one update does.

    Documented tolerance, hand-sized networks (3 x 256, batch 256): critic losses within 0.1 %
    (measured <= 0.007 %), actor losses within 1e-3 absolute (measured <= 1.2e-4 on losses of
    0.03-0.1), actor gradients with cosine similarity > 0.999.
    """
    fp32 = make_learner(hand, 'magcla', hidden_sizes=(256, 256, 256))
    bf16 = make_learner(hand, 'magcla', hidden_sizes=(256, 256, 256), precision='bf16')
    batch = random_batch(groups, seed=3, batch=256)
    critic_32, actor_32, _ = fp32._losses(batch)
    critic_16, actor_16, _ = bf16._losses(batch)
    assert not torch.equal(critic_16, critic_32)    # bf16 really ran
    torch.testing.assert_close(critic_16, critic_32, rtol=1e-3, atol=0.0)
    torch.testing.assert_close(actor_16, actor_32, rtol=0.0, atol=1e-3)
    grads = [torch.cat([g.flatten() for g in torch.autograd.grad(
        losses.sum(), list(learner.actor.parameters()))])
        for losses, learner in ((actor_32, fp32), (actor_16, bf16))]
    assert torch.nn.functional.cosine_similarity(*grads, 0) > 0.999


def test_bf16_target_copies_follow_every_change_of_the_targets(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla', precision='bf16')
    batch = random_batch(1)
    learner.update(batch)
    learner._losses(batch)                  # casts the targets
    learner.update_targets()                # polyak moves them
    fresh = make_learner(hand, 'magcla', precision='bf16', seed=5)
    fresh.load_state_dict(learner.state_dict())
    for ours, theirs in zip(learner._losses(batch), fresh._losses(batch)):
        torch.testing.assert_close(ours, theirs, rtol=0, atol=0)
    with torch.no_grad():                   # any in-place change, not only polyak
        learner.target_critic.biases[-1].add_(1.0)
    assert not torch.equal(learner._losses(batch)[0], fresh._losses(batch)[0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason='needs a CUDA device')
def test_cuda_learner_updates_and_acts(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla', device='cuda', precision='auto')
    assert learner.actor.weights[0].is_cuda
    stats = learner.update(random_batch(6))
    assert np.isfinite(stats['losses/critic'])
    learner.update_targets()
    actions = learner.act(np.zeros((3, OBS_DIM)), np.zeros((3, GOAL_DIM)),
                          np.zeros((3, N_ACT)), True, np.random.default_rng(0))
    assert actions.shape == (3, 20)
    restored = make_learner(hand, 'magcla')  # on the CPU
    restored.load_state_dict(learner.state_dict())
    obs, goal = np.random.default_rng(1).normal(size=(2, 3, OBS_DIM)), np.zeros((3, GOAL_DIM))
    on_gpu, on_cpu = (net.act(obs[0], goal, np.zeros((3, N_ACT)), False, None)
                      for net in (learner, restored))
    np.testing.assert_allclose(on_cpu, on_gpu, atol=1e-4)  # the same actor, moved


# --------------------------------------------------------------------------------------------
# TrainConfig


def test_train_presets_load() -> None:
    paper = load_train_config()
    assert paper == TrainConfig()       # the yaml defaults are the dataclass defaults
    assert (paper.hidden_sizes, paper.batch_size, paper.polyak, paper.replay_k) == \
        ((256, 256, 256), 256, 0.95, 4)
    four = load_train_config('paper-4w')
    assert four.total_batch_size == 1024 and four.total_episodes_per_cycle == 8
    smoke = load_train_config('smoke', {'algo': 'ddpg', 'replay': 'her'})
    assert smoke.epochs == 1 and smoke.algo == 'ddpg' and smoke.replay == 'her'
    short = load_train_config('short')
    assert short.epochs * short.cycles_per_epoch < paper.epochs * paper.cycles_per_epoch
    assert paper.discount(100) == pytest.approx(0.99)


@pytest.mark.parametrize('overrides, key', [
    ({'algo': 'td3'}, 'algo'), ({'replay': 'per'}, 'replay'), ({'precision': 'fp8'}, 'precision'),
    ({'polyak': 1.5}, 'polyak'), ({'batch_size': 0}, 'batch_size'),
    ({'grad_clip': -1.0}, 'grad_clip'), ({'device': 'tpu'}, 'device'),
    ({'hidden_sizes': [256, 0]}, 'hidden_sizes'), ({'gamma': 1.0}, 'gamma'),
    ({'epoch': 3}, 'epoch'), ({'seed': -1}, 'seed'), ({'seed': 2 ** 64}, 'seed'),
])
def test_bad_train_values_name_the_key(overrides: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        load_train_config('smoke', overrides)


def test_validate_names_the_key_and_unknown_presets_are_errors() -> None:
    with pytest.raises(ConfigError, match='^algo:'):
        TrainConfig(algo='td3').validate()
    with pytest.raises(ConfigError, match='random_eps'):
        TrainConfig(random_eps=2.0).validate()
    with pytest.raises(ConfigError, match='unknown preset.*smoke'):
        load_train_config('fast')
