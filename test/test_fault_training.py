"""Fault-aware training: the fault draw, the disabled mask in replay and learner, bags, eval."""
from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np
import pytest
import torch

from magcla_ros.core.env.hand import build_partition, HandPartition, load_yaml
from magcla_ros.core.env.toy_task import compute_reward, make_toy_partition
from magcla_ros.core.evaluation import evaluate
from magcla_ros.core.files.config import ConfigError
from magcla_ros.core.learning import faults
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.replay import EpisodeBatch, EpisodeReplayBuffer, HindsightSampler
from magcla_ros.core.learning.train_config import load_train_config
from test_learner import (BATCH, GOAL_DIM, HAND_ACTUATORS, make_learner, N_ACT, OBS_DIM,
                          random_batch)

FINGERS = ('thumb', 'index', 'middle', 'ring', 'little')


@pytest.fixture(scope='module')
def hand() -> HandPartition:
    return build_partition(HAND_ACTUATORS, np.tile([-1.0, 1.0], (N_ACT, 1)),
                           load_yaml('hand.yaml'))


# --------------------------------------------------------------------------------------------
# Configuration


def test_config_defaults_off_and_validates_rate_and_agents() -> None:
    config = load_train_config('paper')
    assert config.train_faults == 0.0 and config.train_fault_agents == 'fingers'
    chosen = load_train_config('smoke', {'train_faults': 0.5, 'train_fault_agents': 'all'})
    assert chosen.train_faults == 0.5 and chosen.train_fault_agents == 'all'
    for bad, key in (({'train_faults': 1.5}, 'train_faults'),
                     ({'train_faults': -0.1}, 'train_faults'),
                     ({'train_fault_agents': 'thumb;index'}, 'train_fault_agents'),
                     ({'train_fault_agents': ''}, 'train_fault_agents')):
        with pytest.raises(ConfigError, match=key):
            load_train_config('smoke', bad)


def test_fault_candidates_fingers_all_or_a_list(hand: HandPartition) -> None:
    assert faults.fault_candidates('fingers', hand) == FINGERS
    assert faults.fault_candidates('all', hand) == ('wrist', *FINGERS)
    # A list comes back in partition order, whatever order it was written in.
    assert faults.fault_candidates(' Little, thumb ', hand) == ('thumb', 'little')
    with pytest.raises(ValueError, match='pinky'):
        faults.fault_candidates('thumb,pinky', hand)
    assert faults.fault_candidates('fingers', make_toy_partition()) == ('a', 'b', 'c')


# --------------------------------------------------------------------------------------------
# The fault draw


def test_fault_draw_rate_agents_and_from_step() -> None:
    rng = np.random.default_rng(0)
    drawn = faults.draw_episode_faults(rng, 20_000, 100, 0.3, FINGERS)
    agents = np.array([a or 'none' for a in drawn.agents])
    faulted = agents != 'none'
    # Binomial(20000, 0.3): std 0.0032, so 0.3 +- 0.015 is a 4.6-sigma band.
    assert abs(faulted.mean() - 0.3) < 0.015
    counts = {a: int((agents == a).sum()) for a in FINGERS}
    assert set(agents[faulted]) == set(FINGERS)       # the wrist only when asked for
    assert all(abs(c / faulted.sum() - 0.2) < 0.025 for c in counts.values()), counts
    steps = drawn.from_steps[faulted]
    assert steps.min() == 0 and steps.max() == 99     # every step of the episode, uniform
    assert abs(steps.mean() - 49.5) < 1.5
    assert (drawn.from_steps[~faulted] == 100).all()
    assert faults.draw_episode_faults(rng, 50, 100, 0.0, FINGERS).agents == (None,) * 50
    assert None not in faults.draw_episode_faults(rng, 50, 100, 1.0, FINGERS).agents
    with pytest.raises(ValueError, match='rate'):
        faults.draw_episode_faults(rng, 5, 100, 1.2, FINGERS)


def test_a_last_start_bounds_the_first_disabled_step_and_zero_is_the_papers_test() -> None:
    drawn = faults.draw_episode_faults(np.random.default_rng(1), 20_000, 100, 1.0, FINGERS,
                                       last_start=30)
    assert drawn.from_steps.min() == 0 and drawn.from_steps.max() == 30
    assert abs(drawn.from_steps.mean() - 15.0) < 0.5   # uniform on 0..30: std 0.06 here
    from_zero = faults.draw_episode_faults(np.random.default_rng(1), 50, 100, 0.5, FINGERS,
                                           last_start=0)
    faulted = np.array([a is not None for a in from_zero.agents])
    assert (from_zero.from_steps[faulted] == 0).all()
    assert (from_zero.disabled(FINGERS)[faulted].any(axis=2)).all()  # disabled at every step
    # The default draws exactly what it drew before the option existed.
    old = faults.draw_episode_faults(np.random.default_rng(2), 64, 100, 0.5, FINGERS)
    new = faults.draw_episode_faults(np.random.default_rng(2), 64, 100, 0.5, FINGERS, None)
    assert old.agents == new.agents and np.array_equal(old.from_steps, new.from_steps)
    with pytest.raises(ValueError, match='last fault start'):
        faults.draw_episode_faults(np.random.default_rng(1), 5, 100, 0.5, FINGERS, 100)
    with pytest.raises(ConfigError, match='train_fault_last_start'):
        load_train_config('smoke', {'train_fault_last_start': -1})


