"""HandEnv and BatchedHandEnv give bit for bit the numbers of the gymnasium-robotics envs."""
from __future__ import annotations

import dataclasses
import pathlib
import subprocess
import sys
import time
from typing import Any

import mujoco
import numpy as np
import pytest

from magcla_ros.core.env import hand_env as hand_env_module
from magcla_ros.core.env.batched_env import BACKENDS, BatchedHandEnv, WorkerError
from magcla_ros.core.env.hand_env import (
    CONTROL_DT,
    EPISODE_STEPS,
    HandEnv,
    compute_reward,
    goal_distance,
    is_success,
)
from magcla_ros.core.env.tasks import TASKS, get_task, make_reference_env

TASK_NAMES = ('block', 'egg', 'egg-xyz')
N_LANES = 3  # independent env instances per task: each its own seeds and actions
# Per lane, the seed of each episode; None continues the RNG like gymnasium's reset().
EPISODE_SEEDS = [(11 + lane, None, 40 + 7 * lane) for lane in range(N_LANES)]
OBS_KEYS = ('observation', 'achieved_goal', 'desired_goal')


@dataclasses.dataclass
class Trajectory:
    """Everything one env returned over a sequence of episodes."""

    reset_obs: list[dict[str, np.ndarray]] = dataclasses.field(default_factory=list)
    obs: list[dict[str, np.ndarray]] = dataclasses.field(default_factory=list)
    rewards: list[float] = dataclasses.field(default_factory=list)
    terminated: list[bool] = dataclasses.field(default_factory=list)
    truncated: list[bool] = dataclasses.field(default_factory=list)
    success: list[float] = dataclasses.field(default_factory=list)
    ctrl: list[np.ndarray] = dataclasses.field(default_factory=list)


def lane_actions(task: str, lane: int) -> np.ndarray:
    """Seeded random actions (episodes, steps, 20), float32 like the action space.

    The range exceeds [-1, 1] so that the clipping is exercised too.
    """
    seed = 1000 * TASK_NAMES.index(task) + lane
    rng = np.random.default_rng(seed)
    n_episodes = len(EPISODE_SEEDS[lane])
    return rng.uniform(-1.3, 1.3, size=(n_episodes, EPISODE_STEPS, 20)).astype(np.float32)


def record_reference(task: str, lane: int) -> Trajectory:
    env = make_reference_env(task)
    actions = lane_actions(task, lane)
    out = Trajectory()
    for episode, seed in enumerate(EPISODE_SEEDS[lane]):
        obs, _ = env.reset(seed=seed)
        out.reset_obs.append(obs)
        for t in range(EPISODE_STEPS):
            obs, reward, terminated, truncated, info = env.step(actions[episode, t])
            out.obs.append(obs)
            out.rewards.append(reward)
            out.terminated.append(terminated)
            out.truncated.append(truncated)
            out.success.append(info['is_success'])
            out.ctrl.append(env.unwrapped.data.ctrl.copy())
    env.close()
    return out


@pytest.fixture(scope='module')
def reference() -> dict[tuple[str, int], Trajectory]:
    return {(task, lane): record_reference(task, lane)
            for task in TASK_NAMES for lane in range(N_LANES)}


def assert_obs_equal(expected: dict[str, np.ndarray], actual: dict[str, np.ndarray],
                     where: str) -> None:
    for key in OBS_KEYS:
        assert np.array_equal(expected[key], actual[key]), f'{where}: {key} differs'
        assert np.asarray(actual[key]).shape == np.asarray(expected[key]).shape


def assert_same_trajectory(expected: Trajectory, actual: Trajectory, where: str) -> None:
    assert len(actual.obs) == len(expected.obs)
    for i, (e, a) in enumerate(zip(expected.reset_obs, actual.reset_obs)):
        assert_obs_equal(e, a, f'{where} reset {i}')
    for i, (e, a) in enumerate(zip(expected.obs, actual.obs)):
        assert_obs_equal(e, a, f'{where} step {i}')
    assert np.array_equal(np.array(expected.rewards), np.array(actual.rewards)), where
    assert np.array_equal(np.array(expected.terminated), np.array(actual.terminated)), where
    assert np.array_equal(np.array(expected.truncated), np.array(actual.truncated)), where
    assert np.array_equal(np.array(expected.success), np.array(actual.success)), where
    if actual.ctrl:
        assert np.array_equal(np.array(expected.ctrl), np.array(actual.ctrl)), where


