"""Bad input (issue #8): every message, request, parameter and bag either works or is refused.

- Messages: property-based tests (hypothesis) of every message-to-array conversion against an
  independent statement of what is valid: an input converts exactly (the values bit for bit,
  reordered by name) or raises ``conversions.MessageError``, never another exception.
- ``/fault`` requests: unknown fingers, duplicates, empty strings, 1 MB strings.
- Parameters: unknown finger, missing model, a model of another layout or task, values of the
  wrong type: one clear line and exit code 2 (``spinning.run_node``), nothing left behind.
- Bags: garbage bytes on the graph's topics, status values of the wrong type, channels of
  unknown types and encodings: reported, never a crash.
"""
from __future__ import annotations

import json
import math
import pathlib
import subprocess
import sys
from typing import Any

import numpy as np
from domains import new_domain
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from hypothesis import given, HealthCheck, settings, strategies as st
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState

from magcla_ros.core.env import observation
from magcla_ros.core.env.hand import AGENT_NAMES, partition_from_model
from magcla_ros.core.env.tasks import load_hand_model
from magcla_ros.nodes import conversions as conv
from magcla_ros.nodes.conversions import MessageError

MODEL = load_hand_model('block')
NAMES = observation.HandNames.from_model(MODEL)
PARTITION = partition_from_model(MODEL)
THUMB = PARTITION.actuator_names_of('thumb')
LIMIT = conv.MAX_ABS_STATE
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])

# Floats of every kind: ordinary, at the limits, beyond them, NaN and inf.
special = st.sampled_from([0.0, -0.0, 1.0, -1.0, 1.0000000000000002, -1.0000001, LIMIT,
                           -LIMIT, LIMIT * 1.0000001, 1e300, -1e308, 5e-324, math.nan, math.inf,
                           -math.inf])
any_float = st.one_of(special, st.floats(-1.0, 1.0), st.floats(-2e6, 2e6),
                      st.floats(allow_nan=True, allow_infinity=True))
stamps = st.one_of(
    st.integers(0, 10 ** 7).map(conv.tick_to_stamp),
    st.builds(Time, sec=st.integers(-2 ** 31, 2 ** 31 - 1), nanosec=st.integers(0, 2 ** 32 - 1)))


def total_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def tick_or_none(stamp: Time, expected: int | None) -> int | None:
    """The tick a stamp must give, or None if it must be refused (not a step, stale, future)."""
    total = total_ns(stamp)
    # A stamp whose nanosec is not below 1e9 is not normalized: refused, whatever it adds up to.
    if stamp.nanosec >= 10 ** 9 or total < 0 or total % observation.STEP_NS:
        return None
    tick = total // observation.STEP_NS
    return None if expected is not None and tick != expected else tick


def same_names(names: list[str], expected: tuple[str, ...]) -> bool:
    return sorted(names) == sorted(expected)


@st.composite
def named_values(draw: st.DrawFn, expected: tuple[str, ...], fields: int = 1
                 ) -> tuple[list[str], list[list[float]]]:
    """Names and value lists: often valid, else wrong names, counts or values."""
    names = list(draw(st.permutations(expected)))
    values = [[draw(st.floats(-1.0, 1.0)) for _ in expected] for _ in range(fields)]
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(['value', 'drop', 'extra', 'rename', 'duplicate',
                                     'count', 'empty']))
        field = draw(st.integers(0, fields - 1))
        if kind == 'value' and values[field]:
            values[field][draw(st.integers(0, len(values[field]) - 1))] = draw(any_float)
        elif kind == 'drop' and names:
            names.pop(draw(st.integers(0, len(names) - 1)))
        elif kind == 'extra':
            names.append(draw(st.sampled_from(['A_FFJ3', 'robot0:WRJ0', '', 'x' * 100])))
        elif kind == 'rename' and names:
            names[draw(st.integers(0, len(names) - 1))] = draw(st.text(max_size=12))
        elif kind == 'duplicate' and len(names) > 1:
            names[0] = names[1]
        elif kind == 'count':
            values[field] = values[field][:draw(st.integers(0, len(values[field])))]
            values[field] += [0.0] * draw(st.integers(0, 2))
        elif kind == 'empty':
            names, values = [], [[] for _ in range(fields)]
    return names, values


