"""Messages <-> numpy of the graph, built directly (no graph): exact round trips, rejections."""
import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from magcla_ros.core.env import fault_schedule, observation
from magcla_ros.core.env.hand import partition_from_model
from magcla_ros.core.env.hand_env import HandEnv
from magcla_ros.core.env.tasks import load_hand_model
from magcla_ros.nodes import conversions as conv, markers
from magcla_ros.nodes.conversions import MessageError

MODEL = load_hand_model('block')
NAMES = observation.HandNames.from_model(MODEL)
PARTITION = partition_from_model(MODEL)
finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e5, max_value=1e5)


def unit_quaternion(values: np.ndarray) -> np.ndarray:
    out = np.array(values, dtype=np.float64)
    norm = np.linalg.norm(out[3:7])
    out[3:7] = out[3:7] / norm if norm > 1e-3 else [1.0, 0.0, 0.0, 0.0]
    return out


def real_observation(seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    env = HandEnv('block')
    obs = env.reset(seed)
    for _ in range(3):
        obs, *_ = env.step(np.full(20, 0.3))
    return obs['observation'], obs['desired_goal']


def test_names_of_the_model() -> None:
    assert len(NAMES.joints) == 24 and NAMES.joints[0] == 'robot0:WRJ1'
    assert all(n.startswith('robot0:') for n in NAMES.joints)
    assert NAMES.object_body > 0 and len(NAMES.bodies) > 20


def test_state_round_trip_is_bit_exact_on_a_real_observation() -> None:
    obs, goal = real_observation()
    tick = observation.tick_of(4, 17)
    joints, odom, goal_msg = conv.state_messages(obs, goal, tick, NAMES.joints)
    assert joints.header.stamp == odom.header.stamp == goal_msg.header.stamp
    stamp = joints.header.stamp
    assert (stamp.sec, stamp.nanosec) == divmod(tick * 40_000_000, 10 ** 9)
    back, back_goal, back_tick = conv.observation_from_messages(
        joints, odom, goal_msg, NAMES.joints, expected_tick=tick)
    assert back_tick == tick
    assert back.tobytes() == obs.tobytes() and back_goal.tobytes() == goal.tobytes()
    # The quaternion is reordered (MuJoCo w, x, y, z -> ROS x, y, z, w), not recomputed.
    assert odom.pose.pose.orientation.w == obs[57]
    assert odom.twist.twist.angular.z == obs[53]


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, 61, elements=finite), arrays(np.float64, 7, elements=finite),
       st.integers(0, 10 ** 7))
def test_state_round_trip_is_bit_exact_for_any_values(obs: np.ndarray, goal: np.ndarray,
                                                      tick: int) -> None:
    obs[54:61] = unit_quaternion(obs[54:61])
    goal = unit_quaternion(goal)
    messages = conv.state_messages(obs, goal, tick, NAMES.joints)
    back, back_goal, back_tick = conv.observation_from_messages(*messages, NAMES.joints)
    assert back.tobytes() == obs.tobytes()
    assert back_goal.tobytes() == goal.tobytes()
    assert back_tick == tick


def test_joint_names_in_another_order_are_reordered() -> None:
    obs, goal = real_observation()
    joints, odom, goal_msg = conv.state_messages(obs, goal, 5, NAMES.joints)
    permutation = np.random.default_rng(0).permutation(24)
    joints.name = [joints.name[i] for i in permutation]
    joints.position = [float(obs[i]) for i in permutation]
    joints.velocity = [float(obs[24 + i]) for i in permutation]
    back, _, _ = conv.observation_from_messages(joints, odom, goal_msg, NAMES.joints)
    assert back.tobytes() == obs.tobytes()


