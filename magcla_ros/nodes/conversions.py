"""Messages <-> numpy for the graph, with validation; pure functions, no node, no graph.

The observation travels bit for bit (every field is float64 and copied, never recomputed):

| obs slice | message field |
|---|---|
| 0:24 robot joint positions | ``/hand/joint_states`` ``position`` (24 names, model order) |
| 24:48 robot joint velocities | ``/hand/joint_states`` ``velocity`` |
| 48:51 object linear velocity | ``/object/odom`` ``twist.twist.linear`` |
| 51:54 object angular velocity | ``/object/odom`` ``twist.twist.angular`` |
| 54:57 object position | ``/object/odom`` ``pose.pose.position`` |
| 57:61 object quaternion w, x, y, z | ``/object/odom`` ``pose.pose.orientation`` (x, y, z, w) |

The goal (7) is ``/object/goal_pose`` the same way. ``/agents/observation`` carries all of a
step's inputs of the agents in one ``std_msgs/Float64MultiArray`` (see
:func:`observation_message`): one message per step instead of four, because every received
message costs an agent more CPU than its actor does. Commands and effective actions are
``sensor_msgs/JointState`` with the agent's actuator names (without ``robot0:``) and the
*normalized* action in ``position`` (in [-1, 1], the policy's output, not radians).

Every message is stamped with its step: a *tick* counts steps over the whole run,
``tick = episode * TICKS_PER_EPISODE + step`` (step 0..100; step 100 is the terminal state of an
episode; :mod:`magcla_ros.core.env.observation`, with the observation's sizes and names), and
``stamp = tick * 0.04 s`` exactly in integer nanoseconds. So ``/clock`` never goes backwards,
and the stamp alone says the episode and the step.

Every ``*_from_*`` function raises :class:`MessageError` on anything that must not reach
MuJoCo: wrong names or count, NaN/inf, out-of-range actions, a stamp that is no step or not the
expected one.
"""
from __future__ import annotations

import array
import json
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from magcla_ros.core.env.fault_schedule import (
    FaultSchedule, format_fault_schedule, format_faults, parse_fault_schedule)
from magcla_ros.core.env.hand import HandPartition, NO_FAULT
from magcla_ros.core.env.observation import (GOAL_DIM, N_ROBOT_JOINTS, OBS_DIM, split_tick,
                                             STEP_NS)
from magcla_ros.core.env.tasks import CONTROL_DT

WORLD_FRAME = 'world'
OBJECT_FRAME = 'object'
MAX_ABS_STATE = 1e6
"""A state entry beyond this is no physical value (a corrupted message)."""


class MessageError(ValueError):
    """A message that must be rejected; the text says what is wrong with it."""


# ---------------------------------------------------------------- ticks and stamps

