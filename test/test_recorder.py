"""MCAP bags in the ROS 2 profile: what we write is what rosbag2 writes and others read.

Messages here are serialized by ``rosbags`` (an independent CDR implementation) or come over
DDS from a real recorder_node process, and are read back with the ``mcap`` reader and with
rosbags' AnyReader, so the bag does not only round-trip through our own code.
"""
import pathlib
import signal
import subprocess
import time

import numpy as np
from domains import new_domain
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

from magcla_ros.bag import msgdefs, reader
from magcla_ros.bag.writer import BagWriter, qos_dict
from magcla_ros.core.env.hand import AGENT_NAMES
from magcla_ros.launcher import graph_environment, node_command
from magcla_ros.nodes import topics

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
GRAPH_TYPES = sorted({t for t, _ in topics.graph_topics(AGENT_NAMES, AGENT_NAMES).values()})


def joint_state(i: int) -> object:
    types = TYPESTORE.types
    return types['sensor_msgs/msg/JointState'](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=i, nanosec=40_000_000),
            frame_id='world'),
        name=['a', 'b'], position=np.array([i, -i], dtype=np.float64),
        velocity=np.array([0.5, 0.25]), effort=np.zeros(0))


def cdr(message: object) -> bytes:
    return TYPESTORE.serialize_cdr(message, message.__msgtype__)


@pytest.mark.parametrize('type_name', GRAPH_TYPES)
def test_schema_text_defines_the_same_fields_as_rosbags_jazzy_store(type_name: str) -> None:
    text = msgdefs.full_text(type_name)
    parsed = get_types_from_msg(text, type_name)
    for name, (_, fields) in parsed.items():
        own = TYPESTORE.fielddefs[name][1]
        assert [f[0] for f in fields] == [f[0] for f in own], name
    assert msgdefs.type_hash(type_name).startswith('RIHS01_')


def test_schema_concatenates_dependencies_like_rosbag2() -> None:
    text = msgdefs.full_text('nav_msgs/msg/Odometry')
    sections = text.split(f'{"=" * 80}\nMSG: ')
    assert sections[0].startswith('# This represents an estimate')
    names = [s.split('\n', 1)[0] for s in sections[1:]]
    # Depth first, in order of appearance, each once.
    assert names[:3] == ['std_msgs/Header', 'builtin_interfaces/Time',
                         'geometry_msgs/PoseWithCovariance']
    assert len(names) == len(set(names))


def test_written_bag_is_a_ros2_bag_for_mcap_and_rosbags(tmp_path: pathlib.Path) -> None:
    path = tmp_path / 'run.mcap'
    with BagWriter(path) as writer:
        writer.add_topic('/hand/joint_states', 'sensor_msgs/msg/JointState',
                         [qos_dict(depth=100, durability='transient_local')])
        writer.add_topic('/fault', 'std_msgs/msg/String', [qos_dict()])
        for i in range(50):
            writer.write('/hand/joint_states', cdr(joint_state(i)), 1000 + i)
        writer.write('/fault', cdr(TYPESTORE.types['std_msgs/msg/String'](data='thumb')), 2000)

    with open(path, 'rb') as stream:
        mcap = make_reader(stream)
        header = mcap.get_header()
        summary = mcap.get_summary()
        assert header.profile == 'ros2'
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        channels = {c.topic: c for c in summary.channels.values()}
        assert channels['/fault'].message_encoding == 'cdr'
        qos = yaml.safe_load(channels['/hand/joint_states'].metadata['offered_qos_profiles'])
        assert qos[0]['durability'] == 'transient_local' and qos[0]['depth'] == 100
        assert channels['/fault'].metadata['topic_type_hash'].startswith('RIHS01_')
        assert summary.statistics.message_count == 51
        metadata = {m.name: m.metadata for m in mcap.iter_metadata()}
    assert metadata['rosbag2']['ros_distro'] == 'jazzy'
    info = yaml.safe_load(metadata['rosbag2']['serialized_metadata'])
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['message_count'] == 51
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in info['topics_with_message_count']}
    assert counts == {'/hand/joint_states': 50, '/fault': 1}

    with AnyReader([path]) as bag:
        decoded = [(c.topic, bag.deserialize(raw, c.msgtype)) for c, _, raw in bag.messages()]
        durability = {c.topic: c.ext.offered_qos_profiles[0].durability.name
                      for c in bag.connections}
    assert durability == {'/hand/joint_states': 'TRANSIENT_LOCAL', '/fault': 'VOLATILE'}
    states = [m for t, m in decoded if t == '/hand/joint_states']
    assert [int(m.header.stamp.sec) for m in states] == list(range(50))
    assert states[7].position.tolist() == [7.0, -7.0] and states[7].name == ['a', 'b']
    assert [m.data for t, m in decoded if t == '/fault'] == ['thumb']


