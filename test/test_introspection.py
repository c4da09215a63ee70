"""``magcla topic|service|node|param|interface``: ros2cli's verbs, without ros2cli.

The first half checks the pure logic (:mod:`magcla_ros.nodes.introspection`): messages to YAML
and back, every value checked against its field type, type names that import nothing else,
the reader QoS, the rate statistics, definitions printed as ``ros2 interface show`` does.
The second half (``slow``) runs the commands as their own processes against publishers,
subscribers and a service of this process, on a domain of their own, as a user would against a
running graph.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import pathlib
import subprocess
import sys
import threading
import time
import types
from typing import Any, Iterator

from domains import new_domain
import pytest
import yaml

from magcla_ros.bag.msgdefs import MessageDefinitionError, interface_class
from magcla_ros.cli import main as magcla
from magcla_ros.launcher import graph_environment
from magcla_ros.nodes.introspection import (
    MessageValueError, RateMeter, fill_message, format_message, format_rate, message_to_data,
    parameter_text, parse_values, subscription_qos, topic_lines)


BIN = pathlib.Path(sys.executable).parent


def round_trip(message: Any) -> Any:
    """Serialize and deserialize: what a subscriber would get of the message."""
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(message), type(message))


def test_a_filled_message_is_what_the_yaml_said_and_serializes() -> None:
    from sensor_msgs.msg import JointState

    message = fill_message(JointState(), parse_values(
        '{header: {stamp: {sec: 3, nanosec: 7}, frame_id: world}, name: [a, b], '
        'position: [1, 2.5]}'))
    received = round_trip(message)
    assert received.header.stamp.sec == 3 and received.header.stamp.nanosec == 7
    assert received.header.frame_id == 'world'
    assert list(received.name) == ['a', 'b']
    assert list(received.position) == [1.0, 2.5]  # the integer 1 became a double
    assert list(received.velocity) == []  # fields not named keep their defaults
    assert message_to_data(received) == {
        'header': {'stamp': {'sec': 3, 'nanosec': 7}, 'frame_id': 'world'},
        'name': ['a', 'b'], 'position': [1.0, 2.5], 'velocity': [], 'effort': []}


def test_nested_lists_octets_bytes_and_fixed_arrays_are_filled() -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovariance
    from sensor_msgs.msg import CompressedImage

    array = round_trip(fill_message(DiagnosticArray(), parse_values(
        '{status: [{level: 2, name: x, values: [{key: k, value: v}]}, {name: y}]}')))
    assert [s.name for s in array.status] == ['x', 'y']
    assert array.status[0].level == b'\x02' and array.status[0].values[0].key == 'k'
    assert message_to_data(array)['status'][0]['level'] == 2  # an octet reads as a number

    image = round_trip(fill_message(CompressedImage(), {'format': 'jpeg', 'data': [0, 255, 7]}))
    assert bytes(image.data) == b'\x00\xff\x07'

    covariance = [float(i) for i in range(36)]
    pose = round_trip(fill_message(PoseWithCovariance(), {'covariance': covariance}))
    assert list(pose.covariance) == covariance


@pytest.mark.parametrize('values, says', [
    ({'nme': 1}, "nme: JointState has no such field (fields: header, name, position"),
    ({'position': ['a']}, "position[0]: expected a number (double), got 'a'"),
    ({'position': 1.0}, 'position: expected a list (sequence<double>), got 1.0'),
    ({'position': [True]}, 'position[0]: expected a number (double), got True'),
    ({'name': 'thumb'}, "name: expected a list (sequence<string>), got 'thumb'"),
    ({'name': [3]}, 'name[0]: expected a string, got 3'),
    ({'header': 3}, 'header: expected a mapping of fields, got 3'),
    ({'header': {'stamp': {'sec': 1.5}}}, 'header.stamp.sec: expected an integer (int32)'),
    ({'header': {'stamp': {'nanosec': -1}}},
     "header.stamp.nanosec: -1 is outside uint32's range 0..4294967295"),
    ({'header': {'stamp': {'sec': 2**31}}}, "header.stamp.sec: 2147483648 is outside int32's"),
])
def test_a_value_that_does_not_fit_names_its_field(values: dict[str, Any], says: str) -> None:
    from sensor_msgs.msg import JointState

    message = JointState()
    with pytest.raises(MessageValueError) as raised:
        fill_message(message, values)
    assert says in str(raised.value)


def test_booleans_octets_floats_and_fixed_sizes_are_checked() -> None:
    from diagnostic_msgs.msg import DiagnosticStatus
    from geometry_msgs.msg import PoseWithCovariance
    from std_msgs.msg import Bool, Float32

    with pytest.raises(MessageValueError, match='data: expected true or false, got 1'):
        fill_message(Bool(), {'data': 1})
    with pytest.raises(MessageValueError, match="level: 300 is outside octet's range 0..255"):
        fill_message(DiagnosticStatus(), {'level': 300})
    with pytest.raises(MessageValueError, match=r'data: 1e\+300 does not fit a float32'):
        fill_message(Float32(), {'data': 1e300})
    assert math.isinf(fill_message(Float32(), {'data': float('inf')}).data)
    with pytest.raises(MessageValueError, match=r'covariance: expected 36 elements \(double'):
        fill_message(PoseWithCovariance(), {'covariance': [0.0] * 35})


def test_values_are_yaml_of_a_mapping_and_no_tag_constructs_anything(
        tmp_path: pathlib.Path) -> None:
    assert parse_values('') == {} and parse_values('{}') == {}
    assert parse_values('{data: thumb}') == parse_values('data: thumb') == {'data': 'thumb'}
    with pytest.raises(MessageValueError, match='must be a YAML mapping of fields'):
        parse_values('[1, 2]')
    with pytest.raises(MessageValueError, match='no YAML'):
        parse_values('{data: [}')
    marker = tmp_path / 'ran'
    with pytest.raises(MessageValueError, match='no YAML'):
        parse_values(f"!!python/object/apply:os.system ['touch {marker}']")
    assert not marker.exists()


def test_yaml_of_a_message_cuts_long_arrays_and_strings_as_ros2_topic_echo() -> None:
    from sensor_msgs.msg import CompressedImage

    image = CompressedImage(format='x' * 200)
    image.data = bytes(range(200))
    text = format_message(image, truncate_length=3)
    assert text.endswith('\n---')
    assert yaml.safe_load(text[:-len('---')]) == {
        'header': {'stamp': {'sec': 0, 'nanosec': 0}, 'frame_id': ''},
        'format': 'xxx...', 'data': [0, 1, 2, '...']}
    assert "data: [0, 1, 2, '...']" in text  # lists of numbers on one line
    assert len(yaml.safe_load(format_message(image, None)[:-3])['data']) == 200


@pytest.mark.parametrize('type_name, kind, says', [
    ('std_msgs', 'msg', 'is not a msg type name'),
    ('std_msgs/srv/String', 'msg', 'is not a msg type name'),
    ('std_srvs/msg/SetBool', 'srv', 'is not a srv type name'),
    ('../std_msgs/msg/String', 'msg', 'is not a msg type name'),
    ('std_msgs/msg/Nope', 'msg', 'no std_msgs/msg/Nope.msg is installed'),
    ('action_msgs/action/GoalInfo', 'msg', 'is not a msg type name'),
    ('os/msg/Path', 'msg', 'no os/msg/Path.msg is installed'),
])
def test_a_type_name_that_is_not_installed_is_refused(type_name: str, kind: str,
                                                      says: str) -> None:
    with pytest.raises(MessageDefinitionError, match=says):
        interface_class(type_name, kind)


def test_a_type_name_imports_only_an_installed_interface_package(
        tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A package on the path that has no interface files is never imported by its name."""
    from std_msgs.msg import String
    from std_srvs.srv import SetBool

    assert interface_class('std_msgs/msg/String') is String
    assert interface_class('std_msgs/String') is String
    assert interface_class('std_srvs/srv/SetBool', 'srv') is SetBool
    marker = tmp_path / 'imported'
    package = tmp_path / 'path' / 'trap_pkg'
    (package / 'msg').mkdir(parents=True)
    (package / '__init__.py').write_text(f'open({str(marker)!r}, "w").close()\n')
    (package / 'msg' / '__init__.py').write_text('class X:\n    _TYPE_SUPPORT = 1\n')
    monkeypatch.syspath_prepend(str(tmp_path / 'path'))
    with pytest.raises(MessageDefinitionError, match='no trap_pkg/msg/X.msg is installed'):
        interface_class('trap_pkg/msg/X')
    assert not marker.exists()