def tick_to_stamp(tick: int) -> Time:
    """``builtin_interfaces/Time`` of a tick: ``tick * 0.04 s``, exact."""
    sec, nanosec = divmod(int(tick) * STEP_NS, 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def stamp_to_tick(stamp: Time) -> int:
    """Tick of a stamp; :class:`MessageError` if it is negative or not on a step boundary."""
    if not 0 <= int(stamp.nanosec) < 1_000_000_000:
        raise MessageError(f'stamp nanosec {stamp.nanosec} is not below 1e9')
    total = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    tick, rest = divmod(total, STEP_NS)
    if total < 0 or rest:
        raise MessageError(
            f'stamp {stamp.sec}.{stamp.nanosec:09d} s is not a step (a multiple of '
            f'{CONTROL_DT} s)')
    return tick


def clock_message(tick: int) -> Clock:
    """``/clock`` at ``tick``."""
    return Clock(clock=tick_to_stamp(tick))


# ---------------------------------------------------------------- helpers

def _float_array(values: np.ndarray) -> array.array:
    """``array('d')`` with the exact float64 bytes of ``values`` (fast field assignment)."""
    out = array.array('d')
    out.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return out


def _doubles(field: Any, what: str, count: int) -> np.ndarray:
    """Return the float64 entries of a sequence field; check count and finiteness."""
    values = np.array(field, dtype=np.float64)
    if values.shape != (count,):
        raise MessageError(f'{what}: expected {count} values, got {values.size}')
    if not np.isfinite(values).all():
        bad = np.flatnonzero(~np.isfinite(values)).tolist()
        raise MessageError(f'{what}: NaN or inf at indices {bad}')
    return values


def _order(names: Sequence[str], expected: Sequence[str], what: str) -> np.ndarray | None:
    """Index array that sorts ``names`` into ``expected`` order (None: already in order)."""
    names = list(names)
    if names == list(expected):
        return None
    if len(names) != len(expected) or sorted(names) != sorted(expected):
        missing = sorted(set(expected) - set(names))
        extra = sorted(set(names) - set(expected))
        raise MessageError(
            f'{what}: names do not match (expected {len(expected)}: {", ".join(expected)}; '
            f'got {len(names)}; missing {missing}, unexpected {extra})')
    index = {n: i for i, n in enumerate(names)}
    return np.array([index[n] for n in expected], dtype=np.int64)


def _check_tick(stamp: Time, expected_tick: int | None, what: str) -> int:
    tick = stamp_to_tick(stamp)
    if expected_tick is not None and tick != expected_tick:
        episode, step = split_tick(tick)
        want_episode, want_step = split_tick(expected_tick)
        raise MessageError(
            f'{what}: stamp is episode {episode} step {step}, expected episode '
            f'{want_episode} step {want_step}')
    return tick


def _check_pose_vector(values: np.ndarray, what: str) -> None:
    if not np.isfinite(values).all():
        raise MessageError(f'{what}: NaN or inf')
    if np.abs(values).max() > MAX_ABS_STATE:
        raise MessageError(f'{what}: value beyond {MAX_ABS_STATE:g}')
    norm = float(np.linalg.norm(values[3:7]))
    if not 0.5 < norm < 1.5:  # a rotation quaternion is unit; anything far off is corrupt
        raise MessageError(f'{what}: quaternion norm {norm:.3g} is not 1')


# ---------------------------------------------------------------- state (sim -> agents)

def state_messages(observation: np.ndarray, goal: np.ndarray, tick: int,
                   joint_names: Sequence[str]) -> tuple[JointState, Odometry, PoseStamped]:
    """Build the three state messages of one step: joint state, object odometry, goal pose."""
    observation = np.asarray(observation, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    if observation.shape != (OBS_DIM,) or goal.shape != (GOAL_DIM,):
        raise ValueError(f'expected obs ({OBS_DIM},) and goal ({GOAL_DIM},), got '
                         f'{observation.shape} and {goal.shape}')
    n = len(joint_names)
    if n != N_ROBOT_JOINTS:
        raise ValueError(f'expected {N_ROBOT_JOINTS} joint names, got {n}')
    stamp = tick_to_stamp(tick)
    joints = JointState()
    joints.header.stamp = stamp
    joints.header.frame_id = WORLD_FRAME
    joints.name = list(joint_names)
    joints.position = _float_array(observation[0:n])
    joints.velocity = _float_array(observation[n:2 * n])
    odom = Odometry()
    odom.header.stamp = stamp
    odom.header.frame_id = WORLD_FRAME
    odom.child_frame_id = OBJECT_FRAME
    velocity = observation[2 * n:2 * n + 6]
    write_pose(odom.pose.pose, observation[2 * n + 6:])
    twist = odom.twist.twist
    twist.linear.x, twist.linear.y, twist.linear.z = (float(v) for v in velocity[0:3])
    twist.angular.x, twist.angular.y, twist.angular.z = (float(v) for v in velocity[3:6])
    goal_pose = PoseStamped()
    goal_pose.header.stamp = stamp
    goal_pose.header.frame_id = WORLD_FRAME
    write_pose(goal_pose.pose, goal)
    return joints, odom, goal_pose


def write_pose(pose: Any, vector: np.ndarray) -> None:
    """Position + MuJoCo quaternion (w, x, y, z) -> geometry_msgs/Pose (x, y, z, w)."""
    p, q = pose.position, pose.orientation
    p.x, p.y, p.z = float(vector[0]), float(vector[1]), float(vector[2])
    q.w, q.x, q.y, q.z = float(vector[3]), float(vector[4]), float(vector[5]), float(vector[6])


def _read_pose(pose: Any) -> np.ndarray:
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z, q.w, q.x, q.y, q.z], dtype=np.float64)