@pytest.mark.parametrize('task', TASK_NAMES)
def test_fast_env_equals_reference(task: str,
                                   reference: dict[tuple[str, int], Trajectory]) -> None:
    for lane in range(N_LANES):
        env = HandEnv(task)
        actions = lane_actions(task, lane)
        out = Trajectory()
        for episode, seed in enumerate(EPISODE_SEEDS[lane]):
            out.reset_obs.append(env.reset(seed=seed))
            assert env.step_count == 0
            for t in range(EPISODE_STEPS):
                obs, reward, terminated, truncated, info = env.step(actions[episode, t])
                assert isinstance(reward, float) and isinstance(info['is_success'], float)
                out.obs.append(obs)
                out.rewards.append(reward)
                out.terminated.append(terminated)
                out.truncated.append(truncated)
                out.success.append(info['is_success'])
                out.ctrl.append(env.data.ctrl.copy())
            assert env.step_count == EPISODE_STEPS
        assert_same_trajectory(reference[task, lane], out, f'{task} lane {lane}')
        # The time limit: truncated exactly on the 100th step of each episode, never terminated.
        truncated = np.array(out.truncated).reshape(-1, EPISODE_STEPS)
        assert not truncated[:, :-1].any() and truncated[:, -1].all()
        assert not any(out.terminated)


def ctrl_of(model: mujoco.MjModel, scratch: mujoco.MjData, state: Any) -> np.ndarray:
    """Return the ctrl inside a HandEnvState's integration state (via a scratch MjData)."""
    mujoco.mj_setState(model, scratch, state.integration, mujoco.mjtState.mjSTATE_INTEGRATION)
    return scratch.ctrl.copy()


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('task', TASK_NAMES)
def test_batched_env_equals_reference(task: str, backend: str,
                                      reference: dict[tuple[str, int], Trajectory]) -> None:
    actions = np.stack([lane_actions(task, lane) for lane in range(N_LANES)], axis=2)
    outs = [Trajectory() for _ in range(N_LANES)]
    model = HandEnv(task).model
    scratch = mujoco.MjData(model)
    with BatchedHandEnv(task, N_LANES, n_threads=2, backend=backend) as env:
        assert env.n_threads == 2 and env.backend == backend
        for episode in range(len(EPISODE_SEEDS[0])):
            obs = env.reset(seeds=[EPISODE_SEEDS[lane][episode] for lane in range(N_LANES)])
            for key in OBS_KEYS:
                assert obs[key].shape == (N_LANES, 61 if key == 'observation' else 7)
            for lane in range(N_LANES):
                outs[lane].reset_obs.append({k: obs[k][lane] for k in OBS_KEYS})
            for t in range(EPISODE_STEPS):
                obs, rewards, terminated, truncated, info = env.step(actions[episode, t])
                assert rewards.shape == terminated.shape == truncated.shape == (N_LANES,)
                states = env.get_states()
                for lane in range(N_LANES):
                    out = outs[lane]
                    out.obs.append({k: obs[k][lane] for k in OBS_KEYS})
                    out.rewards.append(rewards[lane])
                    out.terminated.append(terminated[lane])
                    out.truncated.append(truncated[lane])
                    out.success.append(info['is_success'][lane])
                # The ctrl each env's MjData holds, wherever the env lives.
                    out.ctrl.append(ctrl_of(model, scratch, states[lane]))
            assert np.array_equal(env.step_counts, [EPISODE_STEPS] * N_LANES)
    for lane in range(N_LANES):
        assert_same_trajectory(reference[task, lane], outs[lane], f'{task} batched lane {lane}')