def test_fault_draw_is_seeded_per_cycle_on_its_own_stream() -> None:
    def draw(*key: int) -> faults.EpisodeFaults:
        return faults.training_faults(*key, n_episodes=8, horizon=100, rate=0.5,
                                      candidates=FINGERS)

    same, again = draw(3, 0, 7, 2), draw(3, 0, 7, 2)
    assert same.agents == again.agents and np.array_equal(same.from_steps, again.from_steps)
    others = [draw(4, 0, 7, 2), draw(3, 1, 7, 2), draw(3, 0, 8, 2), draw(3, 0, 7, 3)]
    assert all((o.agents, o.from_steps.tolist()) != (same.agents, same.from_steps.tolist())
               for o in others)
    # Its own stream: not the cycle's env seeds, and no other generator is drawn from.
    state = np.random.SeedSequence((3, 0, 7, 2, faults.FAULT_STREAM)).generate_state(1)
    assert state[0] not in evaluate.training_seeds(3, 0, 7, 2, 8)
    explore = np.random.default_rng(1)
    before = explore.bit_generator.state
    draw(3, 0, 7, 2)
    assert explore.bit_generator.state == before


def test_executed_actions_are_the_open_pose_from_the_fault_step(hand: HandPartition) -> None:
    schedule = faults.EpisodeFaults(('thumb', None, 'wrist'), np.array([3, 6, 0]), 6)
    rng = np.random.default_rng(0)
    asked = rng.uniform(-1, 1, (6, 3, N_ACT)).astype(np.float32)
    executed = np.stack([schedule.executed(hand, asked[t], t) for t in range(6)])
    assert executed.dtype == np.float32
    thumb, wrist = hand.actuators_of('thumb'), hand.actuators_of('wrist')
    open_pose = hand.open_action.astype(np.float32)
    # Episode 0: healthy before step 3, thumb open from it on, the rest as asked.
    assert np.array_equal(executed[:3, 0], asked[:3, 0])
    assert np.array_equal(executed[3:, 0][:, thumb], np.tile(open_pose[thumb], (3, 1)))
    others = np.setdiff1d(np.arange(N_ACT), thumb)
    assert np.array_equal(executed[3:, 0][:, others], asked[3:, 0][:, others])
    assert np.array_equal(executed[:, 1], asked[:, 1])
    assert np.array_equal(executed[:, 2][:, wrist], np.tile(open_pose[wrist], (6, 1)))
    # The one override implementation: what the evaluator's malfunction test executes.
    for t in range(6):
        assert np.array_equal(executed[t, 0], hand.apply_faults(
            asked[t, 0], schedule.faults_at(0, t)).astype(np.float32))
    mask = schedule.disabled(hand.agents)
    assert mask.shape == (3, 6, 6) and mask.sum() == 3 + 6
    assert mask[0, 3:, hand.agents.index('thumb')].all() and not mask[0, :3].any()
    assert not mask[1].any() and mask[2, :, hand.agents.index('wrist')].all()
    assert schedule.rows(4, 1, 0, [10, 11, 12]) == [
        {'epoch': 4, 'cycle': 1, 'rank': 0, 'episode': 0, 'env_seed': 10, 'agent': 'thumb',
         'from_step': 3},
        {'epoch': 4, 'cycle': 1, 'rank': 0, 'episode': 2, 'env_seed': 12, 'agent': 'wrist',
         'from_step': 0}]


# --------------------------------------------------------------------------------------------
# Replay: the mask is stored and sampled; without one nothing changes


def episodes(n: int, horizon: int, seed: int, disabled: np.ndarray | None = None
             ) -> EpisodeBatch:
    rng = np.random.default_rng(seed)
    return EpisodeBatch(rng.normal(size=(n, horizon + 1, 4)),
                        rng.normal(size=(n, horizon + 1, 2)),
                        rng.normal(size=(n, horizon, 2)),
                        rng.uniform(-1, 1, (n, horizon, 6)), disabled)


def test_replay_without_masks_keeps_its_layout_and_draws() -> None:
    plain = EpisodeReplayBuffer(200, 5, 4, 2, 6)
    plain.store(episodes(3, 5, 0))
    assert plain.disabled is None and set(plain.state_dict()) == {
        'obs', 'achieved_goal', 'desired_goal', 'actions', 'position'}
    sampler = HindsightSampler(compute_reward, 4, synchronized=True, n_agents=3)
    batch = sampler.sample(plain, 16, np.random.default_rng(1))
    assert batch.disabled is None and batch.next_disabled is None


@pytest.mark.parametrize('synchronized', [True, False])
def test_replay_stores_and_samples_the_disabled_mask(synchronized: bool) -> None:
    horizon = 5
    mask = np.zeros((2, horizon, 3), dtype=bool)
    mask[0, 2:, 1] = True           # b disabled from step 2 of episode 0
    healthy, faulted = episodes(2, horizon, 0), episodes(2, horizon, 1, mask)
    masked = EpisodeReplayBuffer(200, horizon, 4, 2, 6)
    plain = EpisodeReplayBuffer(200, horizon, 4, 2, 6)
    for buffer in (masked, plain):
        buffer.store(healthy)
    masked.store(faulted)
    plain.store(dataclasses.replace(faulted, disabled=None))
    assert masked.disabled.shape == (masked.capacity, horizon, 3)
    assert not masked.disabled[:2].any() and np.array_equal(masked.disabled[2:4], mask)
    sampler = HindsightSampler(compute_reward, 4, synchronized=synchronized, n_agents=3)
    got = sampler.sample(masked, 64, np.random.default_rng(5))
    want = sampler.sample(plain, 64, np.random.default_rng(5))
    # HER / SHER relabel as usual: the same draws, goals and rewards, plus the mask.
    for name in ('obs', 'goal', 'actions', 'prev_actions', 'next_obs', 'rewards', 'episode',
                 't', 'future_t', 'relabelled'):
        assert np.array_equal(getattr(got, name), getattr(want, name)), name
    assert np.array_equal(got.disabled, masked.disabled[got.episode, got.t])
    next_t = np.minimum(got.t + 1, horizon - 1)
    assert np.array_equal(got.next_disabled, masked.disabled[got.episode, next_t])
    assert got.disabled.shape == (1 if synchronized else 3, 64, 3) and got.disabled.any()
    # A checkpoint round trip keeps the mask; a buffer restored without one has none.
    restored = EpisodeReplayBuffer(200, horizon, 4, 2, 6)
    restored.load_state_dict(masked.state_dict())
    assert np.array_equal(restored.disabled[:4], masked.disabled[:4])
    restored.load_state_dict(plain.state_dict())
    assert restored.disabled is None
    with pytest.raises(ValueError, match='disabled'):
        EpisodeBatch(healthy.obs, healthy.achieved_goal, healthy.desired_goal,
                     healthy.actions, np.zeros((2, horizon + 1, 3)))


