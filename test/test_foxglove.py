"""The Foxglove WebSocket relay as the Foxglove app meets it: channels, messages, /fault, meshes.

A plain WebSocket client (the ``websockets`` package) speaks Foxglove's protocol to the
server (subprotocol ``foxglove.sdk.v1``, the one foxglove-sdk 0.30 accepts): it reads the
advertised channels, subscribes, and decodes the binary message frames with rclpy's CDR
deserializer and the advertised type. First the relay alone (no ROS graph), then a whole graph
started with ``magcla launch --foxglove``'s code, camera included.
"""
from __future__ import annotations

import contextlib
import json
import pathlib
import re
import struct
import time
from typing import Any, Iterator

import pytest

from magcla_ros.bag.msgdefs import full_text
from magcla_ros.core.viz.foxglove_relay import FoxgloveRelay

SUBPROTOCOL = 'foxglove.sdk.v1'
MESSAGE_DATA = 0x01
"""Binary opcode of a message frame, both ways (server: subscription; client: channel)."""
FETCH_ASSET_RESPONSE = 0x04
WAIT_S = 60.0


class FoxgloveClient:
    """A client of the Foxglove WebSocket protocol: channels, subscriptions, client channels."""

    def __init__(self, socket: Any) -> None:
        self.socket = socket
        self.server_info: dict[str, Any] = {}
        self.channels: dict[str, dict[str, Any]] = {}
        self.subscriptions: dict[int, str] = {}
        self.messages: dict[str, list[bytes]] = {}
        self.assets: dict[int, tuple[int, bytes]] = {}

    def receive(self) -> None:
        """Read one frame and file it (JSON: server info, channels; binary: data, assets)."""
        frame = self.socket.recv(timeout=WAIT_S)
        if isinstance(frame, str):
            message = json.loads(frame)
            if message['op'] == 'serverInfo':
                self.server_info = message
            elif message['op'] == 'advertise':
                self.channels.update({c['topic']: c for c in message['channels']})
            return
        if frame[0] == MESSAGE_DATA:
            subscription, _ = struct.unpack_from('<IQ', frame, 1)
            self.messages.setdefault(self.subscriptions[subscription], []).append(frame[13:])
        elif frame[0] == FETCH_ASSET_RESPONSE:
            request, status, error_length = struct.unpack_from('<IBI', frame, 1)
            self.assets[request] = (status, frame[10 + error_length:])

    def wait_for(self, condition: Any, what: str) -> None:
        """Read frames until ``condition()`` holds (at most WAIT_S)."""
        deadline = time.monotonic() + WAIT_S
        while not condition():
            received = {topic: len(data) for topic, data in self.messages.items()}
            assert time.monotonic() < deadline, f'no {what} within {WAIT_S} s: got {received}'
            try:
                self.receive()
            except TimeoutError:
                raise AssertionError(f'no frame for {WAIT_S} s waiting for {what}: got '
                                     f'{received}') from None

    def subscribe(self, *topics: str) -> None:
        self.wait_for(lambda: all(t in self.channels for t in topics),
                      f'channels {", ".join(topics)}')
        subscriptions = []
        for topic in topics:
            subscription = len(self.subscriptions) + 1
            self.subscriptions[subscription] = topic
            subscriptions.append({'id': subscription, 'channelId': self.channels[topic]['id']})
        self.socket.send(json.dumps({'op': 'subscribe', 'subscriptions': subscriptions}))

    def decoded(self, topic: str, message_type: type) -> list[Any]:
        from rclpy.serialization import deserialize_message

        return [deserialize_message(data, message_type) for data in self.messages.get(topic, [])]

    def advertise(self, channel: int, topic: str, schema_name: str, encoding: str = 'cdr'
                  ) -> None:
        self.socket.send(json.dumps({'op': 'advertise', 'channels': [
            {'id': channel, 'topic': topic, 'encoding': encoding, 'schemaName': schema_name}]}))

    def publish(self, channel: int, data: bytes) -> None:
        self.socket.send(bytes([MESSAGE_DATA]) + struct.pack('<I', channel) + data)

    def fetch_asset(self, request: int, uri: str) -> tuple[int, bytes]:
        self.socket.send(json.dumps({'op': 'fetchAsset', 'uri': uri, 'requestId': request}))
        self.wait_for(lambda: request in self.assets, f'asset {uri}')
        return self.assets[request]