def test_batched_single_thread_equals_threaded_and_processes() -> None:
    """The backend and worker count change nothing (one worker runs in the calling thread)."""
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1.0, 1.0, size=(30, 5, 20))
    results = []
    for backend, n_threads in (('thread', 1), ('thread', 2), ('process', 2), ('process', 3)):
        with BatchedHandEnv('egg-xyz', 5, n_threads=n_threads, backend=backend) as env:
            trace = [env.reset(seeds=[1, 2, 3, 4, 5])['observation']]
            trace += [env.step(a)[0]['observation'] for a in actions]
            states = env.get_states(with_rng=True)
            results.append((np.array(trace), [s.integration for s in states],
                            [s.rng_state for s in states], env.step_counts))
    for trace, integration, rng_states, step_counts in results[1:]:
        assert np.array_equal(trace, results[0][0])
        assert np.array_equal(integration, results[0][1])
        assert rng_states == results[0][2]
        assert np.array_equal(step_counts, [30] * 5)


def test_process_backend_cleans_up_and_reports_dead_workers() -> None:
    """Workers stop on close() and on garbage collection; a killed worker raises, not hangs."""
    env = BatchedHandEnv('block', 3, n_threads=3, backend='process')
    processes = list(env._workers.processes)
    assert len(processes) == 2 and all(p.poll() is None for p in processes)
    with pytest.raises(AttributeError, match='get_states'):
        env.envs
    env.close()
    assert all(p.poll() is not None for p in processes)
    env = BatchedHandEnv('block', 2, n_threads=2, backend='process')
    processes = list(env._workers.processes)
    del env  # no close(): the finalizer stops the workers
    assert all(p.wait(10) is not None for p in processes)
    with BatchedHandEnv('block', 2, n_threads=2, backend='process') as env:
        env.reset(seeds=[0, 1])
        env._workers.processes[0].kill()
        env._workers.processes[0].wait(10)
        with pytest.raises(WorkerError, match='died|gone'):
            env.step(np.zeros((2, 20)))


def test_process_workers_exit_when_parent_dies(tmp_path: pathlib.Path) -> None:
    """A parent killed without any cleanup leaves no worker behind."""
    script = ('import os, sys\n'
              'from magcla_ros.core.env.batched_env import BatchedHandEnv\n'
              "env = BatchedHandEnv('block', 3, n_threads=3, backend='process')\n"
              'print(*[p.pid for p in env._workers.processes], flush=True)\n'
              'os.kill(os.getpid(), 9)\n')
    # Output to a file, not a pipe: a worker left behind would keep a pipe open.
    output = tmp_path / 'output.txt'
    with open(output, 'w') as stream:
        subprocess.run([sys.executable, '-c', script], stdout=stream, stderr=subprocess.STDOUT,
                       timeout=60)
    text = output.read_text()
    worker_pids = [int(word) for word in text.split()[-2:] if word.isdigit()]
    assert len(worker_pids) == 2, text
    deadline = time.monotonic() + 10.0
    alive = worker_pids
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [pid for pid in alive if process_alive(pid)]
    assert not alive, f'workers {alive} outlived their parent'


def process_alive(pid: int) -> bool:
    """Return whether ``pid`` runs (a zombie waiting for its reaper counts as gone)."""
    try:
        with open(f'/proc/{pid}/stat') as stat:
            return stat.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


def test_success_steps_equal_reference() -> None:
    """With the goal set to the object's pose, rewards of 0 and success come out the same."""
    reference = make_reference_env('block')
    env = HandEnv('block')
    ref_obs, _ = reference.reset(seed=3)
    obs = env.reset(seed=3)
    assert_obs_equal(ref_obs, obs, 'reset')
    reference.unwrapped.goal = ref_obs['achieved_goal'].copy()
    state = env.get_state()
    state.goal = obs['achieved_goal'].copy()
    env.set_state(state)
    rewards = []
    for t in range(40):
        action = np.full(20, 0.01 * t)
        expected = reference.step(action)
        actual = env.step(action)
        assert_obs_equal(expected[0], actual[0], f'step {t}')
        assert expected[1] == actual[1]
        assert expected[4]['is_success'] == actual[4]['is_success']
        rewards.append(actual[1])
    assert 0.0 in rewards, 'the test must exercise successful steps'