# --------------------------------------------------------------------------------------------
# Learner: no gradient where an agent was disabled, nothing else changes


def with_mask(batch, disabled: np.ndarray, next_disabled: np.ndarray | None = None):
    return batch._replace(disabled=disabled,
                          next_disabled=disabled if next_disabled is None else next_disabled)


def agent_actor_grads(learner: MultiAgentDDPG, batch) -> list[torch.Tensor]:
    _, actor_losses, _ = learner._losses(batch)
    params = list(learner.actor.parameters())
    grads = torch.autograd.grad(actor_losses.sum(), params)
    return [torch.cat([g[i].flatten() for g in grads]) for i in range(learner.layout.n_agents)]


@pytest.mark.parametrize('groups', [1, 6])
def test_disabled_agents_actor_gets_no_gradient_from_those_samples(
        hand: HandPartition, groups: int) -> None:
    learner = make_learner(hand, 'magcla')
    batch = random_batch(groups)
    thumb = learner.layout.agent_index('thumb')
    disabled = np.zeros((groups, BATCH, 6), dtype=bool)
    disabled[..., :BATCH // 2, thumb] = True         # thumb disabled in the first half
    masked = agent_actor_grads(learner, with_mask(batch, disabled))
    plain = agent_actor_grads(learner, batch)
    # The other agents' actors: exactly the gradient without a mask.
    for i in range(6):
        if i != thumb:
            assert torch.equal(masked[i], plain[i]), learner.layout.agents[i]
    # The thumb's: only the samples where it acted, each weighted as before (mean over B).
    kept = batch._replace(**{name: getattr(batch, name)[:, BATCH // 2:]
                             for name in batch._fields if getattr(batch, name) is not None})
    expected = agent_actor_grads(learner, kept)[thumb] * 0.5
    torch.testing.assert_close(masked[thumb], expected, rtol=1e-5, atol=1e-7)
    assert not torch.allclose(masked[thumb], plain[thumb])
    # Disabled in every sample: not moved at all.
    everywhere = np.zeros_like(disabled)
    everywhere[..., thumb] = True
    assert torch.count_nonzero(agent_actor_grads(learner, with_mask(batch, everywhere))[thumb]) \
        == 0


def test_an_all_healthy_mask_changes_no_loss(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla')
    batch = random_batch(1)
    healthy = with_mask(batch, np.zeros((1, BATCH, 6), dtype=bool))
    for got, want in zip(learner._losses(healthy), learner._losses(batch)):
        torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_ddpg_single_agent_is_masked_per_actuator(hand: HandPartition) -> None:
    learner = make_learner(hand, 'ddpg')
    batch = random_batch(1)
    disabled = np.zeros((1, BATCH, 6), dtype=bool)
    disabled[..., hand.agents.index('thumb')] = True
    _, actor_losses, _ = learner._losses(with_mask(batch, disabled))
    weight, bias = learner.actor.layer_tensors()[-1]
    grad_w, grad_b = torch.autograd.grad(actor_losses.sum(), [weight, bias])
    thumb = hand.actuators_of('thumb')     # DDPG's output slot k is actuator k
    others = np.setdiff1d(np.arange(N_ACT), thumb)
    assert torch.count_nonzero(grad_w[0][:, thumb]) == 0
    assert torch.count_nonzero(grad_b[0, 0, thumb]) == 0
    assert torch.count_nonzero(grad_w[0][:, others]) > 0


def test_critic_target_holds_an_agent_disabled_next_step_open(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla')
    batch = random_batch(1)
    thumb = learner.layout.agent_index('thumb')
    next_disabled = np.zeros((1, BATCH, 6), dtype=bool)
    next_disabled[..., thumb] = True
    masked = with_mask(batch, np.zeros_like(next_disabled), next_disabled)
    before_masked, before_plain = learner._losses(masked)[0], learner._losses(batch)[0]
    with torch.no_grad():   # the thumb's target actor changes what it would do next
        learner.target_actor.biases[-1][thumb].add_(0.7)
    # Held open, its target output does not count; without the mask it does.
    torch.testing.assert_close(learner._losses(masked)[0], before_masked, rtol=0, atol=0)
    assert not torch.allclose(learner._losses(batch)[0], before_plain)
    assert not torch.allclose(before_masked, before_plain)


def critic_and_actor_grads(learner: MultiAgentDDPG, batch) -> tuple[list[torch.Tensor], ...]:
    """Per agent, its critic's and its actor's gradient on ``batch`` (flattened)."""
    critic_losses, actor_losses, _ = learner._losses(batch)
    per_agent = []
    for losses, net in ((critic_losses, learner.critic), (actor_losses, learner.actor)):
        grads = torch.autograd.grad(losses.sum(), list(net.parameters()))
        per_agent.append([torch.cat([g[i].flatten() for g in grads])
                          for i in range(learner.layout.n_agents)])
    return tuple(per_agent)


def rows_of(batch, rows: slice):
    """The samples ``rows`` of every group of ``batch``."""
    return batch._replace(**{name: getattr(batch, name)[:, rows]
                             for name in batch._fields if getattr(batch, name) is not None})


@pytest.mark.parametrize('groups', [1, 6])
@pytest.mark.parametrize('learners', ['critics', 'actors'])
def test_fault_learners_keeps_the_other_networks_off_touched_transitions(
        hand: HandPartition, groups: int, learners: str) -> None:
    learner = make_learner(hand, 'magcla', fault_learners=learners)
    everyone = make_learner(hand, 'magcla')
    batch = random_batch(groups)
    thumb = learner.layout.agent_index('thumb')
    # The thumb held open at t in the first quarter, at t + 1 only in the second: a fault
    # touches the first half; the second half is healthy.
    disabled, next_disabled = (np.zeros((groups, BATCH, 6), dtype=bool) for _ in range(2))
    disabled[:, :BATCH // 4, thumb] = next_disabled[:, :BATCH // 2, thumb] = True
    masked = with_mask(batch, disabled, next_disabled)
    critic, actor = critic_and_actor_grads(learner, masked)
    critic_all, actor_all = critic_and_actor_grads(everyone, masked)
    healthy = rows_of(masked, slice(BATCH // 2, None))
    critic_healthy, actor_healthy = critic_and_actor_grads(everyone, healthy)
    # The restricted networks: only the untouched half, each sample weighed as before.
    restricted, restricted_healthy, free, free_all = (
        (actor, actor_healthy, critic, critic_all) if learners == 'critics'
        else (critic, critic_healthy, actor, actor_all))
    for i in range(6):
        torch.testing.assert_close(restricted[i], restricted_healthy[i] * 0.5, rtol=1e-5,
                                   atol=1e-7)
        # The others learn from every transition, as with the default.
        assert torch.equal(free[i], free_all[i]), learner.layout.agents[i]
    # So the restricted ones differ from the default's.
    restricted_all = actor_all if learners == 'critics' else critic_all
    assert not torch.allclose(restricted[0], restricted_all[0])
    # A batch without a fault, or without a mask, is trained exactly as by the default.
    for plain in (batch, with_mask(batch, np.zeros_like(disabled))):
        for got, want in zip(learner._losses(plain), everyone._losses(plain)):
            torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_fault_learners_is_validated_and_defaults_to_all() -> None:
    assert load_train_config('paper').fault_learners == 'all'
    assert load_train_config('smoke', {'fault_learners': 'critics'}).fault_learners == 'critics'
    with pytest.raises(ConfigError, match='fault_learners'):
        load_train_config('smoke', {'fault_learners': 'nobody'})


@pytest.mark.parametrize('groups', [1, 6])
def test_the_anchor_pulls_each_actor_towards_its_frozen_copy_on_untouched_transitions(
        hand: HandPartition, groups: int) -> None:
    learner = make_learner(hand, 'magcla', anchor_l2=2.0)
    plain = make_learner(hand, 'magcla')
    batch = random_batch(groups)
    learner.set_anchor()
    # At the anchor the term and its gradient are zero: the update is the plain one.
    for got, want in zip(learner._losses(batch), plain._losses(batch)):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    with torch.no_grad():                      # the actors move away from their anchor
        for net in (learner.actor, plain.actor):
            net.biases[-1].add_(0.3)
    thumb = learner.layout.agent_index('thumb')
    disabled = np.zeros((groups, BATCH, 6), dtype=bool)
    disabled[:, :BATCH // 2, thumb] = True     # a fault touches the first half
    for masked in (batch, with_mask(batch, disabled)):
        got, want = learner._losses(masked)[1], plain._losses(masked)[1]
        # By hand: per agent its own valid slots, only untouched samples, / (B * its size).
        moved = learner.actor(learner._actor_input(learner._obs_goal(
            learner._tensor(masked.obs), learner._tensor(masked.goal)),
            learner._tensor(masked.prev_actions)))
        anchored = learner.anchor_actor(learner._actor_input(learner._obs_goal(
            learner._tensor(masked.obs), learner._tensor(masked.goal)),
            learner._tensor(masked.prev_actions)))
        drift = (moved - anchored).pow(2) * learner._valid
        if masked.disabled is not None:
            drift[:, :BATCH // 2] = 0
        expected = 2.0 * drift.sum((1, 2)) / (BATCH * learner._action_sizes)
        torch.testing.assert_close(got - want, expected.detach(), rtol=1e-4, atol=1e-6)
        assert (got > want).all()


def test_the_anchor_needs_one_and_is_kept_by_the_learner_state(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla', anchor_l2=1.0)
    with pytest.raises(ConfigError, match='--init-from'):
        learner._losses(random_batch(1))
    learner.set_anchor()
    with torch.no_grad():
        learner.actor.biases[-1].add_(0.3)
    state = learner.state_dict()
    assert 'anchor_actor.0.weight' in state
    copy = make_learner(hand, 'magcla', anchor_l2=1.0)
    copy.load_state_dict(state)
    for got, want in zip(copy._losses(random_batch(1)), learner._losses(random_batch(1))):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    # A state without an anchor leaves none behind.
    copy.load_state_dict(make_learner(hand, 'magcla').state_dict())
    assert copy.anchor_actor is None
    with pytest.raises(ConfigError, match='anchor_l2'):
        load_train_config('smoke', {'anchor_l2': -1.0})


def test_a_mask_of_the_wrong_width_is_refused(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla')
    bad = with_mask(random_batch(1), np.zeros((1, BATCH, 3), dtype=bool))
    with pytest.raises(ValueError, match='disabled mask'):
        learner.update(bad)


# --------------------------------------------------------------------------------------------
# Evaluator: malfunctions from a step on


def test_malfunction_at_breaks_the_finger_mid_episode(tmp_path: pathlib.Path) -> None:
    from test_evaluate import export_untrained

    model = export_untrained(tmp_path / 'model', 'toy')
    from magcla_ros.core.learning.policy import load_policy

    policy, env = load_policy(model), evaluate.make_single_env('toy')
    success = evaluate.success_function('toy')
    seed = evaluate.test_seeds(1)[0]
    late = evaluate.run_trial(policy, env, seed, evaluate.faults_from({'b'}, 7), 20, success,
                              record=True)
    healthy = evaluate.run_trial(policy, env, seed, (), 20, success, record=True)
    whole = evaluate.run_trial(policy, env, seed, {'b'}, 20, success, record=True)
    b = env.partition.actuators_of('b')
    assert np.array_equal(late.executed_actions[:7], healthy.executed_actions[:7])
    assert np.array_equal(late.executed_actions[7:, b],
                          np.tile(env.partition.open_action[b], (13, 1)).astype(np.float32))
    assert not np.array_equal(late.executed_actions[7:], whole.executed_actions[7:])
    result = evaluate.evaluate_model(model, trials=3, malfunctions='b', malfunction_at=7)
    assert result['malfunction_at'] == 7
    assert evaluate.evaluate_model(model, trials=3, malfunctions='b')['malfunction_at'] == 0
    assert '(faults from step 7)' in evaluate.table_markdown([result])
    with pytest.raises(ValueError, match='malfunction step'):
        evaluate.evaluate_model(model, trials=3, malfunction_at=20)


def test_eval_command_takes_malfunction_at(tmp_path: pathlib.Path) -> None:
    from magcla_ros.cli import main as magcla
    from test_evaluate import export_untrained

    model = export_untrained(tmp_path / 'model', 'toy')
    out = tmp_path / 'eval.json'
    assert magcla(['eval', str(model), '--trials', '2', '--malfunction', 'a',
                   '--malfunction-at', '5', '--json', str(out), '--no-progress']) == 0
    assert json.loads(out.read_text())['malfunction_at'] == 5
    assert magcla(['eval', str(model), '--trials', '2', '--malfunction-at', '-1',
                   '--no-progress']) == 2


# --------------------------------------------------------------------------------------------
# Bags: the fault state recorded per step gives the mask


@pytest.fixture(scope='module')
def hand_env():
    from magcla_ros.core.env.hand_env import HandEnv
    from magcla_ros.core.env.observation import HandNames

    env = HandEnv('block')
    return env, HandNames.from_model(env.model).joints


def test_bags_with_faults_give_the_disabled_mask(tmp_path: pathlib.Path, hand_env) -> None:
    from magcla_ros.bag.episodes import read_episodes
    from test_bag_episodes import rollout, write_bag

    env, joints = hand_env
    runs = [rollout(env, 21), rollout(env, 22, fault_from=40, fault='ring')]
    write_bag(tmp_path / 'faulted.mcap', runs, joints).close()
    batch, report = read_episodes([tmp_path / 'faulted.mcap'])
    assert report.skipped == [] and batch.disabled is not None
    ring = env.partition.agents.index('ring')
    assert batch.disabled.shape == (2, 100, 6)
    assert not batch.disabled[0].any() and not batch.disabled[1, :40].any()
    assert batch.disabled[1, 40:, ring].all() and batch.disabled[1].sum() == 60
    # The executed ring actions there are the open pose (the bag's effective actions).
    held = env.partition.actuators_of('ring')
    assert np.array_equal(batch.actions[1, 40:][:, held],
                          np.tile(env.partition.open_action[held], (60, 1)).astype(np.float32))
    # Healthy bags give no mask at all: training on them is what it was before masks.
    write_bag(tmp_path / 'healthy.mcap', runs[:1], joints).close()
    healthy, _ = read_episodes([tmp_path / 'healthy.mcap'])
    assert healthy.disabled is None


def test_a_bag_whose_faulted_finger_was_not_held_open_is_skipped(
        tmp_path: pathlib.Path, hand_env) -> None:
    from magcla_ros.bag.episodes import read_episodes
    from test_bag_episodes import rollout, write_bag

    env, joints = hand_env
    run = rollout(env, 23)
    # The status claims the thumb was disabled from step 50, the actions say otherwise.
    run.faults[50:] = [frozenset({'thumb'})] * (len(run.faults) - 50)
    write_bag(tmp_path / 'lying.mcap', [run], joints).close()
    batch, report = read_episodes([tmp_path / 'lying.mcap'])
    assert batch.n_episodes == 0
    assert 'step 50: thumb is disabled but its executed action is not the open pose' in \
        report.skipped[0].skipped


def test_layouts_list_the_partitions_agents_for_the_mask(hand: HandPartition) -> None:
    ddpg = ObservationLayout(hand, 'ddpg', OBS_DIM, GOAL_DIM)
    assert ddpg.agents == ('all',) and ddpg.fault_agents == hand.agents
    for k, agent in enumerate(hand.agents):
        assert (ddpg.fault_owner[hand.actuators_of(agent)] == k).all()
    assert np.array_equal(ddpg.open_action, hand.open_action)
    toy = ObservationLayout(make_toy_partition(), 'magcla', 4, 2)
    assert toy.fault_agents == ('a', 'b', 'c')


# --------------------------------------------------------------------------------------------
# The trainer: faulted exploration, the replay, the run folder, resume


def chunk_episodes(run_dir: pathlib.Path) -> dict[str, np.ndarray]:
    """Every episode the run's replay chunks hold, by storing number."""
    from magcla_ros.core.files import checkpoint

    out: dict[str, list[np.ndarray]] = {}
    for path in sorted((run_dir / 'replay' / 'rank0').glob('*.safetensors')):
        tensors, _ = checkpoint.load_tensors(path)
        for key, value in tensors.items():
            if key.startswith('episodes.'):
                out.setdefault(key[len('episodes.'):], []).append(value.numpy())
    return {key: np.concatenate(values) for key, values in out.items()}


def test_faulted_exploration_stores_the_open_pose_and_the_schedule(
        tmp_path: pathlib.Path) -> None:
    from test_trainer import read_csv, toy_config

    from magcla_ros.core.training.loop import train

    config = toy_config(epochs=2, train_faults=1.0, train_fault_agents='b,c')
    train(config, tmp_path / 'run', progress_bar=False)
    rows = read_csv(tmp_path / 'run' / faults.FAULTS_FILE)
    assert tuple(rows[0]) == faults.FAULTS_CSV_FIELDS
    assert len(rows) == 2 * 3 * 2 and {r['agent'] for r in rows} <= {'b', 'c'}
    stored = chunk_episodes(tmp_path / 'run')
    partition = make_toy_partition()
    disabled, actions = stored['disabled'], stored['actions']
    assert disabled.shape == (len(stored['numbers']), 20, 3)
    checked = 0
    for row in rows:
        # Episode i of cycle c of epoch e was stored as number (e * 3 + c) * 2 + i.
        number = (int(row['epoch']) * 3 + int(row['cycle'])) * 2 + int(row['episode'])
        where = np.flatnonzero(stored['numbers'] == number)
        if not where.size:
            continue                       # overwritten in the ring (capacity 10 episodes)
        k, start = where[0], int(row['from_step'])
        expected = np.zeros((20, 3), dtype=bool)
        expected[start:, partition.agents.index(row['agent'])] = True
        assert np.array_equal(disabled[k], expected)
        held = partition.actuators_of(row['agent'])
        # What the replay holds is what was executed: the open pose from the fault step on.
        assert np.array_equal(actions[k, start:][:, held],
                              np.full((20 - start, len(held)), np.float32(0.2)))
        assert not np.any(actions[k, :start][:, held] == np.float32(0.2))
        assert int(row['env_seed']) == evaluate.training_seeds(
            config.seed, 0, int(row['epoch']), int(row['cycle']), 2)[int(row['episode'])]
        checked += 1
    # Every episode was faulted (train_faults 1.0): each one the ring kept has its row.
    assert checked == len(stored['numbers']) >= 8


def test_without_faults_the_run_folder_keeps_its_layout(tmp_path: pathlib.Path) -> None:
    from test_trainer import toy_config

    from magcla_ros.core.training.loop import train

    train(toy_config(epochs=1), tmp_path / 'run', progress_bar=False)
    assert not (tmp_path / 'run' / faults.FAULTS_FILE).exists()
    assert set(chunk_episodes(tmp_path / 'run')) == {'obs', 'achieved_goal', 'desired_goal',
                                                     'actions', 'numbers'}
    with pytest.raises(ConfigError, match='train_fault_agents.*thumb'):
        train(toy_config(epochs=1, train_faults=0.5, train_fault_agents='thumb'),
              tmp_path / 'other', progress_bar=False)


@pytest.mark.parametrize('variant', [{}, {'replay': 'her', 'overlap_collection': True}])
def test_resume_with_faults_is_bit_exact(tmp_path: pathlib.Path, variant: dict) -> None:
    import shutil

    from test_trainer import learner_tensors, read_csv, toy_config

    from magcla_ros.core.training.loop import train

    config = toy_config(train_faults=0.5, **variant)
    straight, resumed = tmp_path / 'straight', tmp_path / 'resumed'
    train(config, straight, progress_bar=False)
    train(config, resumed, progress_bar=False, stop_after_epoch=2)
    # Killed in epoch 3 after its rows were written, before its checkpoint.
    later = tmp_path / 'later'
    shutil.copytree(resumed, later)
    train(config, later, resume=True, progress_bar=False, stop_after_epoch=3)
    for name in (faults.FAULTS_FILE, 'progress.csv'):
        shutil.copy(later / name, resumed / name)
    train(config, resumed, resume=True, progress_bar=False)
    a, b = learner_tensors(straight), learner_tensors(resumed)
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert read_csv(straight / faults.FAULTS_FILE) == read_csv(resumed / faults.FAULTS_FILE)
    assert {int(r['epoch']) for r in read_csv(resumed / faults.FAULTS_FILE)} == {0, 1, 2, 3}
    first, again = chunk_episodes(straight), chunk_episodes(resumed)
    assert 'disabled' in first and first['disabled'].any()
    last = first['numbers'][-1]
    for name in first:     # the newest episodes, as both runs hold them
        assert np.array_equal(first[name][first['numbers'] == last],
                              again[name][again['numbers'] == last]), name


def faulted_recorded(n: int, seed: int):
    """``n`` toy episodes with faults, as read from faulted bags (mask included)."""
    from test_trainer import toy_config

    from magcla_ros.core.env.toy_task import BatchedToyEnv
    from magcla_ros.core.training.collection import collect_episodes
    from magcla_ros.core.training.recorded import RecordedEpisodes

    env = BatchedToyEnv(n)
    learner = MultiAgentDDPG(ObservationLayout(env.partition, 'magcla', 4, 2), toy_config())
    schedule = faults.draw_episode_faults(np.random.default_rng(seed), n, 20, 0.7,
                                          ('a', 'b', 'c'))
    episodes, _ = collect_episodes(env, learner, range(seed, seed + n), 20, True,
                                   np.random.default_rng(seed), faults=schedule)
    source = {'path': '/bags/faulted.mcap', 'bytes': 1234, 'sha256': 'f' * 64, 'episodes': n}
    return RecordedEpisodes(episodes, [source])


def test_offline_training_on_faulted_recordings_masks_and_resumes(
        tmp_path: pathlib.Path) -> None:
    from test_trainer import learner_tensors, toy_config

    from magcla_ros.core.training.loop import train

    recorded = faulted_recorded(8, 3)
    assert recorded.episodes.disabled.any()
    config = toy_config(epochs=3, buffer_transitions=400)
    straight = train(config, tmp_path / 'straight', progress_bar=False, recorded=recorded,
                     collect=False)
    train(config, tmp_path / 'resumed', progress_bar=False, recorded=recorded, collect=False,
          stop_after_epoch=1)
    train(config, tmp_path / 'resumed', resume=True, progress_bar=False, recorded=recorded,
          collect=False)
    a, b = learner_tensors(tmp_path / 'straight'), learner_tensors(tmp_path / 'resumed')
    assert all(torch.equal(a[k], b[k]) for k in a)
    # The same recordings without their mask train otherwise: the mask reaches the updates.
    unmasked = dataclasses.replace(recorded, episodes=dataclasses.replace(
        recorded.episodes, disabled=None))
    plain = train(config, tmp_path / 'plain', progress_bar=False, recorded=unmasked,
                  collect=False)
    assert straight.updates == plain.updates
    c = learner_tensors(tmp_path / 'plain')
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_magcla_train_flags_reach_run_json(tmp_path: pathlib.Path) -> None:
    from magcla_ros.cli import main as magcla

    run_dir = tmp_path / 'run'
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(run_dir),
                   '--train-faults', '0.5', '--train-fault-agents', 'a,c',
                   '--no-progress']) == 0
    config = json.loads((run_dir / 'run.json').read_text())['config']
    assert config['train_faults'] == 0.5 and config['train_fault_agents'] == 'a,c'
    assert (run_dir / faults.FAULTS_FILE).exists()
    # Resuming keeps the run's own rate; another one is refused.
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(run_dir),
                   '--resume', '--epochs', '2', '--no-progress']) == 0
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(run_dir),
                   '--resume', '--epochs', '3', '--train-faults', '0.2',
                   '--no-progress']) == 2
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir',
                   str(tmp_path / 'bad'), '--train-faults', '2', '--no-progress']) == 2


def test_magcla_train_set_fault_input_reaches_the_run_and_the_model(
        tmp_path: pathlib.Path) -> None:
    from magcla_ros.cli import main as magcla
    from magcla_ros.core.learning.policy import load_policy

    run_dir, model = tmp_path / 'run', tmp_path / 'model'
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(run_dir),
                   '--train-faults', '0.5', '--set', 'fault_input=true', '--export',
                   str(model), '--no-progress']) == 0
    run = json.loads((run_dir / 'run.json').read_text())
    assert run['config']['fault_input'] is True
    assert load_policy(model).fault_agents == ('a', 'b', 'c')
    # Resuming keeps it without being told; switching it off is refused.
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(run_dir),
                   '--resume', '--epochs', '2', '--no-progress']) == 0
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(run_dir),
                   '--resume', '--epochs', '3', '--set', 'fault_input=false',
                   '--no-progress']) == 2
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir',
                   str(tmp_path / 'bad'), '--set', 'fault_input=3', '--no-progress']) == 2