@contextlib.contextmanager
def foxglove_client(port: int) -> Iterator[FoxgloveClient]:
    """Connect to the server on ``port`` as the Foxglove app does."""
    from websockets.sync.client import connect

    with connect(f'ws://127.0.0.1:{port}', subprotocols=[SUBPROTOCOL], open_timeout=WAIT_S,
                 proxy=None) as socket:
        yield FoxgloveClient(socket)


@pytest.fixture
def relay() -> Iterator[tuple[FoxgloveRelay, list[tuple[str, bytes]]]]:
    received: list[tuple[str, bytes]] = []
    server = FoxgloveRelay(port=0, client_topics={'/fault': 'std_msgs/msg/String'},
                           on_client_message=lambda topic, data: received.append((topic, data)))
    yield server, received
    server.stop()


def test_relay_advertises_ros2msg_channels_and_sends_the_cdr_bytes_unchanged(
        relay: tuple[FoxgloveRelay, list[tuple[str, bytes]]]) -> None:
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    server, _ = relay
    server.add_topic('/hand/joint_states', 'sensor_msgs/msg/JointState',
                     full_text('sensor_msgs/msg/JointState'))
    with foxglove_client(server.port) as client:
        client.subscribe('/hand/joint_states')
        channel = client.channels['/hand/joint_states']
        assert (channel['encoding'], channel['schemaName'], channel['schemaEncoding']) == (
            'cdr', 'sensor_msgs/msg/JointState', 'ros2msg')
        assert channel['schema'] == full_text('sensor_msgs/msg/JointState')
        assert 'MSG: std_msgs/Header' in channel['schema']
        assert 'clientPublish' in client.server_info['capabilities']
        assert client.server_info['supportedEncodings'] == ['cdr']
        sent = JointState(name=['robot0:WRJ1', 'robot0:WRJ0'], position=[0.25, -1.5])
        sent.header.stamp.sec = 7
        data = serialize_message(sent)
        # The relay drops messages nobody subscribes to: wait until the subscription landed.
        deadline = time.monotonic() + WAIT_S
        while not server.channels['/hand/joint_states'].has_sinks():
            assert time.monotonic() < deadline, 'the subscription never reached the server'
            time.sleep(0.01)
        server.relay('/hand/joint_states', data, time.time_ns())
        client.wait_for(lambda: '/hand/joint_states' in client.messages, 'a relayed joint state')
        assert client.messages['/hand/joint_states'][0] == data
        (first, *_) = client.decoded('/hand/joint_states', JointState)
        assert list(first.name) == ['robot0:WRJ1', 'robot0:WRJ0']
        assert list(first.position) == [0.25, -1.5] and first.header.stamp.sec == 7


def test_clients_publish_only_cdr_strings_on_fault(
        relay: tuple[FoxgloveRelay, list[tuple[str, bytes]]]) -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    server, received = relay
    with foxglove_client(server.port) as client:
        client.wait_for(lambda: client.server_info, 'server info')
        client.advertise(1, '/fault', 'std_msgs/msg/String')
        client.advertise(2, '/agents/thumb/command', 'sensor_msgs/msg/JointState')
        client.advertise(3, '/fault', 'std_msgs/msg/String', encoding='json')
        client.advertise(4, '/fault', 'std_msgs/msg/Bool')
        for channel in (2, 3, 4):
            client.publish(channel, serialize_message(String(data='ring')))
        fault = serialize_message(String(data='thumb'))
        client.publish(1, fault)
        deadline = time.monotonic() + WAIT_S
        while not received:
            assert time.monotonic() < deadline, 'the /fault message never arrived'
            time.sleep(0.01)
        # Frames of one connection arrive in order: the refused channels' came first.
        assert received == [('/fault', fault)]


def test_a_latched_topic_reaches_each_late_subscriber(
        relay: tuple[FoxgloveRelay, list[tuple[str, bytes]]]) -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    server, _ = relay
    server.add_topic('/faults/active', 'std_msgs/msg/String', full_text('std_msgs/msg/String'),
                     latched=True)
    server.add_topic('/hand/joint_states', 'std_msgs/msg/String',
                     full_text('std_msgs/msg/String'))
    state = serialize_message(String(data='thumb'))
    server.relay('/faults/active', state, time.time_ns())  # before any client connected
    server.relay('/hand/joint_states', serialize_message(String(data='gone')), time.time_ns())
    for _ in range(2):  # each new client gets it
        with foxglove_client(server.port) as client:
            client.subscribe('/faults/active', '/hand/joint_states')
            client.wait_for(lambda: '/faults/active' in client.messages, 'the latched state')
            assert client.messages['/faults/active'] == [state]
            assert '/hand/joint_states' not in client.messages  # not latched: not kept