@pytest.mark.parametrize('corrupt, match', [
    (lambda j, o, g: setattr(j, 'name', j.name[:-1]), 'names do not match'),
    (lambda j, o, g: setattr(j, 'name', [*j.name[:-1], 'robot0:XXJ9']), 'unexpected'),
    (lambda j, o, g: setattr(j, 'position', list(j.position)[:-1]), 'expected 24 values'),
    (lambda j, o, g: setattr(j, 'velocity', [math.nan] + list(j.velocity)[1:]), 'NaN'),
    (lambda j, o, g: setattr(j, 'position', [math.inf] + list(j.position)[1:]), 'NaN or inf'),
    (lambda j, o, g: setattr(j, 'position', [1e9] + list(j.position)[1:]), 'beyond'),
    (lambda j, o, g: setattr(o.pose.pose.position, 'x', math.nan), 'NaN'),
    (lambda j, o, g: setattr(o.twist.twist.linear, 'y', math.inf), 'twist'),
    (lambda j, o, g: setattr(o.pose.pose.orientation, 'w', 7.0), 'quaternion norm'),
    (lambda j, o, g: setattr(g.pose.orientation, 'x', math.nan), 'goal pose'),
    (lambda j, o, g: setattr(o.header, 'stamp', conv.tick_to_stamp(6)), 'object odometry'),
    (lambda j, o, g: setattr(g.header, 'stamp', Time(sec=0, nanosec=123)), 'not a step'),
])
def test_malformed_state_is_rejected(corrupt, match: str) -> None:
    obs, goal = real_observation()
    joints, odom, goal_msg = conv.state_messages(obs, goal, 5, NAMES.joints)
    corrupt(joints, odom, goal_msg)
    with pytest.raises(MessageError, match=match):
        conv.observation_from_messages(joints, odom, goal_msg, NAMES.joints)


def test_state_from_the_wrong_step_is_rejected() -> None:
    obs, goal = real_observation()
    messages = conv.state_messages(obs, goal, observation.tick_of(1, 5), NAMES.joints)
    with pytest.raises(MessageError, match='episode 1 step 5, expected episode 1 step 6'):
        conv.observation_from_messages(*messages, NAMES.joints,
                                       expected_tick=observation.tick_of(1, 6))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, 61, elements=finite), arrays(np.float64, 7, elements=finite),
       arrays(np.float32, 20, elements=st.floats(-1, 1, width=32)), st.integers(0, 10 ** 9),
       st.lists(st.booleans(), min_size=6, max_size=6))
def test_observation_message_round_trip_is_bit_exact(obs: np.ndarray, goal: np.ndarray,
                                                     previous: np.ndarray, tick: int,
                                                     disabled: list[bool]) -> None:
    obs[54:61] = unit_quaternion(obs[54:61])
    goal = unit_quaternion(goal)
    message = conv.observation_message(tick, obs, goal, previous, disabled)
    back, back_goal, back_previous, back_tick, back_disabled = \
        conv.observation_from_array_message(message, 20, expected_tick=tick, n_agents=6)
    assert back.tobytes() == obs.tobytes() and back_goal.tobytes() == goal.tobytes()
    assert back_previous.astype(np.float32).tobytes() == previous.tobytes()
    assert back_tick == tick
    assert back_disabled.dtype == np.float32 and back_disabled.tolist() == [
        1.0 if held_open else 0.0 for held_open in disabled]


def test_an_observation_without_the_disabled_segment_reads_as_saying_nothing() -> None:
    """A publisher from before the mask: the rest reads as before, the mask as None."""
    obs, goal = real_observation()
    message = conv.observation_message(5, obs, goal, np.zeros(20, np.float32), [0] * 6)
    message.layout.dim = message.layout.dim[:-1]
    message.data = list(message.data)[:-6]
    back, back_goal, _, tick, disabled = conv.observation_from_array_message(message, 20)
    assert disabled is None and tick == 5
    assert back.tobytes() == obs.tobytes() and back_goal.tobytes() == goal.tobytes()


def _set_data(message, index: int, value: float) -> None:
    data = list(message.data)
    data[index] = value
    message.data = data