def test_bag_cut_off_by_a_killed_writer_is_readable_and_recoverable(
        tmp_path: pathlib.Path) -> None:
    path = tmp_path / 'killed.mcap'
    writer = BagWriter(path, flush_period_s=0.0)
    writer.add_topic('/j', 'sensor_msgs/msg/JointState', [qos_dict()])
    flushed = 0
    for i in range(200):
        writer.write('/j', cdr(joint_state(i)), i)
        if i % 20 == 19:
            writer.flush()
            flushed = i + 1
        if i == 189:
            writer._stream.flush()  # what the OS holds when the process is killed now
            data = path.read_bytes()
            flushed_at_kill = flushed
    flushed = flushed_at_kill
    assert flushed == 180
    for cut in (len(data), len(data) - 1, len(data) - 37):
        (tmp_path / 'cut.mcap').write_bytes(data[:cut])
        contents = reader.BagContents()
        stamps = [m.log_time_ns for m in reader.read_messages(tmp_path / 'cut.mcap', contents)]
        assert not contents.finalized and contents.profile == 'ros2'
        # Everything up to the last flush is there, in order; the open chunk may be lost.
        assert stamps[:flushed] == list(range(flushed)) and len(stamps) <= 190
    count = reader.recover(tmp_path / 'cut.mcap', tmp_path / 'recovered.mcap')
    with AnyReader([tmp_path / 'recovered.mcap']) as bag:
        assert sum(1 for _ in bag.messages()) == count >= flushed
    writer.close()
    assert reader.scan(path).finalized


@pytest.mark.slow
def test_recorder_node_records_the_graph_topics_and_finalizes_on_sigint(
        tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    domain = new_domain()
    env = graph_environment(domain)
    for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        monkeypatch.setenv(key, env[key])
    bags = tmp_path / 'bags'

    def start_recorder(path: pathlib.Path) -> subprocess.Popen:
        return subprocess.Popen(
            node_command('recorder_node', {'task': 'block', 'path': str(path),
                                           'flush_period': 0.2, 'discover_period': 0.2}),
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = rclpy.create_node('bag_test_publisher', context=context)
        for name, signum in (('clean', signal.SIGINT), ('killed', signal.SIGKILL)):
            # New publishers each round: a transient-local one would replay its history.
            states = node.create_publisher(JointState, topics.JOINT_STATES, topics.STEP_QOS)
            faults = node.create_publisher(String, topics.FAULT_INPUT, topics.FAULT_INPUT_QOS)
            extra = node.create_publisher(String, '/some/other_topic', 10)
            path = bags / f'{name}.mcap'
            recorder = start_recorder(path)
            deadline = time.monotonic() + 30
            while states.get_subscription_count() == 0 or extra.get_subscription_count() == 0:
                assert time.monotonic() < deadline, 'the recorder never subscribed'
                assert recorder.poll() is None, recorder.stdout.read()
                time.sleep(0.1)
            for i in range(100):
                message = JointState(name=['x'], position=[float(i)])
                message.header.stamp.sec = i
                states.publish(message)
                if i == 50:
                    faults.publish(String(data='thumb'))
                    extra.publish(String(data='discovered'))
                time.sleep(0.005)
            time.sleep(1.0)  # more than the flush period
            recorder.send_signal(signum)
            output = recorder.communicate(timeout=20)[0]
            if signum == signal.SIGINT:
                assert recorder.returncode == 0, output
                assert 'wrote' in output

            contents = reader.BagContents()
            got = [(m.topic, m.data) for m in reader.read_messages(path, contents)]
            assert contents.finalized == (signum == signal.SIGINT)
            topics_seen = {t for t, _ in got}
            assert {topics.JOINT_STATES, topics.FAULT_INPUT, '/some/other_topic'} <= topics_seen
            if contents.finalized:
                bag_path = path
            else:
                bag_path = tmp_path / f'{name}-recovered.mcap'
                reader.recover(path, bag_path)
            with AnyReader([bag_path]) as bag:
                decoded = {}
                for connection, _, raw in bag.messages():
                    decoded.setdefault(connection.topic, []).append(
                        bag.deserialize(raw, connection.msgtype))
            assert [float(m.position[0]) for m in decoded[topics.JOINT_STATES]] == \
                [float(i) for i in range(100)]
            assert [m.data for m in decoded[topics.FAULT_INPUT]] == ['thumb']
            assert [m.data for m in decoded['/some/other_topic']] == ['discovered']
            for publisher in (states, faults, extra):
                node.destroy_publisher(publisher)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