def test_reset_rejection_loop_equals_reference() -> None:
    """Placed near the palm's edge, the object often falls off and reset retries it.

    Both envs start from the same shifted snapshot; the reference's retry count shows that the
    ``while not did_reset_sim`` loop ran, and the fast env must draw the same retries.
    """
    reference = make_reference_env('egg-xyz')
    unwrapped = reference.unwrapped
    env = HandEnv('egg-xyz')
    object_x = int(env.model.jnt_qposadr[
        mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, 'object:joint')])
    unwrapped.initial_qpos[object_x] += 0.055
    env._initial_qpos[object_x] += 0.055  # the same snapshot the reference now starts from
    attempts = {'reference': 0, 'fast': 0}

    def counting(name: str, reset_sim: Any) -> Any:
        def wrapper() -> bool:
            attempts[name] += 1
            return reset_sim()
        return wrapper

    unwrapped._reset_sim = counting('reference', unwrapped._reset_sim)
    env._reset_sim = counting('fast', env._reset_sim)
    for seed in (0, 1, None):
        assert_obs_equal(reference.reset(seed=seed)[0], env.reset(seed=seed), f'seed {seed}')
        for t in range(5):
            action = np.full(20, 0.2)
            assert_obs_equal(reference.step(action)[0], env.step(action)[0], f'step {t}')
    assert attempts['fast'] == attempts['reference'] > 3  # 3 resets, some retried


@pytest.mark.parametrize('task', TASK_NAMES)
def test_task_table_matches_reference_env(task: str) -> None:
    spec = TASKS[task]
    reference = make_reference_env(task)
    unwrapped = reference.unwrapped
    assert reference.spec.id == spec.gym_id
    assert reference.spec.max_episode_steps == EPISODE_STEPS
    assert unwrapped.target_rotation == spec.target_rotation
    assert unwrapped.target_position == spec.target_position == 'ignore'
    assert unwrapped.reward_type == 'sparse'
    assert unwrapped.rotation_threshold == 0.1
    assert unwrapped.dt == pytest.approx(CONTROL_DT, abs=1e-12)
    assert str(spec.model_path) == unwrapped.fullpath
    env = HandEnv(task)
    assert env.model.opt.timestep * 20 == pytest.approx(CONTROL_DT, abs=1e-12)
    assert (env.obs_dim, env.goal_dim, env.action_dim) == (61, 7, 20)
    assert env.partition.n_actuators == 20


@pytest.mark.parametrize('task', TASK_NAMES)
def test_goal_rotation_axis(task: str) -> None:
    """'egg' and 'block' draw goals about z only (quaternion x = y = 0), 'egg-xyz' does not."""
    env = HandEnv(task, seed=0)
    quats = np.array([env.reset()['desired_goal'][3:] for _ in range(4)])
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-12)
    about_z = np.all(quats[:, 1:3] == 0.0)
    assert about_z == (TASKS[task].target_rotation == 'z')


def test_constructor_seed_and_rng_continuation() -> None:
    seeded = HandEnv('egg', seed=5)
    later = HandEnv('egg')
    first = seeded.reset()
    assert_obs_equal(later.reset(seed=5), first, 'seed in constructor')
    assert_obs_equal(later.reset(), seeded.reset(), 'continued RNG')
    assert not np.array_equal(first['desired_goal'], seeded.goal)