def test_magcla_launch_foxglove_adds_the_node_on_the_port_asked() -> None:
    from magcla_ros.cli import build_parser
    from magcla_ros.commands.launch import graph_specs, GraphOptions

    args = build_parser().parse_args(['launch', '--foxglove-port', '9000'])
    assert args.foxglove_port == 9000 and not args.foxglove  # the port alone starts it too
    with pytest.raises(SystemExit):
        build_parser().parse_args(['launch', '--foxglove-port', '70000'])
    specs, about = graph_specs(GraphOptions(foxglove=True, foxglove_overrides={'port': 9000}))
    (node,) = [s for s in specs if s.name == 'foxglove']
    assert node.argv[1:3] == ['-m', 'magcla_ros.nodes.foxglove_node']
    assert 'port:=9000' in node.argv and f"agents:='{','.join(about['agents'])}'" in node.argv
    assert node.fifo_priority == 0  # not on a step's path
    assert 'foxglove' not in [s.name for s in graph_specs(GraphOptions())[0]]


def test_the_app_fetches_the_hand_meshes_and_nothing_else(
        relay: tuple[FoxgloveRelay, list[tuple[str, bytes]]]) -> None:
    from magcla_ros.core.viz.hand_meshes import mesh_directory

    server, _ = relay
    with foxglove_client(server.port) as client:
        client.wait_for(lambda: client.server_info, 'server info')
        assert 'assets' in client.server_info['capabilities']
        status, data = client.fetch_asset(1, 'package://magcla_ros/meshes/hand/F1.stl')
        assert status == 0 and data == (mesh_directory() / 'F1.stl').read_bytes()
        for request, uri in enumerate(('package://magcla_ros/meshes/../package.xml',
                                       'package://magcla_ros/setup.py',
                                       'file:///etc/hostname'), start=2):
            assert client.fetch_asset(request, uri)[0] != 0, uri


def test_the_shipped_layout_is_what_the_code_builds() -> None:
    from magcla_ros.nodes.foxglove_layout import LAYOUT_PATH, layout_json

    assert LAYOUT_PATH.read_text() == layout_json(), (
        'config/foxglove_layout.json is stale: python -m magcla_ros.nodes.foxglove_layout')


def test_the_layout_shows_the_hand_the_picture_and_the_graphs_topics() -> None:
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.nodes import topics
    from magcla_ros.nodes.foxglove_layout import LAYOUT_PATH, ROTATION_TOPIC

    layout = json.loads(LAYOUT_PATH.read_text())
    panels: dict[str, list[dict[str, Any]]] = {}

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            if node.get('type') == 'panel':
                panels.setdefault(node['panelType'], []).append(node['config'])
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(layout['content'])
    (three_d,) = panels['ThreeDee']
    assert three_d['topics'][topics.MARKERS]['visible'] is True
    assert three_d['scene']['meshUpAxis'] == 'z_up' and three_d['followTf'] == 'world'
    assert [c['imageMode']['imageTopic'] for c in panels['Image']] == [topics.IMAGE]
    plotted = [[series['value'] for series in c['paths']] for c in panels['Plot']]
    assert [f'{ROTATION_TOPIC}.rotation_error', f'{ROTATION_TOPIC}.success'] in plotted
    partition = partition_from_model(load_hand_model('block'))
    for agent in partition.agents:  # one plot per agent, one series per actuator
        assert [f'{topics.command_topic(agent)}.position[{i}]'
                for i in range(partition.action_size(agent))] in plotted, agent
    (transitions,) = panels['StateTransitions']
    assert transitions['paths'][0]['value'].startswith(topics.EPISODE_STATUS)
    assert '"faults"' in transitions['paths'][0]['value']
    assert [c['topicPath'] for c in panels['RawMessages']] == [topics.FAULT_STATE]
    assert [c['topicName'] for c in panels['Publish']] == [topics.FAULT_INPUT]
    (script,) = layout['userScripts'].values()
    for topic in (topics.OBJECT_ODOM, topics.GOAL_POSE, topics.EPISODE_STATUS, ROTATION_TOPIC):
        assert f'"{topic}"' in script['sourceCode'], topic


# ------------------------------------------------------------------ a whole graph