def reordered(names: list[str], values: list[float], expected: tuple[str, ...]) -> np.ndarray:
    index = {n: i for i, n in enumerate(names)}
    return np.array([values[index[n]] for n in expected], dtype=np.float64)


@SETTINGS
@given(named_values(THUMB), stamps, st.one_of(st.none(), st.integers(0, 10 ** 7)))
def test_commands_convert_exactly_or_raise_message_error(
        named: tuple[list[str], list[list[float]]], stamp: Time, expected: int | None) -> None:
    names, (positions,) = named
    message = JointState(name=names, position=positions)
    message.header.stamp = stamp
    tick = tick_or_none(stamp, expected)
    valid = tick is not None and same_names(names, THUMB) and len(positions) == len(THUMB)
    if valid:
        want = reordered(names, positions, THUMB)
        valid = bool(np.isfinite(want).all() and np.abs(want).max() <= 1.0)
    if not valid:
        with pytest.raises(MessageError):
            conv.actions_from_message(message, THUMB, expected_tick=expected)
        return
    actions, got_tick = conv.actions_from_message(message, THUMB, expected_tick=expected)
    assert got_tick == tick and actions.tobytes() == want.tobytes()


@SETTINGS
@given(named_values(NAMES.joints, fields=2), stamps)
def test_joint_states_convert_exactly_or_raise_message_error(
        named: tuple[list[str], list[list[float]]], stamp: Time) -> None:
    names, (positions, velocities) = named
    message = JointState(name=names, position=positions, velocity=velocities)
    message.header.stamp = stamp
    n = len(NAMES.joints)
    valid = same_names(names, NAMES.joints) and len(positions) == len(velocities) == n
    if valid:
        want = np.concatenate([reordered(names, positions, NAMES.joints),
                               reordered(names, velocities, NAMES.joints)])
        valid = bool(np.isfinite(want).all() and np.abs(want).max() <= LIMIT)
    if not valid:
        with pytest.raises(MessageError):
            conv.joints_from_message(message, NAMES.joints)
        return
    assert conv.joints_from_message(message, NAMES.joints).tobytes() == want.tobytes()


def pose_is_valid(vector: np.ndarray) -> bool:
    if not np.isfinite(vector).all() or np.abs(vector).max() > LIMIT:
        return False
    return 0.5 < float(np.linalg.norm(vector[3:7])) < 1.5


pose_values = st.lists(st.one_of(any_float, st.floats(-0.6, 0.6)), min_size=7, max_size=7)


@SETTINGS
@given(pose_values, st.lists(any_float, min_size=6, max_size=6), stamps, stamps, stamps)
def test_odometry_goal_and_whole_state_convert_exactly_or_raise(
        pose: list[float], twist: list[float], joints_stamp: Time, odom_stamp: Time,
        goal_stamp: Time) -> None:
    odom = Odometry()
    p, q = odom.pose.pose.position, odom.pose.pose.orientation
    p.x, p.y, p.z, q.w, q.x, q.y, q.z = pose
    t = odom.twist.twist
    t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z = twist
    goal = PoseStamped()
    goal.pose = odom.pose.pose
    pose_vector, twist_vector = np.array(pose), np.array(twist)
    twist_ok = bool(np.isfinite(twist_vector).all() and np.abs(twist_vector).max() <= LIMIT)
    if twist_ok and pose_is_valid(pose_vector):
        got = conv.object_from_message(odom)
        assert got.tobytes() == np.concatenate([twist_vector, pose_vector]).tobytes()
    else:
        with pytest.raises(MessageError):
            conv.object_from_message(odom)
    if pose_is_valid(pose_vector):
        assert conv.goal_from_message(goal).tobytes() == pose_vector.tobytes()
    else:
        with pytest.raises(MessageError):
            conv.goal_from_message(goal)

    # The three messages of a step together: every stamp must name the same step.
    obs = np.linspace(-0.5, 0.5, 61)
    obs[54:61] = [0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]
    joints, odom_ok, goal_ok = conv.state_messages(obs, obs[54:61], 0, NAMES.joints)
    joints.header.stamp, odom_ok.header.stamp = joints_stamp, odom_stamp
    goal_ok.header.stamp = goal_stamp
    tick = tick_or_none(joints_stamp, None)
    if tick is None or tick_or_none(odom_stamp, tick) is None or \
            tick_or_none(goal_stamp, tick) is None:
        with pytest.raises(MessageError):
            conv.observation_from_messages(joints, odom_ok, goal_ok, NAMES.joints)
    else:
        back, back_goal, back_tick = conv.observation_from_messages(
            joints, odom_ok, goal_ok, NAMES.joints)
        assert back.tobytes() == obs.tobytes() and back_tick == tick