def test_state_round_trip_continues_exactly() -> None:
    env = HandEnv('egg-xyz', seed=2)
    env.reset()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, size=(20, 20))
    for action in actions[:7]:
        env.step(action)
    state = env.get_state(with_rng=True)
    assert state.step_count == 7 and state.qpos.shape == (env.model.nq,)
    first = [env.step(action)[0]['observation'] for action in actions[7:]] + [
        env.reset()['observation']]
    env.set_state(state)
    assert env.step_count == 7
    again = [env.step(action)[0]['observation'] for action in actions[7:]] + [
        env.reset()['observation']]
    assert np.array_equal(np.array(first), np.array(again))
    # Without the integration state (as over the wire) the pose is restored, not the warm start.
    env.set_state(dataclasses.replace(state, integration=None))
    assert np.array_equal(env.data.qpos, state.qpos) and env.data.time == state.time
    with pytest.raises(ValueError, match='qpos'):
        env.set_state(dataclasses.replace(state, qpos=state.qpos[:-1]))


def test_step_uses_no_name_lookups(monkeypatch: pytest.MonkeyPatch) -> None:
    """Stepping goes by precomputed addresses, never through gymnasium-robotics' name look-ups."""
    env = HandEnv('block', seed=0)
    env.reset()

    def forbidden(*args: Any, **kwargs: Any) -> None:
        raise AssertionError('name look-up on the step path')

    monkeypatch.setattr(mujoco, 'mj_name2id', forbidden)
    from gymnasium_robotics.utils import mujoco_utils
    for name in ('get_joint_qpos', 'get_joint_qvel', 'robot_get_obs'):
        monkeypatch.setattr(mujoco_utils, name, forbidden)
    for _ in range(3):
        env.step(np.zeros(20))