def joints_from_message(joints: JointState, joint_names: Sequence[str]) -> np.ndarray:
    """obs[0:48] (positions, then velocities) of a joint state, checked."""
    n = len(joint_names)
    order = _order(joints.name, joint_names, 'joint state')
    positions = _doubles(joints.position, 'joint state position', n)
    velocities = _doubles(joints.velocity, 'joint state velocity', n)
    if order is not None:
        positions, velocities = positions[order], velocities[order]
    if max(np.abs(positions).max(), np.abs(velocities).max()) > MAX_ABS_STATE:
        raise MessageError(f'joint state: value beyond {MAX_ABS_STATE:g}')
    return np.concatenate([positions, velocities])


def object_from_message(odom: Odometry) -> np.ndarray:
    """obs[48:61] (velocity 6, then pose 7 with w first) of the object odometry, checked."""
    twist = odom.twist.twist
    velocity = np.array([twist.linear.x, twist.linear.y, twist.linear.z,
                         twist.angular.x, twist.angular.y, twist.angular.z], dtype=np.float64)
    if not np.isfinite(velocity).all() or np.abs(velocity).max() > MAX_ABS_STATE:
        raise MessageError('object odometry twist: NaN, inf or huge value')
    pose = _read_pose(odom.pose.pose)
    _check_pose_vector(pose, 'object odometry pose')
    return np.concatenate([velocity, pose])


def goal_from_message(goal_pose: PoseStamped) -> np.ndarray:
    """Return the goal (7) of a goal pose, checked."""
    goal = _read_pose(goal_pose.pose)
    _check_pose_vector(goal, 'goal pose')
    return goal


def observation_from_messages(joints: JointState, odom: Odometry, goal_pose: PoseStamped,
                              joint_names: Sequence[str], expected_tick: int | None = None
                              ) -> tuple[np.ndarray, np.ndarray, int]:
    """(obs (61,), goal (7,), tick) from the three state messages of one step.

    All three must carry the same step (and ``expected_tick`` if given).
    """
    tick = _check_tick(joints.header.stamp, expected_tick, 'joint state')
    _check_tick(odom.header.stamp, tick, 'object odometry')
    _check_tick(goal_pose.header.stamp, tick, 'goal pose')
    observation = np.concatenate([joints_from_message(joints, joint_names),
                                  object_from_message(odom)])
    return observation, goal_from_message(goal_pose), tick


OBSERVATION_SEGMENTS = ('tick', 'observation', 'desired_goal', 'previous_actions', 'disabled')
"""Labels of ``/agents/observation``'s layout dims, in data order (see observation_message).

A message of the first four only (a publisher from before ``disabled``) is read as one that does
not say which agents are held open."""
MAX_TICK = 2 ** 53
"""Ticks are exact in float64 below this."""


