"""Replay buffer and hindsight sampling: shared (SHER) vs per-agent (HER), as SB3 tests HER."""
import numpy as np
import pytest

from magcla_ros.core.learning.replay import (EpisodeBatch, EpisodeReplayBuffer, future_probability,
                                             HindsightSampler)

HORIZON = 5
OBS_DIM, GOAL_DIM, ACTION_DIM = 3, 2, 4


def reward_fn(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """A sparse reward whose value depends on both arguments in a checkable way."""
    return -(np.abs(achieved - desired).sum(-1) > 0.5).astype(np.float32)


def make_episodes(first_id: int, n: int, horizon: int = HORIZON) -> EpisodeBatch:
    """Episodes whose every entry encodes (episode id, step): value = id * 1000 + step."""
    ids = np.arange(first_id, first_id + n, dtype=np.float32)[:, None]
    steps = np.arange(horizon + 1, dtype=np.float32)[None, :]
    code = ids * 1000 + steps                                  # (n, T + 1)
    obs = np.repeat(code[..., None], OBS_DIM, -1)
    achieved = np.repeat(code[..., None], GOAL_DIM, -1) + 0.25
    desired = np.repeat(-code[:, :horizon, None], GOAL_DIM, -1)
    actions = np.repeat(code[:, :horizon, None], ACTION_DIM, -1) + 0.5
    return EpisodeBatch(obs, achieved, desired, actions)


def decode(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Episode id and step of encoded entries (first feature)."""
    values = np.floor(values[..., 0])
    return values // 1000, values % 1000


def filled_buffer(n_episodes: int, capacity_episodes: int = 8) -> EpisodeReplayBuffer:
    buffer = EpisodeReplayBuffer(capacity_episodes * HORIZON, HORIZON, OBS_DIM, GOAL_DIM,
                                 ACTION_DIM)
    for first in range(0, n_episodes, 3):  # stores of uneven size exercise the ring
        buffer.store(make_episodes(first, min(3, n_episodes - first)))
    return buffer


def test_episode_batch_rejects_wrong_shapes() -> None:
    good = make_episodes(0, 2)
    with pytest.raises(ValueError, match='achieved_goal'):
        EpisodeBatch(good.obs, good.achieved_goal[:, :-1], good.desired_goal, good.actions)
    with pytest.raises(ValueError, match='obs'):
        EpisodeBatch(good.obs[:1], good.achieved_goal, good.desired_goal, good.actions)


def test_sampling_an_empty_buffer_fails() -> None:
    buffer = filled_buffer(0)
    with pytest.raises(ValueError, match='empty'):
        sampler = HindsightSampler(reward_fn, synchronized=True)
        sampler.sample(buffer, 4, np.random.default_rng(0))


@pytest.mark.parametrize('synchronized', [True, False])
def test_transitions_are_consistent_with_their_indices(synchronized: bool) -> None:
    buffer = filled_buffer(6)
    sampler = HindsightSampler(reward_fn, replay_k=4, synchronized=synchronized, n_agents=3)
    batch = sampler.sample(buffer, 512, np.random.default_rng(1))
    groups = 1 if synchronized else 3
    assert batch.obs.shape == (groups, 512, OBS_DIM)
    assert batch.goal.shape == (groups, 512, GOAL_DIM)
    assert batch.actions.shape == batch.prev_actions.shape == (groups, 512, ACTION_DIM)
    assert batch.rewards.shape == (groups, 512) and batch.rewards.dtype == np.float32
    episode_id, step = decode(batch.obs)
    np.testing.assert_array_equal(episode_id, batch.episode)   # slot == id before wrap-around
    np.testing.assert_array_equal(step, batch.t)
    next_id, next_step = decode(batch.next_obs)
    np.testing.assert_array_equal(next_id, episode_id)        # never across an episode's end
    np.testing.assert_array_equal(next_step, step + 1)
    np.testing.assert_array_equal(decode(batch.actions)[1], step)
    # future_t in [t + 1, T]; relabelled goals are achieved goals from there, others desired.
    assert np.all(batch.future_t >= batch.t + 1) and np.all(batch.future_t <= HORIZON)
    relabelled = batch.relabelled
    goal_id, goal_step = decode(batch.goal[relabelled])
    np.testing.assert_array_equal(goal_id, batch.episode[relabelled])
    np.testing.assert_array_equal(goal_step, batch.future_t[relabelled])
    np.testing.assert_array_equal(batch.goal[~relabelled][:, 0],
                                  -(batch.episode * 1000 + batch.t)[~relabelled])
    # The reward is recomputed for the (relabelled) goal from achieved_goal[t + 1].
    next_achieved = buffer.achieved_goal[batch.episode, batch.t + 1]
    np.testing.assert_array_equal(batch.rewards, reward_fn(next_achieved, batch.goal))
    assert (batch.rewards == 0).any() and (batch.rewards == -1).any()


def test_previous_actions_are_zero_at_t0_and_actions_t_minus_1_otherwise() -> None:
    buffer = filled_buffer(4)
    batch = HindsightSampler(reward_fn, synchronized=False, n_agents=2).sample(
        buffer, 1000, np.random.default_rng(2))
    first = batch.t == 0
    assert first.any() and (~first).any()
    np.testing.assert_array_equal(batch.prev_actions[first], 0.0)
    expected = buffer.actions[batch.episode, batch.t - 1]
    np.testing.assert_array_equal(batch.prev_actions[~first], expected[~first])
    # The sample is a copy: the buffer keeps its actions.
    assert np.all(buffer.actions[:buffer.n_episodes, 0] != 0.0)


def test_relabelling_probability_is_future_p() -> None:
    assert future_probability(4) == pytest.approx(0.8)
    buffer = filled_buffer(4)
    batch = HindsightSampler(reward_fn, replay_k=4).sample(buffer, 20000,
                                                           np.random.default_rng(3))
    assert batch.relabelled.mean() == pytest.approx(0.8, abs=0.015)
    assert HindsightSampler(reward_fn, replay_k=0).sample(
        buffer, 1000, np.random.default_rng(3)).relabelled.sum() == 0


def test_future_t_covers_t_plus_1_to_the_end() -> None:
    batch = HindsightSampler(reward_fn).sample(filled_buffer(2), 20000, np.random.default_rng(4))
    at_start = batch.t == 0
    assert set(np.unique(batch.future_t[at_start])) == set(range(1, HORIZON + 1))
    np.testing.assert_array_equal(batch.future_t[batch.t == HORIZON - 1], HORIZON)
    assert set(np.unique(batch.t)) == set(range(HORIZON))


def test_sher_shares_one_sample_and_her_draws_one_per_agent() -> None:
    buffer = filled_buffer(8)
    sher = HindsightSampler(reward_fn, synchronized=True, n_agents=6).sample(
        buffer, 256, np.random.default_rng(5))
    assert sher.obs.shape[0] == 1 and sher.episode.shape == (1, 256)
    her = HindsightSampler(reward_fn, synchronized=False, n_agents=6).sample(
        buffer, 256, np.random.default_rng(5))
    assert her.obs.shape[0] == 6
    # Independent (episode, t, future_t, goal) per agent: no two agents share their sample.
    for i in range(6):
        for j in range(i + 1, 6):
            assert not np.array_equal(her.episode[i], her.episode[j])
            assert not np.array_equal(her.t[i], her.t[j])
            assert not np.array_equal(her.goal[i], her.goal[j])
    agreement = (her.t[0] == her.t[1]).mean()
    assert agreement < 0.4  # chance level 1/T = 0.2


def test_wrap_around_keeps_only_the_newest_whole_episodes() -> None:
    buffer = filled_buffer(20, capacity_episodes=8)   # ids 0..19 stored, 12..19 survive
    assert buffer.n_episodes == 8 and buffer.full and buffer.episodes_stored == 20
    batch = HindsightSampler(reward_fn, synchronized=False, n_agents=3).sample(
        buffer, 4000, np.random.default_rng(6))
    episode_id, step = decode(batch.obs)
    assert set(np.unique(episode_id)) == set(range(12, 20))
    np.testing.assert_array_equal(decode(batch.next_obs)[0], episode_id)
    np.testing.assert_array_equal(decode(batch.next_obs)[1], step + 1)
    goal_id, _ = decode(batch.goal[batch.relabelled])
    np.testing.assert_array_equal(goal_id, episode_id[batch.relabelled])
    nonrelabelled = -batch.goal[~batch.relabelled][:, 0] // 1000
    np.testing.assert_array_equal(nonrelabelled, episode_id[~batch.relabelled])


def test_partly_filled_buffer_never_samples_empty_slots() -> None:
    buffer = filled_buffer(3, capacity_episodes=8)
    batch = HindsightSampler(reward_fn).sample(buffer, 2000, np.random.default_rng(7))
    assert set(np.unique(batch.episode)) == {0, 1, 2}
    assert set(np.unique(decode(batch.obs)[0])) == {0, 1, 2}


def test_storing_more_than_capacity_keeps_the_newest() -> None:
    buffer = filled_buffer(0, capacity_episodes=4)
    buffer.store(make_episodes(100, 6))
    assert buffer.n_episodes == 4
    assert sorted(decode(buffer.obs[:, :1])[0].ravel()) == [102, 103, 104, 105]


def test_state_dict_round_trip() -> None:
    buffer = filled_buffer(11, capacity_episodes=8)
    restored = EpisodeReplayBuffer(8 * HORIZON, HORIZON, OBS_DIM, GOAL_DIM, ACTION_DIM)
    restored.load_state_dict(buffer.state_dict())
    assert (restored.n_episodes, restored.next_slot, restored.episodes_stored) == (8, 3, 11)
    a = HindsightSampler(reward_fn).sample(buffer, 64, np.random.default_rng(8))
    b = HindsightSampler(reward_fn).sample(restored, 64, np.random.default_rng(8))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    restored.store(make_episodes(50, 1))
    assert decode(restored.obs[3:4, :1])[0].item() == 50
