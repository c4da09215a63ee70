"""The task's MuJoCo hand put in a published state, and what then touches the object.

A state is what the graph publishes per step and what bags hold: the 24 joint positions, the
object's pose and the goal pose (position and quaternion w, x, y, z). :class:`PosedHand` puts
a private copy of the task's model in such a state and runs ``mj_forward``, which also finds
the contacts. Contacts depend only on positions, so the contacts of a recorded state are the
ones the simulator had in that state: a live run and its bag give the same answer.

``HandScene`` (the pictures) draws a :class:`PosedHand`; the motion analysis
(:mod:`magcla_ros.core.evaluation.motion`) asks it which agents' links touch the object. No
OpenGL here.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from magcla_ros.core.env.hand import partition_from_model
from magcla_ros.core.env.hand_env import GOAL_DIM, OBJECT_JOINT, OBS_DIM, ROBOT_JOINT_PREFIX

N_JOINTS = 24
"""Robot joints: HandEnv's observation is 24 positions, 24 velocities, object twist 6, pose 7."""
JOINT_POSITIONS = slice(0, N_JOINTS)
OBJECT_POSE = slice(OBS_DIM - GOAL_DIM, OBS_DIM)
GOAL_JOINT = 'target:joint'
OBJECT_BODY = 'object'
UNACTUATED = 'arm'
"""What a hand link is counted as when no actuator moves it or a link above it (the forearm)."""


class PosedHand:
    """The task's hand model, put in any published state.

    ``pose(joint_positions, object_pose, goal_pose)`` sets the state and runs ``mj_forward``;
    :meth:`object_contacts` then names the agents whose links touch the object.
    """

    def __init__(self, task: str = 'block') -> None:
        import mujoco

        from magcla_ros.core.env.tasks import get_task

        self.task = get_task(task)
        self.model = mujoco.MjModel.from_xml_path(str(self.task.model_path))
        self.data = mujoco.MjData(self.model)
        model = self.model
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or ''
                 for j in range(model.njnt)]
        # The observation's selection and order (HandEnv, gymnasium-robotics' robot_get_obs).
        robot = [j for j, name in enumerate(names) if name.startswith(ROBOT_JOINT_PREFIX)]
        if len(robot) != N_JOINTS:
            raise ValueError(f'{self.task.model_path}: {len(robot)} robot joints, expected '
                             f'{N_JOINTS}')
        self.joint_names = tuple(names[j] for j in robot)
        self._joint_qpos = np.asarray(model.jnt_qposadr[robot], dtype=np.int64)
        self._object_qpos = self._free_joint(OBJECT_JOINT)
        self._goal_qpos = self._free_joint(GOAL_JOINT)
        self._object_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
        if self._object_body < 0:
            raise ValueError(f'{self.task.model_path}: no body {OBJECT_BODY!r}')
        self.body_agents = _body_agents(model)
        """Hand body id -> the agent that moves it (``'arm'`` for the forearm)."""
        self.agents = (*partition_from_model(model).agents, UNACTUATED)
        """What :meth:`object_contacts` can name: the agents in partition order, then arm."""

    def _free_joint(self, name: str) -> slice:
        import mujoco

        joint = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if joint < 0 or self.model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f'{self.task.model_path}: no free joint {name!r}')
        address = int(self.model.jnt_qposadr[joint])
        return slice(address, address + 7)

    def pose(self, joint_positions: np.ndarray, object_pose: np.ndarray,
             goal_pose: np.ndarray | None = None,
             goal_offset: np.ndarray | None = None) -> None:
        """Put the hand in a state (24 joints, object pose 7, goal 7) and run ``mj_forward``.

        ``goal_offset`` shifts the drawn goal object (the pictures put it beside the hand); a
        state without a goal leaves the goal object where it was.
        """
        import mujoco

        qpos = self.data.qpos
        qpos[self._joint_qpos] = checked(joint_positions, N_JOINTS, 'joint positions')
        qpos[self._object_qpos] = checked(object_pose, GOAL_DIM, 'object pose')
        if goal_pose is not None:
            goal = checked(goal_pose, GOAL_DIM, 'goal pose')
            qpos[self._goal_qpos] = goal if goal_offset is None else goal + goal_offset
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def pose_observation(self, observation: np.ndarray,
                         goal_pose: np.ndarray | None = None) -> None:
        """Put the hand in the state of one HandEnv observation (61), with its goal (7)."""
        observation = checked(observation, OBS_DIM, 'observation')
        self.pose(observation[JOINT_POSITIONS], observation[OBJECT_POSE], goal_pose)

    def object_contacts(self) -> frozenset[str]:
        """Agents (and ``'arm'``) whose links touch the object in the current state."""
        data, model = self.data, self.model
        touching = set()
        for contact in data.contact[:data.ncon]:
            bodies = (int(model.geom_bodyid[contact.geom1]), int(model.geom_bodyid[contact.geom2]))
            if self._object_body in bodies:
                other = bodies[1] if bodies[0] == self._object_body else bodies[0]
                if other in self.body_agents:
                    touching.add(self.body_agents[other])
        return frozenset(touching)


def _body_agents(model: Any, hand_config: Mapping[str, Any] | None = None) -> dict[int, str]:
    """Map every hand body to the agent whose actuators move it (or a link above it).

    An actuator moves the joint it drives, or the joints of the tendon it pulls (the Shadow
    hand's coupled finger joints); a body belongs to the agent of the nearest body at or above
    it with such a joint. Hand bodies with none (the forearm) are ``'arm'``.
    """
    import mujoco

    partition = partition_from_model(model, hand_config)
    # The action vector is in the model's actuator order.
    actuator_agent = {int(index): agent for agent, indices in partition.agent_actuators.items()
                      for index in indices}
    joint_agent: dict[int, str] = {}
    for actuator, agent in actuator_agent.items():
        target = int(model.actuator_trnid[actuator, 0])
        if model.actuator_trntype[actuator] == mujoco.mjtTrn.mjTRN_JOINT:
            joint_agent[target] = agent
        elif model.actuator_trntype[actuator] == mujoco.mjtTrn.mjTRN_TENDON:
            first, count = int(model.tendon_adr[target]), int(model.tendon_num[target])
            for wrap in range(first, first + count):
                if model.wrap_type[wrap] == mujoco.mjtWrap.mjWRAP_JOINT:
                    joint_agent.setdefault(int(model.wrap_objid[wrap]), agent)
    body_agent: dict[int, str] = {}
    for joint, agent in joint_agent.items():
        body_agent.setdefault(int(model.jnt_bodyid[joint]), agent)
    agents: dict[int, str] = {}
    for body in range(1, model.nbody):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or ''
        if not name.startswith(ROBOT_JOINT_PREFIX):
            continue
        ancestor = body
        while ancestor > 0 and ancestor not in body_agent:
            ancestor = int(model.body_parentid[ancestor])
        agents[body] = body_agent.get(ancestor, UNACTUATED)
    return agents


def checked(values: Any, size: int, what: str) -> np.ndarray:
    """Return ``values`` as ``size`` finite float64 numbers, or raise ``ValueError``."""
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (size,):
        raise ValueError(f'{what}: expected {size} numbers, got shape {array.shape}')
    if not np.isfinite(array).all():
        raise ValueError(f'{what}: NaN or inf')
    return array