def observation_message(tick: int, observation: np.ndarray, goal: np.ndarray,
                        previous_actions: np.ndarray, disabled: np.ndarray
                        ) -> Float64MultiArray:
    """All inputs of the agents for one step in one message (``/agents/observation``).

    ``data`` is the concatenation of five segments, named and sized by ``layout.dim`` in this
    order: ``tick`` (1, the step as an exact float64 integer, since the message has no
    header), ``observation`` (61, float64 as MuJoCo computed it), ``desired_goal`` (7),
    ``previous_actions`` (what the hand executed at the previous step for all actuators in
    model order: the float32 values widened exactly; zeros at step 0) and ``disabled`` (one
    per agent of the hand's partition, in its order: 1.0 where the simulator holds that agent
    open at this step, what a ``fault_input`` actor reads). Each dim's ``stride`` equals its
    ``size``: the dims describe consecutive segments, not nested axes.
    """
    observation = np.asarray(observation, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    previous = np.asarray(previous_actions, dtype=np.float64)
    held_open = np.asarray(disabled, dtype=bool).astype(np.float64)
    if (observation.shape != (OBS_DIM,) or goal.shape != (GOAL_DIM,) or previous.ndim != 1
            or held_open.ndim != 1):
        raise ValueError(f'expected obs ({OBS_DIM},), goal ({GOAL_DIM},), 1-D previous '
                         f'actions and a 1-D disabled mask, got {observation.shape}, '
                         f'{goal.shape}, {previous.shape}, {held_open.shape}')
    message = Float64MultiArray()
    sizes = (1, OBS_DIM, GOAL_DIM, previous.size, held_open.size)
    message.layout.dim = [MultiArrayDimension(label=label, size=size, stride=size)
                          for label, size in zip(OBSERVATION_SEGMENTS, sizes)]
    message.data = _float_array(np.concatenate([[float(tick)], observation, goal, previous,
                                                held_open]))
    return message


def observation_from_array_message(message: Float64MultiArray, n_actuators: int,
                                   expected_tick: int | None = None,
                                   n_agents: int | None = None
                                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int,
                                              np.ndarray | None]:
    """(obs (61,), goal (7,), previous actions (n_actuators,), tick, disabled) of a message.

    ``disabled``: float32, 1 where that agent of the partition is held open at this step (of
    ``n_agents`` values if given, any number otherwise); None for a message without that
    segment (from a publisher before it). Checks the layout (labels, sizes), finiteness, the
    state's range and quaternions, the previous actions' range [-1, 1], the mask's values (0
    or 1) and the tick (an integer step, ``expected_tick`` if given).
    """
    dims = [(d.label, d.size) for d in message.layout.dim]
    sizes = (1, OBS_DIM, GOAL_DIM, n_actuators,
             dims[-1][1] if n_agents is None and len(dims) == 5 else n_agents)
    expected = list(zip(OBSERVATION_SEGMENTS, sizes))
    if dims not in (expected, expected[:-1]):
        wanted = [*expected[:-1], ('disabled', 'n agents' if n_agents is None else n_agents)]
        raise MessageError(f'observation: layout must be {wanted} (or without disabled), '
                           f'got {dims[:8]}{" ..." if len(dims) > 8 else ""}')
    sizes = sizes[:len(dims)]
    if message.layout.data_offset != 0:
        raise MessageError(f'observation: data_offset must be 0, got {message.layout.data_offset}')
    values = _doubles(message.data, 'observation data', sum(sizes))
    tick_value = values[0]
    if not (0 <= tick_value < MAX_TICK and tick_value == int(tick_value)):
        raise MessageError(f'observation: tick {tick_value!r} is not a step number')
    tick = int(tick_value)
    if expected_tick is not None and tick != expected_tick:
        raise MessageError(f'observation: tick {tick}, expected {expected_tick}')
    observation = values[1:1 + OBS_DIM]
    goal = values[1 + OBS_DIM:1 + OBS_DIM + GOAL_DIM]
    previous = values[1 + OBS_DIM + GOAL_DIM:1 + OBS_DIM + GOAL_DIM + n_actuators]
    disabled = None
    if len(sizes) == len(OBSERVATION_SEGMENTS):
        disabled = values[1 + OBS_DIM + GOAL_DIM + n_actuators:]
        if not np.isin(disabled, (0.0, 1.0)).all():
            raise MessageError('observation: disabled values must be 0 or 1')
        disabled = disabled.astype(np.float32)
    if np.abs(observation).max() > MAX_ABS_STATE:
        raise MessageError(f'observation: value beyond {MAX_ABS_STATE:g}')
    _check_pose_vector(observation[2 * N_ROBOT_JOINTS + 6:], 'observation object pose')
    _check_pose_vector(goal, 'observation goal')
    outside = np.flatnonzero(np.abs(previous) > 1.0)
    if outside.size:
        raise MessageError(f'observation: previous actions outside [-1, 1] at indices '
                           f'{outside.tolist()}')
    return observation, goal, previous, tick, disabled


# ---------------------------------------------------------------- actions (agents <-> sim)

def action_message(actuator_names: Sequence[str], actions: np.ndarray, tick: int) -> JointState:
    """Build an agent's command or an effective action: its actuators' normalized actions."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape != (len(actuator_names),):
        raise ValueError(f'expected {len(actuator_names)} actions, got shape {actions.shape}')
    message = JointState()
    message.header.stamp = tick_to_stamp(tick)
    message.name = list(actuator_names)
    message.position = _float_array(actions)
    return message


def actions_from_message(message: JointState, actuator_names: Sequence[str],
                         expected_tick: int | None = None) -> tuple[np.ndarray, int]:
    """(actions in ``actuator_names`` order, tick) of a command or effective action.

    Rejects wrong names or count, NaN/inf, values outside [-1, 1] and a wrong stamp.
    """
    tick = _check_tick(message.header.stamp, expected_tick, 'command')
    order = _order(message.name, actuator_names, 'command')
    actions = _doubles(message.position, 'command position', len(actuator_names))
    if order is not None:
        actions = actions[order]
    outside = np.flatnonzero(np.abs(actions) > 1.0)
    if outside.size:
        names = [actuator_names[i] for i in outside]
        raise MessageError(
            f'command: normalized actions must lie in [-1, 1]; {names} are '
            f'{actions[outside].tolist()}')
    return actions, tick


# ---------------------------------------------------------------- faults (the latched state)

def fault_state_message(requested: Iterable[str], schedule: FaultSchedule,
                        active: Iterable[str], partition: HandPartition) -> DiagnosticStatus:
    """Build the latched fault state: ``message`` is the active set; values hold the parts.

    ``requested`` is what ``/fault`` (or the parameter) asks for, ``schedule`` the per-episode
    schedule, ``active`` their union at the current step (for people and the recorder; the
    simulator recomputes it from the other two at every step).
    """
    active_text = format_faults(active, partition)
    return DiagnosticStatus(
        level=DiagnosticStatus.OK if active_text == NO_FAULT else DiagnosticStatus.WARN,
        name='faults',
        message=active_text,
        values=[KeyValue(key='active', value=active_text),
                KeyValue(key='requested', value=format_faults(requested, partition)),
                KeyValue(key='schedule', value=format_fault_schedule(schedule))])


def faults_from_state_message(message: DiagnosticStatus, partition: HandPartition
                              ) -> tuple[frozenset[str], FaultSchedule]:
    """Return (requested set, schedule) of a fault state; :class:`MessageError` if bad."""
    values = {kv.key: kv.value for kv in message.values}
    if 'requested' not in values:
        raise MessageError("fault state: no 'requested' value")
    try:
        requested = partition.parse_faults(values['requested'])
        schedule = parse_fault_schedule(values.get('schedule', ''), partition)
    except ValueError as error:
        raise MessageError(f'fault state: {error}') from None
    return requested, schedule


# ---------------------------------------------------------------- episode status

def episode_status_message(tick: int, values: Mapping[str, Any],
                           level: bytes = DiagnosticStatus.OK) -> DiagnosticArray:
    """``/episode/status``: one DiagnosticStatus 'episode' with key-values, stamped ``tick``.

    Values are written as JSON scalars (``true``, ``3``, ``"thumb"`` -> ``thumb``).
    """
    episode, step = split_tick(tick)
    items = {'episode': episode, 'step': step, 'tick': tick, **values}
    status = DiagnosticStatus(
        level=level, name='episode',
        message=f'episode {episode} step {step}',
        values=[KeyValue(key=k, value=v if isinstance(v, str) else json.dumps(v))
                for k, v in items.items()])
    array_msg = DiagnosticArray(status=[status])
    array_msg.header.stamp = tick_to_stamp(tick)
    return array_msg


def episode_status_values(message: DiagnosticArray) -> dict[str, Any]:
    """Key-values of an ``/episode/status`` message, JSON scalars decoded."""
    if len(message.status) != 1 or message.status[0].name != 'episode':
        raise MessageError("episode status: expected one status named 'episode'")
    out: dict[str, Any] = {}
    for kv in message.status[0].values:
        try:
            out[kv.key] = json.loads(kv.value)
        except (ValueError, RecursionError):  # not JSON, or nested beyond the parser's depth
            out[kv.key] = kv.value
    return out


def agent_diagnostics(stamp: Time, agents: Mapping[str, tuple[bool, str]]) -> DiagnosticArray:
    """``/diagnostics``: one status per agent, OK when alive, STALE with the reason if not."""
    message = DiagnosticArray()
    message.header.stamp = stamp
    for agent, (alive, text) in agents.items():
        message.status.append(DiagnosticStatus(
            level=DiagnosticStatus.OK if alive else DiagnosticStatus.STALE,
            name=f'magcla/agent/{agent}', hardware_id=agent, message=text))
    return message