# --------------------------------------------------------------------------------------------
# Learning: training with faults makes the team cope with one

TOY_FAULT_BUDGET = {
    'task': 'toy', 'epochs': 10, 'cycles_per_epoch': 10, 'batches_per_cycle': 12,
    'episodes_per_cycle': 2, 'validation_trials': 0, 'checkpoint_every': 10,
    'buffer_transitions': 20_000, 'hidden_sizes': [64, 64], 'batch_size': 128}
"""On top of the smoke preset: 1,200 updates, ~16 s of CPU per run (tools/toy_fault_training.py
runs the same comparison for other seeds)."""


@pytest.mark.slow
def test_training_with_faults_improves_success_under_a_fault(tmp_path: pathlib.Path) -> None:
    """Two seeded toy runs, alike but for ``train_faults``, on the fixed test trials.

    A disabled toy agent keeps pushing (its open pose, ``toy_task.OPEN_PUSH``), so the other two
    must counteract it. ``tools/toy_fault_training.py --seeds 0,1,2`` gives this comparison and
    two more seeds (docs/training.md).
    """
    from magcla_ros.core.evaluation.stats import n_minus_1_chi_squared
    from magcla_ros.core.training.loop import train

    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    seeds = evaluate.test_seeds(100)
    outcomes = {}
    try:
        for name, rate in (('healthy', 0.0), ('faulted', 1.0)):
            config = load_train_config('smoke', {**TOY_FAULT_BUDGET, 'seed': 0,
                                                 'train_faults': rate})
            train(config, tmp_path / name, export_dir=tmp_path / f'{name}-model',
                  progress_bar=False)
            outcomes[name] = evaluate.run_trials(tmp_path / f'{name}-model', 'toy',
                                                 ['none', 'a', 'b', 'c'], seeds)
    finally:
        torch.set_num_threads(torch_threads)

    def under_fault(name: str) -> int:
        return sum(sum(outcomes[name][agent]) for agent in 'abc')

    healthy_sr = {name: np.mean(outcomes[name]['none']) for name in outcomes}
    report = {name: {k: float(np.mean(v)) for k, v in o.items()} for name, o in outcomes.items()}
    assert healthy_sr['healthy'] >= 0.4, report          # the control learned the task
    gain = (under_fault('faulted') - under_fault('healthy')) / 300
    _, p = n_minus_1_chi_squared([[under_fault('faulted'), 300 - under_fault('faulted')],
                                  [under_fault('healthy'), 300 - under_fault('healthy')]])
    assert gain >= 0.1 and p < 0.001, (gain, p, report)
    # ... without giving up the healthy hand.
    assert healthy_sr['faulted'] >= healthy_sr['healthy'] - 0.1, report