@pytest.mark.parametrize('corrupt, match', [
    (lambda m: setattr(m.layout.dim[3], 'size', 5), 'layout must be'),
    (lambda m: setattr(m.layout.dim[1], 'label', 'obs'), 'layout must be'),
    (lambda m: setattr(m.layout, 'dim', []), 'layout must be'),
    (lambda m: setattr(m.layout, 'data_offset', 3), 'data_offset'),
    (lambda m: setattr(m, 'data', list(m.data)[:-1]), 'expected 95 values'),
    (lambda m: setattr(m, 'data', []), 'expected 95 values'),
    (lambda m: setattr(m.layout.dim[4], 'label', 'faults'), 'layout must be'),
    (lambda m: _set_data(m, 1 + 61 + 7 + 20 + 2, 0.5), 'disabled values must be 0 or 1'),
    (lambda m: _set_data(m, 1 + 61 + 7 + 20, -1.0), 'disabled values must be 0 or 1'),
    (lambda m: _set_data(m, 0, 2.5), 'not a step number'),
    (lambda m: _set_data(m, 0, -1.0), 'not a step number'),
    (lambda m: _set_data(m, 0, 2.0 ** 60), 'not a step number'),
    (lambda m: _set_data(m, 0, 6.0), 'expected 5'),
    (lambda m: _set_data(m, 10, math.nan), 'NaN or inf'),
    (lambda m: _set_data(m, 30, math.inf), 'NaN or inf'),
    (lambda m: _set_data(m, 3, 1e9), 'beyond'),
    (lambda m: _set_data(m, 1 + 57, 5.0), 'quaternion norm'),
    (lambda m: _set_data(m, 1 + 61 + 3, 0.0) or _set_data(m, 1 + 61 + 4, 0.0)
     or _set_data(m, 1 + 61 + 5, 0.0) or _set_data(m, 1 + 61 + 6, 0.0), 'goal'),
    (lambda m: _set_data(m, 1 + 61 + 7 + 19, 1.01), r'outside \[-1, 1\] at indices \[19\]'),
])
def test_malformed_observation_message_is_rejected(corrupt, match: str) -> None:
    obs, goal = real_observation()
    message = conv.observation_message(5, obs, goal, np.zeros(20, np.float32), [0] * 6)
    corrupt(message)
    with pytest.raises(MessageError, match=match):
        conv.observation_from_array_message(message, 20, expected_tick=5)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float32, 5, elements=st.floats(-1, 1, width=32)), st.integers(0, 10 ** 7))
def test_action_round_trip_is_exact(actions: np.ndarray, tick: int) -> None:
    names = PARTITION.actuator_names_of('thumb')
    message = conv.action_message(names, actions, tick)
    back, back_tick = conv.actions_from_message(message, names, expected_tick=tick)
    assert back.astype(np.float32).tobytes() == actions.tobytes()
    assert back_tick == tick


def test_action_names_in_another_order_are_reordered() -> None:
    names = PARTITION.actuator_names_of('little')
    message = conv.action_message(names[::-1], np.array([0.4, 0.3, 0.2, 0.1]), 9)
    back, _ = conv.actions_from_message(message, names)
    assert back.tolist() == [0.1, 0.2, 0.3, 0.4]


@pytest.mark.parametrize('names, values, tick, match', [
    (('A_THJ4', 'A_THJ3'), [0.0, 0.0], 3, 'names do not match'),
    (('A_FFJ3', 'A_FFJ2', 'A_FFJ1', 'A_FFJ0', 'A_THJ0'), [0.0] * 5, 3, 'unexpected'),
    (None, [0.0, 0.0, math.nan, 0.0, 0.0], 3, 'NaN'),
    (None, [0.0, 0.0, 1.5, 0.0, 0.0], 3, r'\[-1, 1\]'),
    (None, [-1.0000001, 0.0, 0.0, 0.0, 0.0], 3, r'\[-1, 1\]'),
    (None, [0.0] * 5, 4, 'expected episode 0 step 3'),
])
def test_malformed_command_is_rejected(names, values, tick: int, match: str) -> None:
    own = PARTITION.actuator_names_of('thumb')
    message = conv.action_message(names or own, np.array(values), tick)
    with pytest.raises(MessageError, match=match):
        conv.actions_from_message(message, own, expected_tick=3)


