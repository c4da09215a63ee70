"""foxglove_node: the graph's topics served live to the Foxglove app over a WebSocket.

Subscribes (raw: nothing is deserialized) to every topic of the graph
(:func:`magcla_ros.nodes.topics.graph_topics`, ``/hand/image`` included: it appears when
``camera_node`` runs) and relays the CDR bytes to Foxglove's own WebSocket server
(:class:`magcla_ros.core.viz.foxglove_relay.FoxgloveRelay`, the ``foxglove-sdk`` package), one
channel per topic with its ``ros2msg`` schema, advertised when the topic's first message
arrives (``/fault``, which clients may publish on, from the start). In the Foxglove app:
*Open connection* > *Foxglove WebSocket* > ``ws://localhost:8765``;
``config/foxglove_layout.json`` is the layout (docs/graph.md). The app fetches the hand's
meshes (``package://magcla_ros/meshes/hand/*.stl`` in ``/hand/markers``) from this server.

Clients may publish on ``/fault`` (``std_msgs/msg/String``, ``cdr``: the app's Publish panel):
each message is published on the graph as it came, exactly as ``magcla fault`` would
(``client_publish:=false`` refuses them).

It stays off the step path: the per-step topics are read best effort (the simulator's reliable
writers wait for no acknowledgement from it; a viewer may miss a step), the latched fault
state reliably with transient local durability (a late client still sees it), and a topic is
relayed only while a client subscribes to it.

Parameters: ``host`` (``127.0.0.1``: localhost only, as the graph's discovery; ``0.0.0.0``
opens it to the network), ``port`` (8765; 0: a free one, logged), ``agents`` (command topics
to relay; ``''``: the six fingers), ``client_publish`` (true). ``magcla launch --foxglove``
starts it.
"""
from __future__ import annotations

import time
from typing import NoReturn

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from magcla_ros.bag.msgdefs import full_text, interface_class
from magcla_ros.core.env.hand import AGENT_NAMES
from magcla_ros.core.viz.foxglove_relay import DEFAULT_HOST, DEFAULT_PORT, FoxgloveRelay
from magcla_ros.nodes import spinning, topics

VIEWER_DEPTH = 10
"""Reader history of a relayed topic: a viewer wants the newest messages, not every one."""
CLIENT_TOPICS = {topics.FAULT_INPUT: 'std_msgs/msg/String'}
"""What clients may publish on, with its type."""


def is_latched(profile: QoSProfile) -> bool:
    """Tell a latched topic's profile (transient local, depth 1: the fault state)."""
    return profile.durability == DurabilityPolicy.TRANSIENT_LOCAL and profile.depth == 1


def reader_qos(profile: QoSProfile) -> QoSProfile:
    """Return the relay's reader QoS for a topic the graph publishes with ``profile``.

    Best effort and volatile, except for latched topics: reliable and transient local there,
    so the relay gets the value however late it joins.
    """
    if is_latched(profile):
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=VIEWER_DEPTH,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


class FoxgloveNode(Node):
    """Relays the graph's topics to Foxglove clients and their ``/fault`` messages back."""

    def __init__(self) -> None:
        super().__init__('foxglove_node')
        host = str(self.declare_parameter('host', DEFAULT_HOST).value)
        port = int(self.declare_parameter('port', DEFAULT_PORT).value)
        agents_text = str(self.declare_parameter('agents', '').value)
        client_publish = bool(self.declare_parameter('client_publish', True).value)
        if not 0 <= port <= 65535:
            raise ValueError(f'port must be 0 (a free one) to 65535, got {port}')
        agents = tuple(a.strip() for a in agents_text.split(',') if a.strip()) or AGENT_NAMES
        self.fault_pub = self.create_publisher(String, topics.FAULT_INPUT,
                                               topics.FAULT_INPUT_QOS)
        try:
            self.relay = FoxgloveRelay(
                host, port, CLIENT_TOPICS if client_publish else None,
                self.on_client_message if client_publish else None)
        except RuntimeError as error:  # the SDK's FoxgloveError: a port in use, a bad host
            raise ValueError(f'cannot serve on {host}:{port}: {error}') from None
        self.types: dict[str, str] = {}
        self.latched: set[str] = set()
        for topic, (type_name, profile) in topics.graph_topics(agents, AGENT_NAMES).items():
            self.create_subscription(interface_class(type_name), topic,
                                     lambda data, topic=topic: self.on_message(topic, data),
                                     reader_qos(profile), raw=True)
            self.types[topic] = type_name
            if is_latched(profile):
                self.latched.add(topic)
        # Advertised before any message: the app serializes what it publishes with the
        # schema of the server's channel on that topic.
        for topic in self.relay.client_topics:
            self.relay.add_topic(topic, self.types[topic], full_text(self.types[topic]))
        self.get_logger().info(
            f'Foxglove WebSocket server on ws://{host}:{self.relay.port} '
            f'({len(self.types)} topics; clients may publish on '
            f'{", ".join(CLIENT_TOPICS) if client_publish else "nothing"})')

    def on_message(self, topic: str, data: bytes) -> None:
        """Relay one serialized message (its channel is advertised with the first one)."""
        if topic not in self.relay.channels:
            self.relay.add_topic(topic, self.types[topic], full_text(self.types[topic]),
                                 latched=topic in self.latched)
        self.relay.relay(topic, data, time.time_ns())

    def on_client_message(self, topic: str, data: bytes) -> None:
        """Publish a client's ``/fault`` message (CDR bytes) on the graph as it came."""
        self.get_logger().info(f'a Foxglove client published on {topic}',
                               throttle_duration_sec=1.0)
        self.fault_pub.publish(data)

    def destroy_node(self) -> None:
        """Stop the server (its clients are disconnected), then the node."""
        relay = getattr(self, 'relay', None)
        if relay is not None:
            relay.stop()
        super().destroy_node()


def main(args: list[str] | None = None) -> NoReturn:
    """Serve until SIGINT/SIGTERM, then end the process (spinning.exit_after)."""
    spinning.exit_after(lambda: spinning.run_node('foxglove_node', FoxgloveNode, (ValueError,),
                                                  args))


if __name__ == '__main__':
    main()
