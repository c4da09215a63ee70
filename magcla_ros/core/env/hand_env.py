"""HandEnv: the Shadow hand tasks stepped directly on MuJoCo, bit for bit the reference env.

gymnasium-robotics' hand envs look every joint up by name on every step and run through three
wrappers; :class:`HandEnv` owns its own ``MjModel``/``MjData`` (compiled from the same MJCF),
precomputes the qpos/qvel addresses and the actuators' ctrlrange once, and then does per step
only what the reference does to the simulation: clip the action, map it onto the ctrlrange,
``mj_step`` 20 substeps, read the observation. ``reset`` replays the reference's ``reset``
call for call on the same RNG (gymnasium seeding), so observations, goals, rewards and success
flags are identical (``np.array_equal``) to the reference env's for the same seeds and actions;
``test/test_hand_env.py`` checks that over whole episodes.

The reward functions are module-level and vectorized over any leading axes, for HER relabelling.
"""
from __future__ import annotations

import dataclasses
import operator
from typing import Any

import mujoco
import numpy as np

from magcla_ros.core.env.hand import HandPartition, partition_from_model
from magcla_ros.core.env.observation import GOAL_DIM, OBS_DIM
from magcla_ros.core.env.tasks import (
    CONTROL_DT,
    EPISODE_STEPS,
    N_SUBSTEPS,
    ROTATION_MODES,
    ROTATION_THRESHOLD,
    TaskSpec,
    get_task,
)

__all__ = [
    'CONTROL_DT', 'EPISODE_STEPS', 'N_SUBSTEPS', 'OBS_DIM', 'GOAL_DIM', 'ACTION_DIM',
    'HandEnv', 'HandEnvState', 'check_seed', 'goal_distance', 'is_success', 'compute_reward',
]

ACTION_DIM = 20
ROBOT_JOINT_PREFIX = 'robot'  # gymnasium-robotics' robot_get_obs keeps joints named 'robot*'
OBJECT_JOINT = 'object:joint'
OBJECT_CENTER_SITE = 'object:center'
ON_PALM_MIN_HEIGHT = 0.04  # reference is_on_palm(): the object's centre site above 4 cm
SETTLE_STEPS = 10  # reference _reset_sim(): env steps with zero action after placing the object
INITIAL_POSITION_NOISE = 0.005  # reference _reset_sim(): std of the object position noise, m
Z_AXIS = (0.0, 0.0, 1.0)


