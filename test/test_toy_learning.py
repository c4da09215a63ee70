"""End to end: MAGCLA+SHER learns the cooperative toy task (collect, store, sample, update)."""
import time
from typing import Iterator

import numpy as np
import pytest
import torch

from magcla_ros.core.env.toy_task import (BatchedToyEnv, compute_reward, DISTANCE_THRESHOLD,
                                          make_toy_partition)
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.replay import EpisodeBatch, EpisodeReplayBuffer, HindsightSampler
from magcla_ros.core.learning.train_config import TrainConfig

VALIDATION_SEEDS = list(range(10_000, 10_050))
TEST_SEEDS = list(range(20_000, 20_100))


@pytest.fixture
def one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)   # small networks: threads only add overhead (and share cores)
    yield
    torch.set_num_threads(threads)


def rollout(env: BatchedToyEnv, learner: MultiAgentDDPG, seeds: list[int], explore: bool,
            rng: np.random.Generator) -> tuple[EpisodeBatch, np.ndarray]:
    """One episode per env; returns the episodes and the final step's success."""
    n, horizon = env.n_envs, env.episode_steps
    obs = np.zeros((n, horizon + 1, env.obs_dim), np.float32)
    achieved = np.zeros((n, horizon + 1, env.goal_dim), np.float32)
    desired = np.zeros((n, horizon, env.goal_dim), np.float32)
    actions = np.zeros((n, horizon, env.action_dim), np.float32)
    step_obs = env.reset(seeds)
    prev_actions = np.zeros((n, env.action_dim), np.float32)
    for t in range(horizon):
        obs[:, t], achieved[:, t] = step_obs['observation'], step_obs['achieved_goal']
        desired[:, t] = step_obs['desired_goal']
        prev_actions = learner.act(step_obs['observation'], step_obs['desired_goal'],
                                   prev_actions, explore, rng)
        actions[:, t] = prev_actions
        step_obs, _, _, truncated, info = env.step(prev_actions)
    assert truncated.all()
    obs[:, horizon], achieved[:, horizon] = step_obs['observation'], step_obs['achieved_goal']
    return EpisodeBatch(obs, achieved, desired, actions), info['is_success']


def test_toy_task_api_and_reward() -> None:
    env = BatchedToyEnv(3)
    first = env.reset([1, 2, 3])
    again = env.reset([1, 2, 3])
    for key in ('observation', 'achieved_goal', 'desired_goal'):
        np.testing.assert_array_equal(first[key], again[key])
    assert first['observation'].shape == (3, 4) and first['desired_goal'].shape == (3, 2)
    obs, rewards, terminated, truncated, info = env.step(np.zeros((3, 6)))
    assert rewards.shape == (3,) and not terminated.any() and not truncated.any()
    np.testing.assert_array_equal(obs['achieved_goal'], first['achieved_goal'])
    goal = np.zeros((4, 5, 2))
    near = goal + DISTANCE_THRESHOLD * 0.5
    far = goal + DISTANCE_THRESHOLD * 2.0
    assert (compute_reward(near, goal) == 0).all() and (compute_reward(far, goal) == -1).all()
    with pytest.raises(ValueError, match='shape'):
        env.step(np.zeros((3, 5)))
    partition = make_toy_partition()
    assert [partition.action_size(a) for a in partition.agents] == [1, 2, 3]
    assert partition.neighbours['b'] == ('a', 'c')


def test_one_agent_alone_moves_the_point_along_one_line() -> None:
    env = BatchedToyEnv(1)
    partition = env.partition
    start = env.reset([0])['achieved_goal'][0]
    positions = []
    for push in (1.0, -0.5, 0.3):
        action = np.zeros((1, 6))
        action[0, partition.actuators_of('b')] = push
        positions.append(env.step(action)[0]['achieved_goal'][0] - start)
    directions = np.array(positions)
    assert np.linalg.matrix_rank(directions, tol=1e-6) == 1   # cooperation needed for 2-D


@pytest.mark.slow  # a learning run: trains until validation succeeds
def test_magcla_sher_learns_the_toy_task(one_thread: None) -> None:
    config = TrainConfig(task='toy', algo='magcla', replay='sher', hidden_sizes=(64, 64),
                         batch_size=128, precision='fp32', seed=0)
    env, validation_env = BatchedToyEnv(2), BatchedToyEnv(len(VALIDATION_SEEDS))
    layout = ObservationLayout(env.partition, config.algo, env.obs_dim, env.goal_dim)
    learner = MultiAgentDDPG(layout, config, horizon=env.episode_steps)
    buffer = EpisodeReplayBuffer(config.buffer_transitions, env.episode_steps, env.obs_dim,
                                 env.goal_dim, env.action_dim)
    sampler = HindsightSampler(compute_reward, config.replay_k, synchronized=True,
                               n_agents=layout.n_agents)
    rng = np.random.default_rng(config.seed)
    start, seed, history = time.monotonic(), 0, []
    for epoch in range(40):
        for cycle in range(10):
            episodes, _ = rollout(env, learner, [seed, seed + 1], True, rng)
            seed += 2
            buffer.store(episodes)
            learner.update_normalizers(episodes)
            for _ in range(20):
                learner.update(sampler.sample(buffer, config.batch_size, rng))
            learner.update_targets()
        _, success = rollout(validation_env, learner, VALIDATION_SEEDS, False, rng)
        history.append(float(success.mean()))
        if history[-1] >= 0.95:
            break
    test_env = BatchedToyEnv(len(TEST_SEEDS))
    _, success = rollout(test_env, learner, TEST_SEEDS, False, rng)
    elapsed = time.monotonic() - start
    assert success.mean() >= 0.8, (f'held-out success {success.mean():.2f} after '
                                   f'{elapsed:.0f} s; validation history {history}')
    assert history[0] < 0.5, 'the task must not be solved after a single epoch'