# --------------------------------------------------------------------------------------------
# fault_input: the actors see the disabled mask


def test_fault_input_widens_every_actor_by_the_mask(hand: HandPartition) -> None:
    assert load_train_config('paper').fault_input is False
    base = OBS_DIM + GOAL_DIM
    for algo, previous in (('magcla', N_ACT), ('maddpg', 0), ('ddpg', 0)):
        plain = ObservationLayout(hand, algo, OBS_DIM, GOAL_DIM)
        seeing = ObservationLayout(hand, algo, OBS_DIM, GOAL_DIM, fault_input=True)
        assert plain.actor_input_dim == base + previous
        # One column per agent of the hand (six, also under DDPG's single agent).
        assert seeing.actor_input_dim == base + previous + 6
        assert seeing.critic_input_dim == plain.critic_input_dim == base + N_ACT
        assert 'fault_input' not in plain.manifest()
        assert seeing.manifest()['fault_agents'] == list(hand.agents)
        for agent in seeing.agents:
            columns = seeing.agent_actor_input_columns(agent)
            assert np.array_equal(columns[:-6], plain.agent_actor_input_columns(agent))
            assert np.array_equal(columns[-6:], np.arange(base + previous, base + previous + 6))
    assert ObservationLayout(hand, 'magcla', OBS_DIM, GOAL_DIM).with_fault_input(True) \
        .actor_input_dim == base + N_ACT + 6