OBSERVATION_LAYOUT = [('tick', 1), ('observation', 61), ('desired_goal', 7),
                      ('previous_actions', 20), ('disabled', 6)]
"""The layout the simulator publishes; without its last dim, a publisher's from before it."""


@st.composite
def observation_messages(draw: st.DrawFn) -> tuple[Any, list, list[float], int]:
    """``/agents/observation`` messages: valid ones, and ones broken in layout or values."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    with_mask = draw(st.booleans())
    layout = list(OBSERVATION_LAYOUT if with_mask else OBSERVATION_LAYOUT[:-1])
    if draw(st.integers(0, 4)) == 0:
        layout = draw(st.lists(st.tuples(st.sampled_from(
            ['tick', 'observation', 'desired_goal', 'previous_actions', 'disabled', '']),
            st.integers(0, 100)), max_size=6))
    obs = np.linspace(-0.5, 0.5, 61)
    obs[54:61] = [0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]
    data = [float(draw(st.integers(0, 10 ** 6))), *obs, *obs[54:61],
            *[draw(st.floats(-1.0, 1.0)) for _ in range(20)],
            *[draw(st.sampled_from([0.0, 1.0])) for _ in range(6 if with_mask else 0)]]
    for _ in range(draw(st.integers(0, 3))):
        if data and draw(st.booleans()):
            data[draw(st.integers(0, len(data) - 1))] = draw(any_float)
        else:
            data = data[:draw(st.integers(0, len(data)))]
    offset = draw(st.sampled_from([0, 0, 0, 1]))
    message = Float64MultiArray(data=data)
    message.layout.dim = [MultiArrayDimension(label=label, size=size, stride=size)
                          for label, size in layout]
    message.layout.data_offset = offset
    return message, layout, data, offset


@SETTINGS
@given(observation_messages(), st.one_of(st.none(), st.integers(0, 10 ** 6)))
def test_observation_messages_convert_exactly_or_raise_message_error(
        drawn: tuple[Any, list, list[float], int], expected: int | None) -> None:
    message, layout, data, offset = drawn
    values = np.array(data, dtype=np.float64)
    with_mask = layout == OBSERVATION_LAYOUT
    valid = (layout in (OBSERVATION_LAYOUT, OBSERVATION_LAYOUT[:-1]) and offset == 0
             and values.size == (95 if with_mask else 89) and bool(np.isfinite(values).all()))
    if valid:
        tick_value = values[0]
        obs, goal, previous, mask = values[1:62], values[62:69], values[69:89], values[89:]
        valid = (0 <= tick_value < 2 ** 53 and tick_value == int(tick_value)
                 and (expected is None or int(tick_value) == expected)
                 and np.abs(obs).max() <= LIMIT and pose_is_valid(obs[54:61])
                 and pose_is_valid(goal) and np.abs(previous).max() <= 1.0
                 and all(v in (0.0, 1.0) for v in mask))
    if not valid:
        with pytest.raises(MessageError):
            conv.observation_from_array_message(message, 20, expected_tick=expected)
        return
    got_obs, got_goal, got_previous, got_tick, got_mask = conv.observation_from_array_message(
        message, 20, expected_tick=expected)
    assert got_tick == int(values[0])
    assert got_obs.tobytes() == obs.tobytes() and got_goal.tobytes() == goal.tobytes()
    assert got_previous.tobytes() == previous.tobytes()
    assert (got_mask is None) == (not with_mask)
    if with_mask:
        assert got_mask.tolist() == mask.tolist()
        # A reader that knows its number of agents refuses a mask of another length.
        assert conv.observation_from_array_message(message, 20, n_agents=6)[4] is not None
        with pytest.raises(MessageError, match='layout must be'):
            conv.observation_from_array_message(message, 20, n_agents=5)


@SETTINGS
@given(stamps)
def test_stamps_give_their_exact_step_or_raise_message_error(stamp: Time) -> None:
    tick = tick_or_none(stamp, None)
    if tick is None:
        with pytest.raises(MessageError, match='not a step|not below 1e9'):
            conv.stamp_to_tick(stamp)
    else:
        assert conv.stamp_to_tick(stamp) == tick
        assert tick * observation.STEP_NS == total_ns(stamp)


fault_words = st.one_of(st.sampled_from([*AGENT_NAMES, 'none', 'NONE', ' Thumb ', 'pinky', '',
                                         ' ']), st.text(max_size=8))


@st.composite
def fault_texts(draw: Any) -> tuple[str, frozenset[str] | None]:
    """A fault set's text and the set it names (None: it names something that is no finger).

    The set is drawn first and then written as a user may write it (any case, blanks around
    names, duplicates, any order); the expected value is the drawn set, not a parse of the text.
    """
    kind = draw(st.sampled_from(['fingers', 'none', 'unknown']))
    if kind == 'none':
        return draw(st.sampled_from(['none', 'NONE', ' None ', '', ' ', ',', ' , '])), frozenset()
    names = draw(st.lists(st.sampled_from(AGENT_NAMES), min_size=1, max_size=4))
    words = [draw(st.sampled_from([name, name.upper(), f' {name.title()} '])) for name in names]
    if kind == 'unknown':  # 'none' among fingers is no finger either
        words.insert(draw(st.integers(0, len(words))),
                     draw(st.sampled_from(['pinky', 'none', 'thumbs', 'x', 'Thumb.'])))
        return ','.join(words), None
    return ','.join(words), frozenset(names)


@st.composite
def schedule_texts(draw: Any) -> tuple[str, tuple | None]:
    """A fault schedule's text and the schedule it names (None: a bad step or fault set).

    Steps 0..EPISODE_STEPS are steps of an episode; a step given twice keeps its last set.
    """
    from magcla_ros.core.env.hand_env import EPISODE_STEPS

    entries = draw(st.lists(st.tuples(st.integers(-5, 120), fault_texts()), max_size=3))
    text = ';'.join(f'{step}:{faults}' for step, (faults, _) in entries)
    if any(not 0 <= step <= EPISODE_STEPS or names is None for step, (_, names) in entries):
        return text, None
    return text, tuple(sorted({step: names for step, (_, names) in entries}.items()))


ANY_OUTCOME = 'any'
"""For text drawn at random: it parses or is refused, never anything else."""


@SETTINGS
@given(st.one_of(st.none(), fault_texts(), st.text(max_size=30).map(lambda t: (t, ANY_OUTCOME))),
       st.one_of(st.none(), schedule_texts(),
                 st.text(max_size=30).map(lambda t: (t, ANY_OUTCOME))),
       st.text(max_size=30))
def test_fault_states_parse_or_raise_message_error(
        requested: tuple[str, Any] | None, schedule: tuple[str, Any] | None, other: str) -> None:
    items = [('other', other)]
    items += [('requested', requested[0])] if requested is not None else []
    items += [('schedule', schedule[0])] if schedule is not None else []
    message = DiagnosticStatus(name='faults', values=[KeyValue(key=k, value=v)
                                                      for k, v in items])
    if ANY_OUTCOME in [drawn[1] for drawn in (requested, schedule) if drawn is not None]:
        try:
            got_requested, got_schedule = conv.faults_from_state_message(message, PARTITION)
        except MessageError:
            return
        assert got_requested <= set(AGENT_NAMES)
        assert all(faults <= set(AGENT_NAMES) for _, faults in got_schedule)
        return
    if requested is None or requested[1] is None or (schedule is not None
                                                     and schedule[1] is None):
        with pytest.raises(MessageError):
            conv.faults_from_state_message(message, PARTITION)
        return
    assert conv.faults_from_state_message(message, PARTITION) == (
        requested[1], schedule[1] if schedule is not None else ())


# Values as the simulator writes them (JSON of a value; the expected value is that value) and
# text that no JSON value starts with ('@'), kept as text.
status_values = st.one_of(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=20),
              st.lists(st.integers(), max_size=3)).map(lambda value: (json.dumps(value), value)),
    st.text(max_size=30).map(lambda text: ('@' + text, '@' + text)))


@SETTINGS
@given(st.dictionaries(st.text(max_size=10), status_values, max_size=5),
       st.sampled_from(['episode', 'other']), st.integers(0, 2))
def test_episode_status_values_decode_or_raise_message_error(
        values: dict[str, tuple[str, Any]], name: str, count: int) -> None:
    status = DiagnosticStatus(name=name, values=[KeyValue(key=k, value=text)
                                                 for k, (text, _) in values.items()])
    message = DiagnosticArray(status=[status] * count)
    if count != 1 or name != 'episode':
        with pytest.raises(MessageError):
            conv.episode_status_values(message)
        return
    got = conv.episode_status_values(message)
    expected = {key: value for key, (_, value) in values.items()}
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, float) and math.isnan(value):  # NaN equals nothing, itself included
            assert isinstance(got[key], float) and math.isnan(got[key])
        else:
            assert got[key] == value and type(got[key]) is type(value), key


def test_deeply_nested_status_value_is_kept_as_text() -> None:
    # Deeper than the JSON parser goes (RecursionError) and unterminated: text, not a crash.
    for text in ('[' * 10 ** 5, '[' * 10 ** 5 + ']' * 10 ** 5):
        status = DiagnosticStatus(name='episode', values=[KeyValue(key='seed', value=text)])
        assert conv.episode_status_values(DiagnosticArray(status=[status])) == {'seed': text}


# ---------------------------------------------------------------- /fault requests

@SETTINGS
@given(st.one_of(st.lists(fault_words, max_size=6).map(','.join), st.text(max_size=300)))
def test_fault_requests_give_a_set_of_fingers_or_a_short_refusal(text: str) -> None:
    from magcla_ros.nodes.fault_node import MAX_REQUEST_CHARS, parse_request

    items = [s.strip().lower() for s in text.split(',') if s.strip()]
    try:
        faults = parse_request(text, PARTITION)
    except ValueError as error:
        assert len(text) > MAX_REQUEST_CHARS or not items or (
            items != ['none'] and not set(items) <= set(AGENT_NAMES))
        assert str(error)
        return
    assert len(text) <= MAX_REQUEST_CHARS
    assert faults == (frozenset() if items == ['none'] else frozenset(items))


def test_fault_requests_edge_cases() -> None:
    from magcla_ros.nodes.fault_node import parse_request, shorten

    assert parse_request('thumb,THUMB, thumb', PARTITION) == {'thumb'}  # duplicates collapse
    assert parse_request(' none ', PARTITION) == frozenset()
    for empty in ('', '   ', ',', ' , ,'):
        with pytest.raises(ValueError, match="empty request; name fingers, or send 'none'"):
            parse_request(empty, PARTITION)
    with pytest.raises(ValueError, match='unknown finger'):
        parse_request('none,thumb', PARTITION)  # 'none' is not a finger to add
    huge = 'thumb,' * 200_000  # 1.2 MB of valid names
    with pytest.raises(ValueError, match='1200000 characters') as refused:
        parse_request(huge, PARTITION)
    assert len(str(refused.value)) < 100
    warning = f'ignored /fault {shorten(repr(huge))}: {shorten(str(refused.value))}'
    assert len(warning) < 500 and '1200002 characters' in warning


# ---------------------------------------------------------------- bags

def status_bytes(values: dict[str, str], tick: int = 5) -> bytes:
    from rclpy.serialization import serialize_message

    message = DiagnosticArray(status=[DiagnosticStatus(
        name='episode', values=[KeyValue(key=k, value=v) for k, v in values.items()])])
    message.header.stamp = conv.tick_to_stamp(tick)
    return bytes(serialize_message(message))


def graph_bag(path: pathlib.Path, messages: list[tuple[str, bytes]]) -> pathlib.Path:
    from magcla_ros.bag.writer import BagWriter, qos_dict
    from magcla_ros.nodes import topics

    graph = topics.graph_topics(AGENT_NAMES, AGENT_NAMES)
    with BagWriter(path) as writer:
        for i, (topic, data) in enumerate(messages):
            writer.add_topic(topic, graph[topic][0], [qos_dict()])
            writer.write(topic, data, 1000 + i)
    return path


@pytest.mark.parametrize('values, reason', [
    ({'seed': '[1, 2]'}, 'seed'),           # a list: unhashable, crashed the reader
    ({'seed': 'abc'}, 'seed'),              # not JSON, kept as text: int() crashed the reader
    ({'seed': 'true'}, 'seed'),
    ({'seed': '[' * 10 ** 5}, 'seed'),     # nested beyond json's depth: kept as text
    ({'done': '"yes"'}, 'done'),
    ({'faults': '{"thumb": 1}'}, 'faults'),
])
def test_status_values_of_the_wrong_type_are_rejected_not_a_crash(
        tmp_path: pathlib.Path, values: dict[str, str], reason: str) -> None:
    from magcla_ros.bag.episodes import read_bag
    from magcla_ros.nodes import topics

    path = graph_bag(tmp_path / 'status.mcap', [
        (topics.EPISODE_STATUS, status_bytes({'seed': '7', 'done': 'false'}, 4)),
        (topics.EPISODE_STATUS, status_bytes(values, 5))])
    report = read_bag(path)
    assert report.read_error is None and report.messages == 2
    assert report.rejected == {topics.EPISODE_STATUS: 1}
    assert reason in report.first_errors[0]
    assert [e.seed for e in report.episodes] == [7] and report.used == []


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(['/hand/joint_states', '/object/odom',
                                           '/object/goal_pose', '/episode/status',
                                           '/agents/thumb/effective', '/agents/observation',
                                           '/agents/ring/command', '/clock']),
                          st.binary(max_size=200)), min_size=1, max_size=12),
       st.dictionaries(st.sampled_from(['seed', 'success', 'done', 'faults', 'stale_agents',
                                        'step']),
                       st.one_of(st.text(max_size=12), st.integers().map(str),
                                 st.sampled_from(['[]', '{}', 'null', 'NaN', '1e999', '"x"'])),
                       max_size=6))
def test_garbage_on_the_graph_topics_is_rejected_never_a_crash(
        tmp_path_factory: pytest.TempPathFactory, garbage: list[tuple[str, bytes]],
        status: dict[str, str]) -> None:
    from magcla_ros.bag.episodes import read_bag
    from magcla_ros.bag.report import info_text
    from magcla_ros.nodes import topics

    # One message that no decoder can take, whatever hypothesis draws beside it.
    empty = (topics.JOINT_STATES, b'')
    path = graph_bag(tmp_path_factory.mktemp('garbage') / 'garbage.mcap',
                     [*garbage, empty, (topics.EPISODE_STATUS, status_bytes(status))])
    report = read_bag(path, with_commands=True)
    assert report.read_error is None and report.messages == len(garbage) + 2
    assert report.rejected.get(topics.JOINT_STATES, 0) >= 1
    assert sum(report.rejected.values()) <= report.messages
    assert report.used == []  # nothing of this is a whole episode
    assert 'garbage.mcap' in info_text(report)


def test_channels_of_unknown_types_and_encodings_are_skipped_everywhere(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    from mcap.writer import Writer

    from magcla_ros.bag.episodes import read_bag
    from magcla_ros.bag.replay import replay
    from magcla_ros.cli import main
    from magcla_ros.nodes import topics

    path = tmp_path / 'foreign.mcap'
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='someone else')
        json_schema = writer.register_schema('evil/msg/Payload', 'jsonschema', b'{}')
        unknown = writer.register_schema('evil/msg/Payload', 'ros2msg', b'string data')
        channels = {
            topics.JOINT_STATES: writer.register_channel(topics.JOINT_STATES, 'json',
                                                         json_schema),
            '/no/schema': writer.register_channel('/no/schema', 'cdr', 0),
            '/evil': writer.register_channel('/evil', 'cdr', unknown),
        }
        for i, channel in enumerate(channels.values()):
            writer.add_message(channel, log_time=i, publish_time=i,
                               data=b'__import__("os").system("touch pwned")')
        writer.finish()
    report = read_bag(path)
    assert report.read_error is None and report.messages == 3
    assert report.foreign_topics == {
        topics.JOINT_STATES: 'type evil/msg/Payload, the graph publishes '
                             'sensor_msgs/msg/JointState',
        '/no/schema': 'not a topic of the graph', '/evil': 'not a topic of the graph'}
    assert main(['bag', 'info', str(path)]) == 0
    shown = capsys.readouterr().out.splitlines()
    for topic, why in report.foreign_topics.items():
        assert any(line.split()[0] == topic and f'(skipped: {why})' in line for line in shown)
    result = replay(path, domain_id=new_domain(), discovery_wait_s=0.0,
                    linger_s=0.0, say=lambda line: None)
    assert result.published == {} and set(result.skipped_topics) == set(channels)
    assert not (tmp_path / 'pwned').exists() and not pathlib.Path('pwned').exists()


# ---------------------------------------------------------------- parameters

@pytest.fixture(scope='module')
def models(model: pathlib.Path, tmp_path_factory: pytest.TempPathFactory
           ) -> dict[str, pathlib.Path]:
    """A MAGCLA (the session's) and a DDPG model of the hand, and one of the toy task."""
    from test_graph import export_untrained_model

    from magcla_ros.core.env.toy_task import make_toy_partition
    from magcla_ros.core.learning.layout import ObservationLayout
    from magcla_ros.core.learning.learner import MultiAgentDDPG
    from magcla_ros.core.learning.policy import export_policy
    from magcla_ros.core.learning.train_config import load_train_config

    root = tmp_path_factory.mktemp('models')
    toy = MultiAgentDDPG(ObservationLayout(make_toy_partition(), 'magcla', 4, 2),
                         load_train_config('smoke', {'task': 'toy'}), device='cpu')
    return {'magcla': model,
            'ddpg': export_untrained_model(root / 'ddpg', algo='ddpg'),
            'toy': export_policy(toy, root / 'toy', {'task': 'toy', 'replay': 'sher'})}


def run_all(commands: list[list[str]], env: dict[str, str]) -> list[subprocess.CompletedProcess]:
    """Run the commands two at a time (the machine's cores); their results in order."""
    results: list[subprocess.CompletedProcess] = []
    for start in range(0, len(commands), 2):
        running = [subprocess.Popen(c, env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
                   for c in commands[start:start + 2]]
        for command, process in zip(commands[start:start + 2], running):
            try:
                out, err = process.communicate(timeout=90)
            except subprocess.TimeoutExpired:
                process.kill()
                out, err = process.communicate()
            results.append(subprocess.CompletedProcess(command, process.returncode, out, err))
    return results


@pytest.mark.slow
def test_bad_parameters_exit_2_with_one_clear_line(models: dict[str, pathlib.Path],
                                                   tmp_path: pathlib.Path) -> None:
    from magcla_ros.launcher import graph_environment, node_command

    existing = tmp_path / 'existing.mcap'
    existing.write_bytes(b'somebody else\'s bag')
    magcla, ddpg, toy = (str(models[k]) for k in ('magcla', 'ddpg', 'toy'))
    cases = [
        ('agent_node', {'finger': 'pinky', 'model': magcla}, "the model has no agent 'pinky'"),
        ('agent_node', {'finger': 'thumb', 'model': str(tmp_path / 'none')},
         'no such model folder'),
        ('agent_node', {'finger': 'thumb', 'model': ddpg}, "the model has no agent 'thumb'"),
        ('agent_node', {'finger': 'a', 'model': toy}, "unknown task 'toy'"),
        ('agent_node', {'finger': 'thumb', 'model': magcla, 'noise': 'loud'},
         "expecting type 'DOUBLE'"),
        ('fault_node', {'faults': 'pinky'}, 'unknown finger(s) pinky'),
        ('fault_node', {'schedule': 'x:thumb'}, "fault schedule entry 'x:thumb'"),
        ('sim_node', {'agents': 'wrist,pinky'}, "unknown finger/agent 'pinky'"),
        ('sim_node', {'mode': 'fast'}, 'mode must be one of'),
        ('sim_node', {'seed': -1}, 'seed must not be negative, got -1'),
        ('agent_node', {'finger': 'thumb', 'model': magcla, 'noise': -0.5},
         'noise must not be negative, got -0.5'),
        ('recorder_node', {'compression': 'lz4', 'path': str(tmp_path / 'new.mcap')},
         "compression must be one of ['none', 'zstd']"),
        ('recorder_node', {'path': str(existing)}, 'File exists'),
    ]
    env = graph_environment(new_domain())
    commands = [node_command(node, parameters) for node, parameters, _ in cases]
    commands += [
        [sys.executable, '-m', 'magcla_ros.cli', 'launch', '--model', magcla, '--task', 'egg'],
        [sys.executable, '-m', 'magcla_ros.cli', 'launch', '--model', magcla,
         '--faults', 'thumb,pinky'],
        [sys.executable, '-m', 'magcla_ros.cli', 'launch', '--model', magcla,
         '--fault-schedule', '30:pinky'],
        [sys.executable, '-m', 'magcla_ros.cli', 'launch', '--model', magcla, '--seed', '-1'],
        [sys.executable, '-m', 'magcla_ros.cli', 'launch', '--model', magcla,
         '--stop-timeout', '0'],
    ]
    expected = [text for _, _, text in cases] + [
        'but the model', 'unknown finger(s) pinky',
        "unknown finger(s) pinky in fault 'pinky'", 'sim_node: seed must not be negative',
        '--stop-timeout must be positive, got 0.0']
    for result, text in zip(run_all(commands, env), expected):
        what = ' '.join(result.args[2:])
        assert result.returncode == 2, f'{what}: {result.returncode}\n{result.stderr}'
        assert text in result.stderr, f'{what}:\n{result.stderr}'
        assert 'Traceback' not in result.stderr, what
    assert not (tmp_path / 'new.mcap').exists()  # a refused recorder leaves no file
    assert existing.read_bytes() == b'somebody else\'s bag'


@pytest.mark.slow
def test_simulator_parameter_of_the_wrong_type_exits_2() -> None:
    from magcla_ros.launcher import graph_environment, node_command

    result = run_all([node_command('sim_node', {'episodes': 'many'})],
                     graph_environment(new_domain()))[0]
    assert result.returncode == 2 and "expecting type 'INTEGER'" in result.stderr
    assert 'Traceback' not in result.stderr


def agent_output_until_it_runs(command: list[str], env: dict[str, str]
                               ) -> tuple[int | None, str]:
    """Start an agent; return its exit code (None: it ran) and its output until then."""
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in process.stdout:
            lines.append(line)
            if 'actor of' in line:  # it loaded the actor and runs
                break
        process.wait(timeout=1.0)
    except subprocess.TimeoutExpired:
        pass
    finally:
        if process.poll() is None:
            process.kill()
        code = process.wait()
    return code, ''.join(lines)


@pytest.mark.slow
def test_agent_refuses_a_model_of_another_task_or_faults_it_cannot_read(
        model: pathlib.Path, tmp_path: pathlib.Path) -> None:
    import shutil

    from test_graph import export_untrained_model

    from magcla_ros.core.learning.policy import MANIFEST_FILE
    from magcla_ros.launcher import graph_environment, node_command

    egg = pathlib.Path(shutil.copytree(model, tmp_path / 'egg'))  # the session's, copied
    manifest = json.loads((egg / MANIFEST_FILE).read_text())
    manifest['task'] = 'egg'
    (egg / MANIFEST_FILE).write_text(json.dumps(manifest))
    # A model whose actors read each step's fault set, from topics that do not carry it.
    reading_faults = export_untrained_model(tmp_path / 'fault-input', fault_input=True)
    env = graph_environment(new_domain())
    for directory, inputs, text in (
            (egg, 'observation', "model task is 'egg', expected 'block'"),
            (reading_faults, 'topics', 'run it with inputs:=observation')):
        command = node_command('agent_node', {'finger': 'thumb', 'model': str(directory),
                                              'task': 'block', 'inputs': inputs})
        code, output = agent_output_until_it_runs(command, env)
        assert code == 2 and text in output, output
        assert 'Traceback' not in output


def test_the_graph_domain_is_the_option_else_ros_domain_id_else_free(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from magcla_ros.commands.launch import choose_domain
    from magcla_ros.core.files.config import ConfigError

    monkeypatch.setenv('ROS_DOMAIN_ID', '12')
    assert choose_domain(7) == 7
    assert choose_domain(None) == 12
    for bad in ('abc', '1.5', '0x10'):
        monkeypatch.setenv('ROS_DOMAIN_ID', bad)
        assert choose_domain(3) == 3  # an explicit --domain-id does not read it
        with pytest.raises(ConfigError, match='is not a whole number'):
            choose_domain(None)
    monkeypatch.delenv('ROS_DOMAIN_ID')
    from magcla_ros.launcher import MAX_DOMAIN_ID

    assert 1 <= choose_domain(None) <= MAX_DOMAIN_ID