def test_ticks_and_stamps() -> None:
    assert observation.STEP_NS == 40_000_000 and observation.TICKS_PER_EPISODE == 101
    assert observation.tick_of(0, 0) == 0 and observation.tick_of(2, 100) == 302
    assert observation.split_tick(303) == (3, 0)
    for tick in (0, 1, 25, 101, 10 ** 9):
        stamp = conv.tick_to_stamp(tick)
        assert conv.stamp_to_tick(stamp) == tick
        assert stamp.sec * 10 ** 9 + stamp.nanosec == tick * 40_000_000
    assert conv.clock_message(25).clock == Time(sec=1, nanosec=0)
    with pytest.raises(MessageError, match='not a step'):
        conv.stamp_to_tick(Time(sec=1, nanosec=1))
    # 0 s + 1.04e9 ns would be tick 26 if added up; a stamp's nanosec must stay below 1e9.
    with pytest.raises(MessageError, match='not below 1e9'):
        conv.stamp_to_tick(Time(sec=0, nanosec=1_040_000_000))
    with pytest.raises(ValueError):
        observation.tick_of(0, 101)


def test_fault_schedule() -> None:
    schedule = fault_schedule.parse_fault_schedule('60:none; 30:thumb,Index', PARTITION)
    assert schedule == ((30, frozenset({'thumb', 'index'})), (60, frozenset()))
    listed = fault_schedule.parse_fault_schedule(['30:thumb,index', '60:none'], PARTITION)
    assert listed == schedule
    assert fault_schedule.format_fault_schedule(schedule) == '30:index,thumb;60:none'
    assert fault_schedule.scheduled_faults(schedule, 29) == frozenset()
    assert fault_schedule.scheduled_faults(schedule, 30) == {'thumb', 'index'}
    assert fault_schedule.scheduled_faults(schedule, 99) == frozenset()
    assert fault_schedule.parse_fault_schedule('', PARTITION) == ()
    for bad in ('thumb', '30', '101:thumb', 'x:thumb', '30:pinky'):
        with pytest.raises(ValueError):
            fault_schedule.parse_fault_schedule(bad, PARTITION)


def test_fault_state_round_trip_and_rejection() -> None:
    schedule = fault_schedule.parse_fault_schedule('30:ring', PARTITION)
    message = conv.fault_state_message({'thumb'}, schedule, {'thumb', 'ring'}, PARTITION)
    assert message.message == 'thumb,ring' and message.name == 'faults'
    assert message.level == message.WARN
    assert conv.faults_from_state_message(message, PARTITION) == ({'thumb'}, schedule)
    cleared = conv.fault_state_message(set(), (), set(), PARTITION)
    assert cleared.message == 'none' and cleared.level == cleared.OK
    message.values[1].value = 'pinky'
    with pytest.raises(MessageError, match='pinky'):
        conv.faults_from_state_message(message, PARTITION)


def test_episode_status_and_diagnostics() -> None:
    message = conv.episode_status_message(observation.tick_of(3, 42), {
        'seed': 2 ** 31, 'success': True, 'faults': 'thumb', 'done': False})
    values = conv.episode_status_values(message)
    assert values == {'episode': 3, 'step': 42, 'tick': 345, 'seed': 2 ** 31, 'success': True,
                      'faults': 'thumb', 'done': False}
    assert conv.stamp_to_tick(message.header.stamp) == 345
    diagnostics = conv.agent_diagnostics(Time(), {'thumb': (True, 'ok'),
                                                  'index': (False, 'stale: no command')})
    assert [s.level for s in diagnostics.status] == [diagnostics.status[0].OK,
                                                     diagnostics.status[0].STALE]
    assert diagnostics.status[1].name == 'magcla/agent/index'