def test_the_actors_see_the_mask_when_acting(hand: HandPartition) -> None:
    learner = make_learner(hand, 'magcla', fault_input=True)
    batch = random_batch(1)
    obs, goal, previous = batch.obs[0, :4], batch.goal[0, :4], batch.prev_actions[0, :4]
    healthy = learner.act(obs, goal, previous, False)
    assert np.array_equal(learner.act(obs, goal, previous, False,
                                      disabled=np.zeros((4, 6), dtype=bool)), healthy)
    thumb = np.zeros((4, 6), dtype=bool)
    thumb[:, hand.agents.index('thumb')] = True
    told = learner.act(obs, goal, previous, False, disabled=thumb)
    # Every agent's output moves, not only the thumb's: each actor sees the whole mask.
    for agent in hand.agents:
        columns = hand.actuators_of(agent)
        assert not np.allclose(told[:, columns], healthy[:, columns]), agent
    # The stacked input: the mask columns hold the mask as given (not normalized).
    inputs = learner._actor_input(learner._obs_goal(learner._tensor(obs),
                                                    learner._tensor(goal))[None],
                                  learner._tensor(previous)[None],
                                  learner._tensor(thumb.astype(np.float32))[None])
    assert np.array_equal(inputs[:, :, -6:].numpy(), np.broadcast_to(thumb, (6, 4, 6)))
    with pytest.raises(ValueError, match='disabled mask'):
        learner.act(obs, goal, previous, False, disabled=np.zeros((4, 3), dtype=bool))
    # Without fault_input a mask changes nothing.
    plain = make_learner(hand, 'magcla')
    assert np.array_equal(plain.act(obs, goal, previous, False, disabled=thumb),
                          plain.act(obs, goal, previous, False))