def goal_distance(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between object poses ``(..., 7)``: ``2 acos(w(q_a q_b*))``.

    The goal position is ignored (``target_position='ignore'`` for every task here), so this
    is the reference's rotation distance, with the same floating-point operations in the same
    order (only the w component of the difference quaternion is needed). Inputs broadcast.
    """
    achieved = np.asarray(achieved, dtype=np.float64)
    desired = np.asarray(desired, dtype=np.float64)
    if achieved.shape[-1:] != (GOAL_DIM,) or desired.shape[-1:] != (GOAL_DIM,):
        raise ValueError(
            f'goals must have {GOAL_DIM} entries in the last axis (position 3, quaternion 4), '
            f'got shapes {achieved.shape} and {desired.shape}')
    w0, x0, y0, z0 = achieved[..., 3], achieved[..., 4], achieved[..., 5], achieved[..., 6]
    # The conjugate of the desired quaternion, negated as rotations.quat_conjugate does.
    w1, x1, y1, z1 = desired[..., 3], -desired[..., 4], -desired[..., 5], -desired[..., 6]
    w_diff = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1
    return 2 * np.arccos(np.clip(w_diff, -1.0, 1.0))


def is_success(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """1.0 where the rotation difference is below 0.1 rad, else 0.0 (float32, as the reference)."""
    return np.asarray(goal_distance(achieved, desired) < ROTATION_THRESHOLD).astype(np.float32)


def compute_reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Sparse reward ``(...)``: 0 where :func:`is_success`, else -1 (float32, as the reference)."""
    return np.asarray(is_success(achieved, desired) - 1.0)


# gymnasium's and gymnasium-robotics' helpers that reset and goal sampling use, the same
# operations in the same order (test_hand_env checks the results bit for bit), rather than
# imported: gymnasium-robotics registers every env it has on import and loads GLFW, 0.1-0.2 s
# of CPU in each process that steps a hand (a simulator node, an env worker).


def seeded_rng(seed: int | None) -> np.random.Generator:
    """Return the RNG of gymnasium's ``seeding.np_random(seed)``: PCG64 on its sequence."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))


def quat_mul(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Return the quaternion product ``q0 q1`` (4, w first), as ``rotations.quat_mul``."""
    w0, x0, y0, z0 = q0
    w1, x1, y1, z1 = q1
    return np.array([w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
                     w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                     w0 * y1 + y0 * w1 + z0 * x1 - x0 * z1,
                     w0 * z1 + z0 * w1 + x0 * y1 - y0 * x1])


def quat_from_angle_and_axis(angle: float, axis: np.ndarray) -> np.ndarray:
    """Return the unit quaternion of a rotation by ``angle`` about ``axis`` (3,).

    As gymnasium-robotics' ``quat_from_angle_and_axis``, without changing ``axis``.
    """
    axis = axis / np.linalg.norm(axis)
    quat = np.concatenate([[np.cos(angle / 2.0)], np.sin(angle / 2.0) * axis])
    return quat / np.linalg.norm(quat)


def _index_or_slice(indices: np.ndarray) -> slice | np.ndarray:
    """Return a slice where ``indices`` is a contiguous increasing run (a view reads faster)."""
    indices = np.asarray(indices, dtype=np.int64)
    if indices.size and np.array_equal(indices, np.arange(indices[0], indices[0] + indices.size)):
        return slice(int(indices[0]), int(indices[0]) + indices.size)
    return indices


def check_seed(seed: Any) -> int | None:
    """Return ``seed`` as a Python int (gymnasium accepts only those) or ``None``."""
    if seed is None:
        return None
    try:
        value = operator.index(seed)
    except TypeError:
        raise ValueError(f'seed must be a non-negative integer or None, got {seed!r}') from None
    if value < 0:
        raise ValueError(f'seed must be a non-negative integer or None, got {seed!r}')
    return int(value)


@dataclasses.dataclass
class HandEnvState:
    """A snapshot of a :class:`HandEnv`, enough to publish it and to continue it exactly.

    Attributes:
        qpos, qvel, time: the MuJoCo positions, velocities and simulated time.
        goal: the desired object pose (7).
        step_count: steps taken in the current episode.
        integration: ``mj_getState(..., mjSTATE_INTEGRATION)`` (adds ctrl and the solver's
            warm start, which later steps depend on); ``None`` to restore from qpos/qvel/time.
        rng_state: the RNG's ``bit_generator.state``, or ``None`` to leave the RNG as it is.
    """

    qpos: np.ndarray
    qvel: np.ndarray
    time: float
    goal: np.ndarray
    step_count: int
    integration: np.ndarray | None = None
    rng_state: dict[str, Any] | None = None


class HandEnv:
    """One Shadow hand task on MuJoCo, numerically identical to the gymnasium-robotics env.

    ``reset(seed)`` / ``step(action)`` mirror ``gymnasium.make(<task's id>)`` with its
    100-step TimeLimit: reset returns the observation dict, step returns
    ``(obs, reward, terminated, truncated, {'is_success': float})``. The env never terminates;
    ``truncated`` is true from the 100th step of an episode on (stepping on is allowed, as with
    gymnasium's TimeLimit). ``seed`` given here seeds the RNG like a first ``reset(seed=...)``
    would; ``reset()`` without a seed continues the RNG.

    Attributes:
        task: the task's :class:`~magcla_ros.core.env.tasks.TaskSpec`.
        model, data: the env's own ``mujoco.MjModel`` and ``mujoco.MjData``.
        partition: the hand's agents (``partition_from_model(model)``).
        np_random: the ``numpy.random.Generator`` that draws initial poses and goals.
        ctrl_low, ctrl_high, ctrl_center, ctrl_half_range: the actuators' ctrlrange, (20,).
    """

    obs_dim: int = OBS_DIM
    goal_dim: int = GOAL_DIM
    action_dim: int = ACTION_DIM

    def __init__(self, task: str | TaskSpec, seed: int | None = None) -> None:
        self.task: TaskSpec = get_task(task)
        if (self.task.target_rotation not in ROTATION_MODES
                or self.task.target_position != 'ignore'):
            raise ValueError(
                f'task {self.task.name!r}: HandEnv implements target_rotation in '
                f'{ROTATION_MODES} with target_position "ignore"')
        self.model = mujoco.MjModel.from_xml_path(str(self.task.model_path))
        self.data = mujoco.MjData(self.model)
        model, data = self.model, self.data
        if model.nu != ACTION_DIM or model.na != 0 or model.nmocap != 0:
            raise ValueError(
                f'{self.task.model_path}: expected {ACTION_DIM} position actuators without '
                f'activations or mocap bodies, got nu={model.nu} na={model.na} '
                f'nmocap={model.nmocap}')
        if abs(model.opt.timestep * N_SUBSTEPS - CONTROL_DT) > 1e-12:
            raise ValueError(
                f'{self.task.model_path}: timestep {model.opt.timestep} x {N_SUBSTEPS} '
                f'substeps is not {CONTROL_DT} s')

        joint_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
                       for j in range(model.njnt)]
        robot_joints = [j for j, name in enumerate(joint_names)
                        if name and name.startswith(ROBOT_JOINT_PREFIX)]
        if any(model.jnt_type[j] not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
               for j in robot_joints):
            raise ValueError(f'{self.task.model_path}: robot joints must be 1-dof')
        object_joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)
        object_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, OBJECT_CENTER_SITE)
        if object_joint < 0 or object_site < 0 or \
                model.jnt_type[object_joint] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(
                f'{self.task.model_path}: needs a free joint {OBJECT_JOINT!r} and a site '
                f'{OBJECT_CENTER_SITE!r}')
        n_robot = len(robot_joints)
        if 2 * n_robot + 6 + GOAL_DIM != OBS_DIM:
            raise ValueError(f'{self.task.model_path}: {n_robot} robot joints, expected 24')
        self.robot_qpos_index = np.asarray(model.jnt_qposadr[robot_joints], dtype=np.int64)
        self.robot_qvel_index = np.asarray(model.jnt_dofadr[robot_joints], dtype=np.int64)
        object_qpos_adr = int(model.jnt_qposadr[object_joint])
        object_qvel_adr = int(model.jnt_dofadr[object_joint])
        self._robot_qpos = _index_or_slice(self.robot_qpos_index)
        self._robot_qvel = _index_or_slice(self.robot_qvel_index)
        self._object_qpos = slice(object_qpos_adr, object_qpos_adr + 7)
        self._object_qvel = slice(object_qvel_adr, object_qvel_adr + 6)
        self._object_site = object_site
        # Where each part lands in the 61-vector (robot qpos, robot qvel, object qvel, pose).
        self._obs_robot_qpos = slice(0, n_robot)
        self._obs_robot_qvel = slice(n_robot, 2 * n_robot)
        self._obs_object_qvel = slice(2 * n_robot, 2 * n_robot + 6)
        self._obs_achieved = slice(2 * n_robot + 6, OBS_DIM)

        ctrl_range = np.array(model.actuator_ctrlrange, dtype=np.float64)
        # The same expressions as MujocoHandEnv._set_action, so ctrl is bitwise the same.
        self.ctrl_low = ctrl_range[:, 0].copy()
        self.ctrl_high = ctrl_range[:, 1].copy()
        self.ctrl_half_range = (ctrl_range[:, 1] - ctrl_range[:, 0]) / 2.0
        self.ctrl_center = (ctrl_range[:, 1] + ctrl_range[:, 0]) / 2.0
        for array in (self.ctrl_low, self.ctrl_high, self.ctrl_half_range, self.ctrl_center):
            array.setflags(write=False)
        self.partition: HandPartition = partition_from_model(model)

        # The arrays MjData hands out view its buffers, which never move; keep them.
        self._qpos = data.qpos
        self._qvel = data.qvel
        self._ctrl = data.ctrl
        self._site_xpos = data.site_xpos

        # The reference's _env_setup (no initial_qpos for these tasks: just mj_forward), then
        # its snapshot that every reset starts from.
        mujoco.mj_forward(model, data)
        self._initial_time = float(data.time)
        self._initial_qpos = np.copy(data.qpos)
        self._initial_qvel = np.copy(data.qvel)

        self.np_random = seeded_rng(check_seed(seed))
        self._goal = np.zeros(GOAL_DIM)
        self._step_count = 0
        self._has_reset = False
        self._integration_size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION)

    # ------------------------------------------------------------------ public API

    @property
    def step_count(self) -> int:
        """Steps taken since the last reset."""
        return self._step_count

    @property
    def goal(self) -> np.ndarray:
        """The desired object pose (7,) of the current episode (a copy)."""
        return self._goal.copy()

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start an episode; ``seed`` re-seeds the RNG, ``None`` continues it. Returns the obs.

        Replays gymnasium-robotics' ``reset``: retry ``_reset_sim`` until the object rests on
        the palm, then sample the goal.
        """
        seed = check_seed(seed)
        if seed is not None:
            self.np_random = seeded_rng(seed)
        while not self._reset_sim():
            pass
        self._goal = self._sample_goal()
        self._step_count = 0
        self._has_reset = True
        return self.observation()

    def step(self, action: np.ndarray) -> tuple[
            dict[str, np.ndarray], float, bool, bool, dict[str, float]]:
        """Apply a normalized action (20,) for one 0.04 s step.

        Returns ``(obs, reward, terminated, truncated, {'is_success': ...})``. A wrong length or
        a NaN/inf entry raises ``ValueError`` and leaves the env untouched.
        """
        action = self.check_action(action)
        if not self._has_reset:
            raise RuntimeError('HandEnv.step() called before reset()')
        obs = np.empty(OBS_DIM)
        self._advance(self.action_to_ctrl(action), obs)
        achieved = obs[self._obs_achieved].copy()
        success = float(is_success(achieved, self._goal))
        return (
            {'observation': obs, 'achieved_goal': achieved, 'desired_goal': self._goal.copy()},
            success - 1.0,
            False,
            self._step_count >= EPISODE_STEPS,
            {'is_success': success},
        )

    def observation(self) -> dict[str, np.ndarray]:
        """Return the current observation dict (fresh arrays), as reset and step return it."""
        obs = np.empty(OBS_DIM)
        self._write_observation(obs)
        return {
            'observation': obs,
            'achieved_goal': obs[self._obs_achieved].copy(),
            'desired_goal': self._goal.copy(),
        }

    def check_action(self, action: Any) -> np.ndarray:
        """Return ``action`` as float64 (20,); ``ValueError`` for a wrong shape or NaN/inf."""
        try:
            array = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f'action must be {ACTION_DIM} numbers: {error}') from None
        if array.shape != (ACTION_DIM,):
            raise ValueError(
                f'action must have shape ({ACTION_DIM},), got shape {array.shape}')
        if not np.isfinite(array).all():
            bad = np.flatnonzero(~np.isfinite(array)).tolist()
            raise ValueError(f'action has NaN or inf entries at indices {bad}')
        return array

    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        """Position targets (..., 20) of normalized actions: clipped to [-1, 1], then mapped.

        Exactly the reference's ``np.clip`` to the action space and ``_set_action``.
        """
        action = np.clip(action, -1.0, 1.0)
        return np.clip(self.ctrl_center + action * self.ctrl_half_range,
                       self.ctrl_low, self.ctrl_high)

    def get_state(self, with_rng: bool = False) -> HandEnvState:
        """Snapshot the simulation, goal and step count (and the RNG if ``with_rng``)."""
        integration = np.empty(self._integration_size)
        mujoco.mj_getState(self.model, self.data, integration,
                           mujoco.mjtState.mjSTATE_INTEGRATION)
        return HandEnvState(
            qpos=self._qpos.copy(),
            qvel=self._qvel.copy(),
            time=float(self.data.time),
            goal=self._goal.copy(),
            step_count=self._step_count,
            integration=integration,
            rng_state=self.np_random.bit_generator.state if with_rng else None,
        )

    def set_state(self, state: HandEnvState) -> None:
        """Restore a :meth:`get_state` snapshot; continuing from it repeats the same numbers.

        With ``state.integration`` of ``None`` (a state that came over the wire) qpos, qvel and
        time are set and everything else of the simulation is kept.
        """
        qpos = np.asarray(state.qpos, dtype=np.float64)
        qvel = np.asarray(state.qvel, dtype=np.float64)
        goal = np.asarray(state.goal, dtype=np.float64)
        expected = {'qpos': (self.model.nq,), 'qvel': (self.model.nv,), 'goal': (GOAL_DIM,)}
        for name, value in (('qpos', qpos), ('qvel', qvel), ('goal', goal)):
            if value.shape != expected[name]:
                raise ValueError(
                    f'state.{name} must have shape {expected[name]}, got {value.shape}')
            if not np.isfinite(value).all():
                raise ValueError(f'state.{name} has NaN or inf entries')
        if state.integration is not None:
            integration = np.asarray(state.integration, dtype=np.float64)
            if integration.shape != (self._integration_size,):
                raise ValueError(
                    f'state.integration must have shape ({self._integration_size},), '
                    f'got {integration.shape}')
            mujoco.mj_setState(self.model, self.data, integration,
                               mujoco.mjtState.mjSTATE_INTEGRATION)
        else:
            self.data.time = float(state.time)
            self._qpos[:] = qpos
            self._qvel[:] = qvel
        # Derived quantities (poses, contacts) for readers; mj_forward leaves the warm start.
        mujoco.mj_forward(self.model, self.data)
        self._goal = goal.copy()
        self._step_count = int(state.step_count)
        if state.rng_state is not None:
            self.np_random.bit_generator.state = state.rng_state
        self._has_reset = True

    # ------------------------------------------------------------------ internals

    def _advance(self, ctrl: np.ndarray, obs_out: np.ndarray) -> None:
        """Set the position targets, run the 20 substeps, write the 61-vector to ``obs_out``."""
        self._ctrl[:] = ctrl
        mujoco.mj_step(self.model, self.data, nstep=N_SUBSTEPS)
        self._step_count += 1
        self._write_observation(obs_out)

    def _write_observation(self, obs_out: np.ndarray) -> None:
        """Write robot qpos, robot qvel, object qvel and object pose into ``obs_out`` (61,)."""
        qpos, qvel = self._qpos, self._qvel
        obs_out[self._obs_robot_qpos] = qpos[self._robot_qpos]
        obs_out[self._obs_robot_qvel] = qvel[self._robot_qvel]
        obs_out[self._obs_object_qvel] = qvel[self._object_qvel]
        obs_out[self._obs_achieved] = qpos[self._object_qpos]

    def _reset_sim(self) -> bool:
        """Replay MujocoManipulateEnv._reset_sim: place the object, settle, is it on the palm."""
        model, data, rng = self.model, self.data, self.np_random
        # Like the reference, no mj_resetData: ctrl and the solver's warm start carry over.
        data.time = self._initial_time
        self._qpos[:] = np.copy(self._initial_qpos)
        self._qvel[:] = np.copy(self._initial_qvel)
        mujoco.mj_forward(model, data)
        initial_qpos = self._qpos[self._object_qpos].copy()
        initial_pos, initial_quat = initial_qpos[:3], initial_qpos[3:]

        initial_quat = quat_mul(initial_quat, self._random_rotation())
        initial_pos += rng.normal(size=3, scale=INITIAL_POSITION_NOISE)
        initial_quat /= np.linalg.norm(initial_quat)
        self._qpos[self._object_qpos] = np.concatenate([initial_pos, initial_quat])

        settle_ctrl = self.action_to_ctrl(np.zeros(ACTION_DIM))
        for _ in range(SETTLE_STEPS):
            self._ctrl[:] = settle_ctrl
            try:
                mujoco.mj_step(model, data, nstep=N_SUBSTEPS)
            except Exception:  # the reference treats any simulation error as a failed reset
                return False
        mujoco.mj_forward(model, data)
        return bool(self._site_xpos[self._object_site, 2] > ON_PALM_MIN_HEIGHT)

    def _random_rotation(self) -> np.ndarray:
        """Draw a rotation as the reference does (angle first, then the axis for 'xyz')."""
        angle = self.np_random.uniform(-np.pi, np.pi)
        if self.task.target_rotation == 'z':
            axis = np.array(Z_AXIS)
        else:  # 'xyz'
            axis = self.np_random.uniform(-1.0, 1.0, size=3)
        return quat_from_angle_and_axis(angle, axis)

    def _sample_goal(self) -> np.ndarray:
        """Replay MujocoManipulateEnv._sample_goal: the object's position, a random rotation."""
        target_pos = self._qpos[self._object_qpos][:3].copy()
        target_quat = self._random_rotation()
        target_quat /= np.linalg.norm(target_quat)
        return np.concatenate([target_pos, target_quat])