def test_markers_draw_the_hand_meshes_at_mujocos_geom_poses() -> None:
    import mujoco

    from magcla_ros.core.files.config import load_yaml
    from magcla_ros.core.viz.hand_meshes import mesh_directory, package_file, quat_rotate

    from rclpy.serialization import deserialize_message
    from visualization_msgs.msg import MarkerArray

    env = HandEnv('block')
    obs = env.reset(5)
    builder = markers.MarkerBuilder(MODEL)
    first = builder.update(env.data, obs['achieved_goal'], obs['desired_goal'], 3)
    obs = env.step(np.linspace(1, -1, 20))[0]
    data = builder.update(env.data, obs['achieved_goal'], obs['desired_goal'], 7)
    assert len(data) == len(first) and data != first  # the same message, other poses
    array = deserialize_message(data, MarkerArray)
    *hand, obj, goal = array.markers
    assert len(hand) == 23 and all(m.type == m.MESH_RESOURCE for m in hand)
    assert all(package_file(m.mesh_resource) is not None for m in hand)
    assert obj.type == obj.CUBE and obj.scale.x == pytest.approx(0.05)
    assert obj.pose.position.z == obs['achieved_goal'][2]
    assert goal.pose.orientation.w == obs['desired_goal'][3]
    beside = load_yaml('render.yaml')['goal_offset'][0]  # drawn beside the object
    assert beside > 0 and goal.pose.position.x == pytest.approx(obs['desired_goal'][0] + beside)
    assert all(conv.stamp_to_tick(m.header.stamp) == 7 for m in array.markers)
    # The palm's STL file drawn at its marker's pose covers MuJoCo's own vertices of the geom.
    palm = next(m for m in hand if m.mesh_resource.endswith('/palm.stl'))
    stl = (mesh_directory() / 'palm.stl').read_bytes()
    count = int.from_bytes(stl[80:84], 'little')
    facet = np.dtype([('n', '<f4', 3), ('v', '<f4', (3, 3)), ('a', '<u2')])
    facets = np.frombuffer(stl, dtype=facet, count=count, offset=84)
    vertices = facets['v'].reshape(-1, 3).astype(np.float64) * palm.scale.x
    p, q = palm.pose.position, palm.pose.orientation
    world = np.array([p.x, p.y, p.z]) + quat_rotate(
        np.tile([q.w, q.x, q.y, q.z], (len(vertices), 1)), vertices)
    geom = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, 'robot0:V_palm')
    mesh = env.model.geom_dataid[geom]
    start, n = env.model.mesh_vertadr[mesh], env.model.mesh_vertnum[mesh]
    rotation = env.data.geom_xmat[geom].reshape(3, 3)
    mujoco_world = env.data.geom_xpos[geom] + env.model.mesh_vert[start:start + n] @ rotation.T
    np.testing.assert_allclose(world.min(0), mujoco_world.min(0), atol=1e-6)
    np.testing.assert_allclose(world.max(0), mujoco_world.max(0), atol=1e-6)


def test_markers_draw_the_egg_as_an_ellipsoid_of_its_size() -> None:
    from rclpy.serialization import deserialize_message
    from visualization_msgs.msg import MarkerArray

    env = HandEnv('egg')
    obs = env.reset(2)
    data = markers.MarkerBuilder(env.model).update(env.data, obs['achieved_goal'],
                                                   obs['desired_goal'], 0)
    *_, obj, goal = deserialize_message(data, MarkerArray).markers
    for marker in (obj, goal):  # MuJoCo's half sizes 0.03, 0.03, 0.04
        assert marker.type == marker.SPHERE
        assert (marker.scale.x, marker.scale.y, marker.scale.z) == pytest.approx((0.06, 0.06,
                                                                                  0.08))
    assert goal.color.a < 1.0 == obj.color.a