@pytest.mark.parametrize('groups', [1, 6])
def test_the_update_feeds_the_mask_at_t_to_the_actors_and_at_t1_to_the_targets(
        hand: HandPartition, groups: int) -> None:
    learner = make_learner(hand, 'magcla', fault_input=True, precision='fp32')
    batch = random_batch(groups)
    thumb = hand.agents.index('thumb')
    healthy = np.zeros((groups, BATCH, 6), dtype=bool)
    broken = healthy.copy()
    broken[..., thumb] = True
    index = learner.layout.agent_index('index')
    # The mask at t moves the actor losses (the index finger is never disabled here, so only
    # its input changed) and leaves the critic losses (they see the executed actions).
    critic_a, actor_a, _ = learner._losses(with_mask(batch, healthy, healthy))
    critic_b, actor_b, _ = learner._losses(with_mask(batch, broken, healthy))
    torch.testing.assert_close(critic_a, critic_b, rtol=0, atol=0)
    assert not torch.isclose(actor_a[index], actor_b[index])
    # The mask at t + 1 reaches the target actors: the critic target, so the critic losses.
    # The thumb held open at t + 1 moves the other agents' target actions only.
    critic_c, actor_c, _ = learner._losses(with_mask(batch, healthy, broken))
    assert not torch.allclose(critic_a, critic_c)
    torch.testing.assert_close(actor_a, actor_c, rtol=0, atol=0)
    # With zero weights on the mask columns the mask only masks, as without fault_input.
    plain = make_learner(hand, 'magcla', precision='fp32')
    with torch.no_grad():
        for source, target in ((plain.actor, learner.actor),
                               (plain.target_actor, learner.target_actor)):
            pairs = zip(source.layer_tensors(), target.layer_tensors())
            for (w_plain, b_plain), (w, b) in pairs:
                if w.shape != w_plain.shape:
                    w.zero_()[:, :w_plain.shape[1]] = w_plain
                else:
                    w.copy_(w_plain)
                b.copy_(b_plain)
        learner.critic.load_state_dict(plain.critic.state_dict())
        learner.target_critic.load_state_dict(plain.target_critic.state_dict())
    for got, want in zip(learner._losses(with_mask(batch, broken, broken)),
                         plain._losses(with_mask(batch, broken, broken))):
        torch.testing.assert_close(got, want)