@pytest.fixture(scope='module')
def graph(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from magcla_ros.commands.launch import GraphOptions
    from test_graph import export_untrained_model, Graph

    tmp = tmp_path_factory.mktemp('foxglove')
    model = export_untrained_model(tmp / 'untrained')
    running = Graph(GraphOptions(model=str(model), episodes=0, record=False, agent_timeout=5.0,
                                 # Full priority: a low one leaves few pictures on a busy
                                 # machine (bench_graph measures it at its own).
                                 camera=True, camera_overrides={'width': 64, 'height': 64,
                                                                'niceness': 0},
                                 foxglove=True, foxglove_overrides={'port': 0}), tmp)
    running.launcher.start()
    try:
        running.wait_until(lambda: SERVER_LINE.search(running.text()), 120,
                           'foxglove_node\'s server')
        yield running
    finally:
        running.launcher.stop()


SERVER_LINE = re.compile(r'Foxglove WebSocket server on ws://127\.0\.0\.1:(\d+)')


@pytest.mark.slow
def test_a_live_graph_reaches_a_websocket_client_decoded(graph: Any) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import CompressedImage
    from visualization_msgs.msg import MarkerArray

    from magcla_ros.nodes import conversions, topics

    with foxglove_client(int(SERVER_LINE.search(graph.text()).group(1))) as client:
        client.subscribe(topics.EPISODE_STATUS, topics.MARKERS, topics.IMAGE)
        client.wait_for(lambda: all(len(client.messages.get(t, [])) >= 2 for t in (
            topics.EPISODE_STATUS, topics.MARKERS, topics.IMAGE)), 'two messages of each')
    assert client.channels[topics.IMAGE]['schemaName'] == 'sensor_msgs/msg/CompressedImage'
    statuses = client.decoded(topics.EPISODE_STATUS, DiagnosticArray)
    ticks = [conversions.stamp_to_tick(s.header.stamp) for s in statuses]
    assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)
    assert conversions.episode_status_values(statuses[-1])['step'] >= 0
    markers = client.decoded(topics.MARKERS, MarkerArray)[-1].markers
    hand = [m for m in markers if m.ns == 'hand']
    assert len(hand) == 23 and all(
        m.mesh_resource.startswith('package://magcla_ros/meshes/hand/') for m in hand)
    assert {m.ns for m in markers} == {'hand', 'object', 'goal'}
    (picture, *_) = client.decoded(topics.IMAGE, CompressedImage)
    assert picture.format == 'jpeg' and bytes(picture.data)[:2] == b'\xff\xd8'


@pytest.mark.slow
def test_a_client_disables_a_finger_through_fault(graph: Any) -> None:
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from magcla_ros.nodes import topics

    with foxglove_client(int(SERVER_LINE.search(graph.text()).group(1))) as client:
        client.subscribe(topics.FAULT_STATE)
        # Nobody published on /fault yet: its channel is there for the app to publish with.
        assert client.channels[topics.FAULT_INPUT]['schemaName'] == 'std_msgs/msg/String'
        client.advertise(1, topics.FAULT_INPUT, 'std_msgs/msg/String')
        # The latched state of fault_node, then the one it publishes for the client's request.
        client.wait_for(lambda: topics.FAULT_STATE in client.messages, 'the fault state')
        client.publish(1, serialize_message(String(data='thumb')))

        def requested() -> list[str]:
            return [{v.key: v.value for v in s.values}['requested']
                    for s in client.decoded(topics.FAULT_STATE, DiagnosticStatus)]

        client.wait_for(lambda: 'thumb' in requested(), 'thumb in the fault state')
    assert requested()[0] == 'none'
    assert 'a Foxglove client published on /fault' in graph.text()


def test_foxglove_node_refuses_a_port_in_use_with_one_line(tmp_path: pathlib.Path) -> None:
    import socket
    import subprocess
    import sys

    from domains import new_domain
    from magcla_ros.launcher import graph_environment

    with socket.socket() as taken:
        taken.bind(('127.0.0.1', 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run(
            [sys.executable, '-m', 'magcla_ros.nodes.foxglove_node', '--ros-args', '-p',
             f'port:={port}'], capture_output=True, text=True, timeout=120,
            env=graph_environment(new_domain()))  # claimed: no other xdist worker takes it
    assert result.returncode == 2, result.stdout + result.stderr
    assert f'foxglove_node: cannot serve on 127.0.0.1:{port}' in result.stderr
    assert 'Traceback' not in result.stderr