# ros2cli's output for these, from its documentation and a Jazzy user's terminal.
POSE_STAMPED = """\
# A Pose with reference coordinate frame and timestamp

std_msgs/Header header
\tbuiltin_interfaces/Time stamp
\t\tint32 sec
\t\tuint32 nanosec
\tstring frame_id
Pose pose
\tPoint position
\t\tfloat64 x
\t\tfloat64 y
\t\tfloat64 z
\tQuaternion orientation
\t\tfloat64 x 0
\t\tfloat64 y 0
\t\tfloat64 z 0
\t\tfloat64 w 1
"""
SET_PARAMETERS = """\
# A list of parameters to set.
Parameter[] parameters
\tstring name
\tParameterValue value
\t\tuint8 type
\t\tbool bool_value
\t\tint64 integer_value
\t\tfloat64 double_value
\t\tstring string_value
\t\tbyte[] byte_array_value
\t\tbool[] bool_array_value
\t\tint64[] integer_array_value
\t\tfloat64[] double_array_value
\t\tstring[] string_array_value

---
# Indicates whether setting each parameter succeeded or not and why.
SetParametersResult[] results
\tbool successful
\tstring reason
"""


def test_interface_show_prints_what_ros2_interface_show_prints(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    assert magcla(['interface', 'show', 'geometry_msgs/msg/PoseStamped']) == 0
    assert capsys.readouterr().out == POSE_STAMPED
    monkeypatch.setattr(sys, 'stdin', io.StringIO('rcl_interfaces/srv/SetParameters\n'))
    assert magcla(['interface', 'show', '-']) == 0  # ros2 topic type /x | ... show -
    assert capsys.readouterr().out == SET_PARAMETERS
    assert magcla(['interface', 'show', 'std_srvs/srv/SetBool', '--no-comments']) == 0
    assert capsys.readouterr().out == 'bool data\n---\nbool success\nstring message\n'
    assert magcla(['interface', 'show', 'std_msgs/msg/Header', '--all-comments']) == 0
    shown = capsys.readouterr().out
    assert '\t# The seconds component, valid over all int32 values.\n\tint32 sec\n' in shown
    assert magcla(['interface', 'show', 'std_msgs/msg/Nope']) == 2
    assert 'magcla interface show: ' in capsys.readouterr().err


def test_interface_show_finds_every_nested_type_rosidl_finds() -> None:
    """Every field line of every installed definition, against rosidl's own parser."""
    parser = pytest.importorskip('rosidl_adapter.parser')
    from magcla_ros.bag.msgdefs import definition_file, installed_interfaces, nested_type

    lines = 0
    for kind in ('msg', 'srv'):
        for type_name in installed_interfaces()[kind]:
            package, _, path = definition_file(type_name)
            for line in path.read_text().splitlines():
                if line.strip() == '---' or not line.split('#', 1)[0].strip():
                    continue
                field = parser.parse_message_string(package, 'X', line)
                if not field.fields:
                    assert nested_type(line, package) is None, line  # a constant
                    continue
                their = field.fields[0].type
                expected = None
                if not their.is_primitive_type():
                    expected = f'{their.pkg_name}/msg/{their.type}'
                assert nested_type(line, package) == expected, (type_name, line)
                lines += 1
    assert lines > 500  # 566 in Jazzy's common_interfaces


def test_comments_end_at_a_hash_outside_quotes() -> None:
    from magcla_ros.bag.msgdefs import without_comment

    assert without_comment('string FOO="a#b" # c') == 'string FOO="a#b" '
    assert without_comment("string BAR='#' #") == "string BAR='#' "
    assert without_comment('int32 x  # x') == 'int32 x  '
    assert without_comment('# all of it') == ''


def test_interface_list_and_packages_show_the_installed_definitions(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert magcla(['interface', 'list', '-s']) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed[0] == 'Services:' and '    std_srvs/srv/SetBool' in listed
    assert not any(line.endswith(':') for line in listed[1:])
    assert magcla(['interface', 'list']) == 0
    headings = [line for line in capsys.readouterr().out.splitlines() if line.endswith(':')]
    assert headings == ['Messages:', 'Services:', 'Actions:']
    assert magcla(['interface', 'package', 'std_srvs']) == 0
    assert capsys.readouterr().out == \
        'std_srvs/srv/Empty\nstd_srvs/srv/SetBool\nstd_srvs/srv/Trigger\n'
    assert magcla(['interface', 'packages']) == 0
    packages = capsys.readouterr().out.splitlines()
    assert {'std_msgs', 'sensor_msgs', 'std_srvs'} <= set(packages)
    assert 'magcla_ros' not in packages  # it has no interfaces of its own
    assert magcla(['interface', 'package', 'nope_msgs']) == 1
    assert "no interfaces of a package 'nope_msgs'" in capsys.readouterr().err


def test_topic_info_says_the_type_and_counts_and_with_verbose_each_endpoint() -> None:
    from magcla_ros.nodes.introspection import topic_info_lines

    endpoints = [type('Endpoint', (), {'__str__': lambda self: 'Node name: a\nGID: 01'})()]
    assert topic_info_lines(['std_msgs/msg/String'], endpoints, [], False) == [
        'Type: std_msgs/msg/String', 'Publisher count: 1', 'Subscription count: 0']
    assert topic_info_lines(['a/msg/A', 'b/msg/B'], [], endpoints * 2, True) == [
        "Type: ['a/msg/A', 'b/msg/B']", '', 'Publisher count: 0', '', 'Subscription count: 2',
        '', 'Node name: a', 'GID: 01', '', 'Node name: a', 'GID: 01', '']


def test_a_params_dump_nests_dotted_names_and_leaves_out_what_is_not_set() -> None:
    from rclpy.parameter import Parameter

    from magcla_ros.nodes.introspection import node_info_lines, parameters_yaml

    values = {name: Parameter(name, value=value).get_parameter_value() for name, value in (
        ('model', 'models/x'), ('qos.depth', 10), ('qos.reliable', True),
        ('gains', [0.5, 2.0]), ('names', ['a', 'b']))}
    values['unset'] = Parameter('unset', Parameter.Type.NOT_SET).get_parameter_value()
    assert yaml.safe_load(parameters_yaml('/agent_thumb', values)) == {'/agent_thumb': {
        'ros__parameters': {'model': 'models/x', 'qos': {'depth': 10, 'reliable': True},
                            'gains': [0.5, 2.0], 'names': ['a', 'b']}}}
    lines = node_info_lines('/x', {'Publishers': [('/b', ['std_msgs/msg/String']),
                                                  ('/a', ['a/msg/A', 'b/msg/B'])]})
    assert lines == ['/x', '  Subscribers:', '', '  Publishers:', '    /a: a/msg/A, b/msg/B',
                     '    /b: std_msgs/msg/String', '  Service Servers:', '',
                     '  Service Clients:', '', '  Action Servers:', '', '  Action Clients:', '']


def test_the_reader_qos_matches_every_publisher() -> None:
    from rclpy.qos import DurabilityPolicy as D, QoSProfile, ReliabilityPolicy as R

    def publisher(reliability: R, durability: D) -> Any:
        return types.SimpleNamespace(qos_profile=QoSProfile(
            depth=1, reliability=reliability, durability=durability))

    latched = publisher(R.RELIABLE, D.TRANSIENT_LOCAL)
    sensor = publisher(R.BEST_EFFORT, D.VOLATILE)
    assert (subscription_qos([latched]).reliability, subscription_qos([latched]).durability) \
        == (R.RELIABLE, D.TRANSIENT_LOCAL)
    both = subscription_qos([latched, sensor])
    assert (both.reliability, both.durability) == (R.BEST_EFFORT, D.VOLATILE)
    nobody = subscription_qos([])
    assert (nobody.reliability, nobody.durability) == (R.BEST_EFFORT, D.VOLATILE)
    assert subscription_qos([latched], depth=100).depth == 100


def test_rate_statistics_over_the_window() -> None:
    meter = RateMeter(window=4)
    assert meter.statistics() is None
    meter.add(10.0)
    assert meter.statistics() is None
    for time_s in (10.1, 10.2, 10.4, 10.5, 10.6):
        meter.add(time_s)
    statistics = meter.statistics()  # the last four: 10.2, 10.4, 10.5, 10.6
    assert statistics['window'] == 4 and meter.received == 6
    assert statistics['rate'] == pytest.approx(7.5)
    assert (statistics['min'], statistics['max']) == pytest.approx((0.1, 0.2))
    assert statistics['std'] == pytest.approx(math.sqrt(2) / 30)  # of 0.2, 0.1, 0.1
    assert format_rate(statistics).splitlines()[0] == 'average rate: 7.500'
    with pytest.raises(ValueError, match='at least 2'):
        RateMeter(window=1)


def test_topic_lines_are_sorted_and_show_types_on_request() -> None:
    found = [('/fault', ['std_msgs/msg/String']), ('/clock', ['rosgraph_msgs/msg/Clock'])]
    assert topic_lines(found, False) == ['/clock', '/fault']
    assert topic_lines(found, True) == ['/clock [rosgraph_msgs/msg/Clock]',
                                        '/fault [std_msgs/msg/String]']


def test_parameter_values_read_as_ros2_param_get_says_them() -> None:
    from rclpy.parameter import Parameter

    def said(value: Any) -> str:
        return parameter_text(Parameter('p', value=value).get_parameter_value())

    assert said(20) == 'Integer value is: 20'
    assert said('models/x') == 'String value is: models/x'
    assert said(0.5) == 'Double value is: 0.5'
    assert said(True) == 'Boolean value is: True'
    assert said([1.5, 2.0]) == 'Double values are: [1.5, 2.0]'
    assert said(['a', 'b']) == "String values are: ['a', 'b']"
    assert said(None) == 'Parameter not set.'


@pytest.mark.parametrize('argv, says', [
    (['topic', 'pub', '/x', 'std_msgs/msg/String', '{dta: 1}'], 'String has no such field'),
    (['topic', 'pub', '/x', 'std_msgs/msg/Strin', '{}'], 'no std_msgs/msg/Strin.msg'),
    (['topic', 'pub', '/x', 'std_msgs/msg/String', '{data: 1}'], 'data: expected a string'),
    (['topic', 'pub', '--wait=-1', '/x', 'std_msgs/msg/String'], '--wait must be 0 or more'),
    (['topic', 'echo', '/x', '--truncate-length', '-1'], '--truncate-length must be 0 or more'),
    (['topic', 'echo', '/x', 'nope'], "'nope' is not a msg type name"),
    (['topic', 'hz', '/x', '--window', '1'], 'at least 2 messages'),
    (['service', 'call', '/sim/pause', 'std_srvs/srv/SetBool', '{data: yes please}'],
     "data: expected true or false, got 'yes please'"),
    (['service', 'call', '/sim/pause', 'std_msgs/msg/String'], 'is not a srv type name'),
    (['topic', 'find', 'std_srvs/srv/Trigger'], "'std_srvs/srv/Trigger' is not a msg type name"),
    (['service', 'find', 'std_msgs/msg/String'], "'std_msgs/msg/String' is not a srv type name"),
])
def test_bad_input_is_refused_before_anything_starts(
        argv: list[str], says: str, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv('ROS_DOMAIN_ID', '231')
    assert magcla(argv) == 2
    assert says in capsys.readouterr().err


def test_bag_record_refuses_an_existing_file(tmp_path: pathlib.Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / 'kept.mcap'
    bag.write_bytes(b'mine')
    assert magcla(['bag', 'record', '-o', str(bag), '--domain-id', '231']) == 2
    assert f'magcla bag record: {bag} exists; name a new file' in capsys.readouterr().err
    assert bag.read_bytes() == b'mine'


@pytest.mark.parametrize('argv', [['topic', 'echo', '/x', '--count', '0'],
                                  ['topic', 'hz', '/x', '--duration', 'nan'],
                                  ['topic', 'pub', '/x', 'std_msgs/msg/String', '--rate', '0'],
                                  ['topic', 'list', '--domain-id', '233']])
def test_bad_numbers_are_usage_errors(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as raised:
        magcla(argv)
    assert raised.value.code == 2


def test_a_reader_that_goes_away_ends_the_command_quietly() -> None:
    """``magcla topic echo ... | head``: exit code 141 (SIGPIPE's), no message, no traceback."""
    env = graph_environment(new_domain())
    process = subprocess.Popen([str(BIN / 'magcla'), 'topic', 'list', '--wait', '0.2'],
                               env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    process.stdout.close()  # before the command prints its first line
    errors = process.stderr.read()
    assert process.wait(timeout=60) == 141, errors
    assert errors == ''


class Peer:
    """This process's side of the graph: an rclpy node spun in a thread on its own domain."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.domain = new_domain()
        self.env = graph_environment(self.domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = self.env['ROS_AUTOMATIC_DISCOVERY_RANGE']
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        self.node = rclpy.create_node('introspection_peer', context=self.context,
                                      namespace='/magcla')
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def magcla(self, *argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        """Run ``magcla ARGV`` as its own process on this domain."""
        return subprocess.run([str(BIN / 'magcla'), *argv], env=self.env, capture_output=True,
                              text=True, timeout=timeout)

    def here(self, *argv: str) -> subprocess.CompletedProcess[str]:
        """Run ``magcla ARGV`` in this process: its node in a context of its own, on this domain.

        For the commands that only look at the graph (list, info, type, find, param get): what a
        process of its own adds (its start, the exit code) the tests of :meth:`magcla` check.
        """
        out, errors = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(errors):
            try:
                code = magcla([*argv, '--domain-id', str(self.domain)])
            except SystemExit as stop:  # argparse
                code = stop.code
        return subprocess.CompletedProcess(list(argv), code, out.getvalue(), errors.getvalue())

    def listing(self, *argv: str, expected: str, tries: int = 5) -> list[str]:
        """Lines of ``magcla ARGV`` once they hold the line ``expected`` (at most ``tries`` runs).

        What a list (or an info) shows is what discovery found before it settled; on a loaded
        machine this process may answer discovery late, so a run that found less is repeated.
        Run in this process (:meth:`here`).
        """
        for _ in range(tries):
            result = self.here(*argv, '--wait', '0.5')
            if result.returncode == 0 and expected in result.stdout.splitlines():
                break
        assert result.returncode == 0, result.stderr
        return result.stdout.splitlines()

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=5)


@pytest.fixture
def peer() -> Iterator[Peer]:
    side = Peer()
    yield side
    side.close()


@pytest.mark.slow
def test_echo_finds_the_type_and_prints_latched_and_streamed_messages(peer: Peer) -> None:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    latched_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
    latched = peer.node.create_publisher(String, '/faults/latched', latched_qos)
    latched.publish(String(data='thumb'))  # long before the echo starts: only latching helps
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    states = peer.node.create_publisher(JointState, '/hand/states', best_effort)
    state = JointState(name=['A', 'B'], position=[0.5, -1.0])
    published: list[float] = []

    def publish_state() -> None:
        states.publish(state)
        published.append(time.monotonic())

    peer.node.create_timer(0.05, publish_state)

    result = peer.magcla('topic', 'echo', '/faults/latched', '--once', '--timeout', '30')
    assert result.returncode == 0, result.stderr
    assert result.stdout == 'data: thumb\n---\n'

    result = peer.magcla('topic', 'echo', '/hand/states', '--count', '3', '--timeout', '30')
    assert result.returncode == 0, result.stderr
    documents = [yaml.safe_load(part) for part in result.stdout.split('---\n') if part]
    assert len(documents) == 3
    assert all(d['name'] == ['A', 'B'] and d['position'] == [0.5, -1.0] for d in documents)

    lines = peer.listing('topic', 'list', '-t', expected='/hand/states '
                         '[sensor_msgs/msg/JointState]')
    assert '/faults/latched [std_msgs/msg/String]' in lines
    assert '/hand/states [sensor_msgs/msg/JointState]' in lines

    started = time.monotonic()
    result = peer.magcla('topic', 'hz', '/hand/states', '--duration', '4', '--timeout', '30')
    assert result.returncode == 0, result.stderr
    rates = [float(line.split(':')[1]) for line in result.stdout.splitlines()
             if line.startswith('average rate:')]
    # Against the rate this process published at meanwhile (a 20 Hz timer, slower when the
    # machine is loaded): loose bounds, to catch a rate that is no rate (0, inf, an interval,
    # 400 times off). 4x, not 2x: a starved subscriber takes a backlog at once (issue #39).
    sent = [t for t in published if t >= started]
    sent_rate = (len(sent) - 1) / (sent[-1] - sent[0])
    assert rates and sent_rate / 4 < rates[-1] < sent_rate * 4, (sent_rate, result.stdout)


@pytest.mark.slow
def test_topic_info_type_find_and_node_info_describe_a_running_node(peer: Peer) -> None:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from magcla_ros.bag.msgdefs import type_hash

    latched_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
    peer.node.create_publisher(String, '/faults/latched', latched_qos)
    peer.node.create_subscription(String, '/fault', lambda _: None, 10)
    peer.node.create_service(Trigger, '/sim/step', lambda _, response: response)

    lines = peer.listing('topic', 'info', '-v', '/faults/latched', expected='Publisher count: 1')
    assert lines[:4] == ['Type: std_msgs/msg/String', '', 'Publisher count: 1', '']
    assert lines[4:8] == ['Node name: introspection_peer', 'Node namespace: /magcla',
                          'Topic type: std_msgs/msg/String',
                          f'Topic type hash: {type_hash("std_msgs/msg/String")}']
    assert lines[8] == 'Endpoint type: PUBLISHER'
    # Discovery carries no history of a remote endpoint: ros2cli says UNKNOWN too.
    assert {'  Reliability: RELIABLE', '  Durability: TRANSIENT_LOCAL'} <= set(lines)
    assert lines[-2:] == ['Subscription count: 0', '']
    assert peer.listing('topic', 'type', '/fault', expected='std_msgs/msg/String') == \
        ['std_msgs/msg/String']
    assert '/faults/latched' in peer.listing('topic', 'find', 'std_msgs/String',
                                             expected='/faults/latched')
    # A topic that appears once discovery has settled is waited for (up to --timeout):
    # test_discovery_waits_on_for_the_topic_asked_about_once_all_else_has_settled.
    assert peer.listing('service', 'type', '/sim/step', expected='std_srvs/srv/Trigger') == \
        ['std_srvs/srv/Trigger']
    assert peer.listing('service', 'find', 'std_srvs/Trigger', expected='/sim/step') == \
        ['/sim/step']
    result = peer.here('topic', 'info', '/nobody', '--wait', '0.2', '--timeout', '0.5')
    assert result.returncode == 1
    assert f'magcla topic info: unknown topic /nobody (ROS_DOMAIN_ID={peer.domain})' \
        in result.stderr
    for noun in ('topic', 'service'):
        result = peer.here(noun, 'type', '/nobody', '--wait', '0.2', '--timeout', '0.5')
        assert result.returncode == 1
        assert f'magcla {noun} type: unknown {noun} /nobody (ROS_DOMAIN_ID={peer.domain})' \
            in result.stderr

    lines = peer.listing('node', 'info', '/magcla/introspection_peer',
                         expected='    /sim/step: std_srvs/srv/Trigger')
    assert lines[:4] == ['/magcla/introspection_peer', '  Subscribers:',
                         '    /fault: std_msgs/msg/String', '  Publishers:']
    assert '    /faults/latched: std_msgs/msg/String' in lines
    assert '    /magcla/introspection_peer/get_parameters: rcl_interfaces/srv/GetParameters' \
        in lines
    assert lines[-4:] == ['  Action Servers:', '', '  Action Clients:', '']
    result = peer.here('node', 'info', '/agent_nobody', '--wait', '0.2', '--timeout', '0.5')
    assert result.returncode == 1 and 'unknown node /agent_nobody' in result.stderr


def test_discovery_waits_on_for_the_topic_asked_about_once_all_else_has_settled(
        peer: Peer) -> None:
    """``magcla topic type /late``: a topic that appears after discovery settled is waited for.

    ``known`` (is the topic there?) is asked last, once ``--wait`` has passed and discovery has
    settled: from then on only the missing topic holds the answer back. It is published then,
    and the answer is its type, not ``unknown topic`` (``--timeout`` is far off).
    """
    import argparse

    from std_msgs.msg import String

    from magcla_ros.commands.graph_client import discovered, types_of

    settled_without_it = threading.Event()

    def look(node: Any) -> list[str] | None:
        return types_of(node.get_topic_names_and_types(), '/late')

    def known(answer: list[str] | None) -> bool:
        if answer is None:
            settled_without_it.set()
        return answer is not None

    def publish_once_settled() -> None:
        if settled_without_it.wait(timeout=60):
            peer.node.create_publisher(String, '/late', 10)

    publisher = threading.Thread(target=publish_once_settled, daemon=True)
    publisher.start()
    args = argparse.Namespace(wait=0.2, timeout=60.0, domain_id=peer.domain)
    started = time.monotonic()
    assert discovered(args, 'topic_type', look, known) == ['std_msgs/msg/String']
    publisher.join(timeout=60)
    assert settled_without_it.is_set() and time.monotonic() - started < 60.0


@pytest.mark.slow
def test_pub_sends_once_after_a_subscriber_matched(peer: Peer) -> None:
    from std_msgs.msg import String

    received: list[str] = []
    peer.node.create_subscription(String, '/fault', lambda m: received.append(m.data), 10)
    result = peer.magcla('topic', 'pub', '--once', '/fault', 'std_msgs/msg/String',
                         '{data: thumb}')
    assert result.returncode == 0, result.stderr
    assert "publishing #1: std_msgs.msg.String(data='thumb')" in result.stdout
    assert received == ['thumb']

    result = peer.magcla('topic', 'pub', '--times', '3', '--rate', '20', '/fault',
                         'std_msgs/String', 'data: none')
    assert result.returncode == 0, result.stderr
    assert received == ['thumb', 'none', 'none', 'none']


@pytest.mark.slow
def test_service_call_sends_the_request_and_prints_the_response(peer: Peer) -> None:
    from std_srvs.srv import SetBool

    requests: list[bool] = []

    def pause(request: Any, response: Any) -> Any:
        requests.append(request.data)
        response.success, response.message = True, 'paused' if request.data else 'running'
        return response

    peer.node.create_service(SetBool, '/sim/pause', pause)
    result = peer.magcla('service', 'call', '/sim/pause', 'std_srvs/srv/SetBool',
                         '{data: true}')
    assert result.returncode == 0, result.stderr
    assert requests == [True]
    response = yaml.safe_load(result.stdout.split('response:\n', 1)[1].rsplit('---', 1)[0])
    assert response == {'success': True, 'message': 'paused'}

    lines = peer.listing('service', 'list', '-t', expected='/sim/pause [std_srvs/srv/SetBool]')
    assert '/sim/pause [std_srvs/srv/SetBool]' in lines
    assert not [line for line in lines if line.startswith('/magcla_service_list/')]  # its own


@pytest.mark.slow
def test_node_list_and_param_get_read_a_running_node(peer: Peer) -> None:
    peer.node.declare_parameter('model', 'models/block-magcla-sher')
    peer.node.declare_parameter('episodes', 20)
    lines = peer.listing('node', 'list', expected='/magcla/introspection_peer')
    assert lines == ['/magcla/introspection_peer']  # not its own node

    result = peer.magcla('param', 'list', '/magcla/introspection_peer')
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [
        '/magcla/introspection_peer:', '  episodes', '  model',
        '  start_type_description_service', '  use_sim_time']  # rclpy's own two
    result = peer.magcla('param', 'get', '/magcla/introspection_peer', 'episodes')
    assert (result.returncode, result.stdout) == (0, 'Integer value is: 20\n'), result.stderr
    result = peer.here('param', 'get', 'magcla/introspection_peer', 'model')
    assert (result.returncode, result.stdout) == (0, 'String value is: '
                                                  'models/block-magcla-sher\n'), result.stderr
    result = peer.here('param', 'get', '/magcla/introspection_peer', 'nope')
    assert result.returncode == 1
    assert "/magcla/introspection_peer has no parameter 'nope'" in result.stderr
    peer.node.declare_parameter('gains.thumb', [0.5, 1.5])
    result = peer.magcla('param', 'dump', 'magcla/introspection_peer')
    assert result.returncode == 0, result.stderr
    assert yaml.safe_load(result.stdout) == {'/magcla/introspection_peer': {'ros__parameters': {
        'episodes': 20, 'model': 'models/block-magcla-sher', 'gains': {'thumb': [0.5, 1.5]},
        'start_type_description_service': True, 'use_sim_time': False}}}
    result = peer.here('param', 'get', '/agent_nobody', 'model', '--timeout', '1')
    assert result.returncode == 1
    assert 'node /agent_nobody not found (no service /agent_nobody/get_parameters came in 1 s' \
        in result.stderr


@pytest.mark.slow
def test_bag_record_records_a_running_graph_until_ctrl_c(
        peer: Peer, tmp_path: pathlib.Path) -> None:
    import signal

    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    from magcla_ros.bag import reader

    fault = peer.node.create_publisher(String, '/fault', 10)
    custom = peer.node.create_publisher(String, '/my/topic', 10)  # not a graph topic
    published: list[float] = []

    def publish_both() -> None:
        fault.publish(String(data='thumb'))
        custom.publish(String(data='mine'))
        published.append(time.monotonic())

    peer.node.create_timer(0.05, publish_both)
    bag = tmp_path / 'graph.mcap'
    recorder = subprocess.Popen([str(BIN / 'magcla'), 'bag', 'record', '-o', str(bag)],
                                env=peer.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
    watchdog = threading.Timer(90, recorder.kill)  # so a recorder that never logs fails
    watchdog.start()
    lines: list[str] = []
    for line in recorder.stdout:  # the recorder logs each topic it discovers
        lines.append(line)
        if 'recording /my/topic' in line:
            break
    recording = time.monotonic()
    deadline = recording + 60
    while sum(at > recording for at in published) < 20:  # a second at 20 Hz, longer if loaded
        assert time.monotonic() < deadline and recorder.poll() is None, ''.join(lines)
        time.sleep(0.05)
    recorder.send_signal(signal.SIGINT)
    lines += recorder.stdout.readlines()
    assert recorder.wait(timeout=60) == 0, ''.join(lines)
    watchdog.cancel()
    contents = reader.BagContents()
    received = {}
    for message in reader.read_messages(bag, contents):
        received.setdefault(message.topic, []).append(
            deserialize_message(message.data, String).data)
    assert contents.finalized
    assert set(received['/fault']) == {'thumb'} and set(received['/my/topic']) == {'mine'}
    assert len(received['/my/topic']) >= 10  # of the 20 or more sent while it recorded


@pytest.mark.slow
def test_nothing_to_talk_to_is_said_and_exits_1(peer: Peer) -> None:
    from std_msgs.msg import String

    result = peer.magcla('topic', 'echo', '/nobody', '--timeout', '1')
    assert result.returncode == 1
    assert 'no publisher of /nobody came in 1 s; name the type' in result.stderr
    # A topic known from its subscribers only: the type and QoS come from publishers.
    peer.node.create_subscription(String, '/listened/only', lambda _: None, 10)
    result = peer.magcla('topic', 'echo', '/listened/only', '--timeout', '3')
    assert result.returncode == 1
    assert 'no publisher of /listened/only came in 3 s' in result.stderr
    result = peer.magcla('topic', 'echo', '/nobody', 'std_msgs/msg/String', '--timeout', '1')
    assert result.returncode == 1
    assert f'no message on /nobody in 1 s (ROS_DOMAIN_ID={peer.domain})' in result.stderr
    result = peer.magcla('topic', 'pub', '--once', '--wait', '1', '/nobody',
                         'std_msgs/msg/String')
    assert result.returncode == 1
    assert 'no subscriber of /nobody came in 1 s' in result.stderr
    result = peer.magcla('service', 'call', '/sim/nothing', 'std_srvs/srv/Trigger',
                         '--timeout', '1')
    assert result.returncode == 1
    assert 'no service /sim/nothing came in 1 s' in result.stderr