def test_collection_tells_the_actors_the_schedules_mask(
        tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from test_trainer import toy_config

    from magcla_ros.core.training.loop import train

    seen: list[tuple[bool, np.ndarray]] = []
    acting: list[bool] = []
    act, actor_input = MultiAgentDDPG.act, MultiAgentDDPG._actor_input

    def recording_act(self, obs, goal, previous, explore, rng=None, disabled=None):
        acting.append(explore)
        try:
            return act(self, obs, goal, previous, explore, rng, disabled)
        finally:
            acting.pop()

    def recording_input(self, *args):
        inputs = actor_input(self, *args)
        if acting:     # what the actors were fed while acting, not in updates
            seen.append((acting[-1], inputs[0, :, -3:].cpu().numpy().copy()))
        return inputs

    monkeypatch.setattr(MultiAgentDDPG, 'act', recording_act)
    monkeypatch.setattr(MultiAgentDDPG, '_actor_input', recording_input)
    config = toy_config(epochs=2, train_faults=0.7, fault_input=True)
    train(config, tmp_path / 'run', progress_bar=False)
    explored = [mask for explore, mask in seen if explore]
    # Validation is healthy: zeros.
    assert all(not mask.any() for explore, mask in seen if not explore)
    expected = []
    for epoch in range(2):
        for cycle in range(config.cycles_per_epoch):
            schedule = faults.training_faults(config.seed, 0, epoch, cycle, 2, 20, 0.7,
                                              ('a', 'b', 'c'))
            mask = schedule.disabled(('a', 'b', 'c')).astype(np.float32)
            expected.extend(mask[:, t] for t in range(20))
    assert len(explored) == len(expected) == 2 * config.cycles_per_epoch * 20
    assert all(np.array_equal(got, want) for got, want in zip(explored, expected))
    assert any(want.any() for want in expected)
    run = json.loads((tmp_path / 'run' / 'run.json').read_text())
    assert run['config']['fault_input'] is True and run['layout']['fault_agents'] == ['a', 'b',
                                                                                      'c']