def test_vectorized_reward_equals_reference_per_sample() -> None:
    """compute_reward / is_success over (n, 7) and (a, b, 7) equal the reference per sample.

    The desired rotations are the achieved ones turned by angles spread around the 0.1 rad
    threshold, plus random pairs, identical poses and the negated quaternion.
    """
    reference = make_reference_env('egg-xyz').unwrapped
    rng = np.random.default_rng(7)
    n = 240
    achieved = np.concatenate([rng.normal(size=(n, 3)), rng.normal(size=(n, 4))], axis=1)
    achieved[:, 3:] /= np.linalg.norm(achieved[:, 3:], axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0.09, 0.11, n // 2), rng.uniform(0.0, np.pi, n // 2)])
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    turn = np.concatenate([np.cos(angles / 2)[:, None], np.sin(angles / 2)[:, None] * axes], 1)
    desired = achieved.copy()
    desired[:, :3] += rng.normal(size=(n, 3))  # the position is ignored
    w0, v0 = turn[:, :1], turn[:, 1:]
    w1, v1 = achieved[:, 3:4], achieved[:, 4:]
    desired[:, 3:4] = w0 * w1 - np.sum(v0 * v1, axis=1, keepdims=True)
    desired[:, 4:] = w0 * v1 + w1 * v0 + np.cross(v0, v1)
    desired[0] = achieved[0]
    desired[1, 3:] = -achieved[1, 3:]

    expected_reward = np.array([reference.compute_reward(a, d, {})
                                for a, d in zip(achieved, desired)])
    expected_success = np.array([reference._is_success(a, d) for a, d in zip(achieved, desired)])
    assert 0 < expected_success.sum() < n, 'the samples must straddle the threshold'
    assert np.array_equal(compute_reward(achieved, desired), expected_reward)
    assert np.array_equal(is_success(achieved, desired), expected_success)
    assert compute_reward(achieved, desired).dtype == expected_reward.dtype
    # The reference's own batch call agrees as well.
    assert np.array_equal(reference.compute_reward(achieved, desired, {}), expected_reward)
    # Arbitrary leading axes, and one sample.
    shaped = compute_reward(achieved.reshape(6, 40, 7), desired.reshape(6, 40, 7))
    assert shaped.shape == (6, 40)
    assert np.array_equal(shaped.ravel(), expected_reward)
    assert compute_reward(achieved[0], desired[0]).shape == ()
    assert float(compute_reward(achieved[5], desired[5])) == expected_reward[5]
    distances = goal_distance(achieved, desired)
    assert np.array_equal(distances < 0.1, expected_success == 1.0)
    with pytest.raises(ValueError, match='7 entries'):
        goal_distance(achieved[:, :6], desired[:, :6])


@pytest.mark.parametrize('bad_action, message', [
    (np.zeros(19), 'shape'),
    (np.zeros((1, 20)), 'shape'),
    ([0.0] * 21, 'shape'),
    (np.where(np.arange(20) == 4, np.nan, 0.0), 'NaN or inf.*4'),
    (np.where(np.arange(20) == 0, np.inf, 0.0), 'NaN or inf.*0'),
    (np.where(np.arange(20) == 19, -np.inf, 0.0), 'NaN or inf.*19'),
    (['a'] * 20, '20 numbers'),
])
def test_bad_action_raises_and_leaves_state(bad_action: Any, message: str) -> None:
    env = HandEnv('block', seed=0)
    env.reset()
    env.step(np.zeros(20))
    before = env.get_state(with_rng=True)
    with pytest.raises(ValueError, match=message):
        env.step(bad_action)
    after = env.get_state(with_rng=True)
    assert after.step_count == before.step_count == 1
    assert np.array_equal(after.integration, before.integration)
    assert after.rng_state == before.rng_state


@pytest.mark.parametrize('backend', BACKENDS)
def test_batched_bad_actions_raise_and_leave_state(backend: str) -> None:
    def all_qpos() -> list[np.ndarray]:
        return [state.qpos for state in env.get_states()]

    with BatchedHandEnv('block', 3, n_threads=2, backend=backend) as env:
        env.reset(seeds=[0, 1, 2])
        qpos = all_qpos()
        actions = np.zeros((3, 20))
        actions[2, 7] = np.nan
        with pytest.raises(ValueError, match=r'envs \[2\]'):
            env.step(actions)
        with pytest.raises(ValueError, match='shape'):
            env.step(np.zeros((2, 20)))
        with pytest.raises(ValueError, match='shape'):
            env.step(np.zeros(20))
        assert np.array_equal(env.step_counts, [0, 0, 0])
        assert all(np.array_equal(q, now) for q, now in zip(qpos, all_qpos()))
        with pytest.raises(ValueError, match='3 seeds'):
            env.reset(seeds=[0, 1])
        with pytest.raises(ValueError, match='seed'):
            env.reset(seeds=[0, 1, -2])
        assert all(np.array_equal(q, now) for q, now in zip(qpos, all_qpos()))
    with pytest.raises(RuntimeError, match='closed'):
        env.step(np.zeros((3, 20)))


def test_bad_construction_and_order() -> None:
    with pytest.raises(ValueError, match="unknown task 'cube'.*block, egg, egg-xyz"):
        HandEnv('cube')
    with pytest.raises(ValueError, match='known tasks'):
        make_reference_env('egg-z')
    with pytest.raises(ValueError, match='known tasks'):
        BatchedHandEnv('nope', 2)
    with pytest.raises(ValueError, match='n_envs'):
        BatchedHandEnv('block', 0)
    with pytest.raises(ValueError, match='n_threads'):
        BatchedHandEnv('block', 2, n_threads=0)
    with pytest.raises(ValueError, match='backend'):
        BatchedHandEnv('block', 2, backend='gpu')
    with pytest.raises(ValueError, match='seed'):
        HandEnv('block', seed=-1)
    assert get_task(TASKS['egg']) is TASKS['egg']
    env = HandEnv('block')
    with pytest.raises(ValueError, match='seed'):
        env.reset(seed=1.5)
    with pytest.raises(RuntimeError, match='before reset'):
        env.step(np.zeros(20))
    for backend in BACKENDS:
        with BatchedHandEnv('block', 2, n_threads=2, backend=backend) as batched:
            with pytest.raises(RuntimeError, match='before reset'):
                batched.step(np.zeros((2, 20)))


def test_module_constants() -> None:
    assert EPISODE_STEPS == 100
    assert CONTROL_DT == 0.04
    assert hand_env_module.OBS_DIM == 61 and hand_env_module.GOAL_DIM == 7
