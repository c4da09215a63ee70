"""A graph's topics on Foxglove's WebSocket server, relayed as the serialized bytes they came as.

The Foxglove app connects to :class:`FoxgloveRelay` (the ``foxglove-sdk`` package's server,
protocol ``foxglove.websocket.v1``) as it connects to ``foxglove_bridge``: one channel per ROS
topic, schema encoding ``ros2msg`` (the type's ``.msg`` text with its dependencies, as bags
store it), message encoding ``cdr``. Messages are never decoded here: the CDR bytes a raw
subscription received go out as they are, and the app decodes them with the schema.

Clients may publish on the topics named in ``client_topics`` (``/fault``): the server then
advertises ``clientPublish`` with ``cdr`` as its encoding, and a client channel on an allowed
topic with the topic's type and ``cdr`` encoding has its messages handed to
``on_client_message(topic, data)`` (still CDR); any other client channel is ignored with a
warning. A latched topic (the fault state) keeps its last message, sent again to each client
that subscribes, as a transient local reader gets it in ROS. The server serves the package's
own files (``package://magcla_ros/meshes/...``: the hand's meshes of ``/hand/markers``) to the
app's asset requests, nothing else.

No ROS here: the node (:mod:`magcla_ros.nodes.foxglove_node`) subscribes and publishes.
"""
from __future__ import annotations

import logging
import threading
from typing import Callable, Mapping, TYPE_CHECKING

from magcla_ros.core.viz.hand_meshes import package_file

if TYPE_CHECKING:
    from foxglove import Channel
    from foxglove.websocket import ChannelView, Client, ClientChannel

DEFAULT_HOST = '127.0.0.1'
"""Localhost only, as the graph's discovery: ``host:=0.0.0.0`` opens it to the network."""
DEFAULT_PORT = 8765
"""The port the Foxglove app and ``foxglove_bridge`` use by default."""
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
SERVER_NAME = 'magcla_ros'

log = logging.getLogger(__name__)


def short_type_name(type_name: str) -> str:
    """Return ``pkg/Type`` for ``pkg/msg/Type`` (the two spellings clients use)."""
    parts = type_name.split('/')
    return f'{parts[0]}/{parts[-1]}' if len(parts) == 3 else type_name


class FoxgloveRelay:
    """A Foxglove WebSocket server with one ``cdr`` channel per relayed topic.

    ``port`` 0 takes a free port (:attr:`port` says which). ``client_topics`` maps each topic
    clients may publish on to its type name; ``on_client_message(topic, cdr_bytes)`` is called
    on the server's threads.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 client_topics: Mapping[str, str] | None = None,
                 on_client_message: Callable[[str, bytes], None] | None = None) -> None:
        # Here, not at the top: `magcla launch` reads this module's defaults, and the SDK's
        # import (50 ms) would slow every magcla command.
        import foxglove
        from foxglove.websocket import Capability

        self.client_topics = dict(client_topics or {})
        if self.client_topics and on_client_message is None:
            raise ValueError('client_topics need an on_client_message callback')
        self.on_client_message = on_client_message
        self.context = foxglove.Context()
        self.channels: dict[str, Channel] = {}
        self.client_channels: dict[tuple[int, int], str] = {}
        """(client id, client channel id) -> topic, for the accepted client channels."""
        self.latched: dict[str, tuple[bytes, int] | None] = {}
        """Latched topic -> its last message and log time (None before the first)."""
        self._lock = threading.Lock()
        self.server = foxglove.start_server(
            name=SERVER_NAME, host=host, port=port, context=self.context,
            capabilities=[Capability.ClientPublish] if self.client_topics else [],
            supported_encodings=[MESSAGE_ENCODING] if self.client_topics else None,
            server_listener=self,
            asset_handler=self.asset)

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return self.server.port

    def add_topic(self, topic: str, type_name: str, schema_text: str, latched: bool = False
                  ) -> None:
        """Advertise ``topic`` (type ``pkg/msg/Type``, its ``ros2msg`` text) to clients."""
        import foxglove

        if topic in self.channels:
            return
        if latched:
            self.latched[topic] = None
        schema = foxglove.Schema(name=type_name, encoding=SCHEMA_ENCODING,
                                 data=schema_text.encode())
        self.channels[topic] = foxglove.Channel(topic, schema=schema,
                                                message_encoding=MESSAGE_ENCODING,
                                                context=self.context)

    def relay(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Send one serialized message of an added topic to the clients subscribed to it."""
        channel = self.channels[topic]
        if topic in self.latched:
            with self._lock:
                self.latched[topic] = (bytes(data), log_time_ns)
        if channel.has_sinks():  # the server is a sink only while a client subscribes
            channel.log(bytes(data), log_time=log_time_ns)

    def asset(self, uri: str) -> bytes | None:
        """Return a package file the app asks for (a mesh), None for any other URI."""
        path = package_file(uri)
        return path.read_bytes() if path is not None else None

    def stop(self) -> None:
        """Close the channels and stop the server (clients are disconnected)."""
        for channel in self.channels.values():
            channel.close()
        self.server.stop()

    # ------------------------------------------------ ServerListener (the server's threads)

    def on_client_advertise(self, client: Client, channel: ClientChannel) -> None:
        """Accept a client channel on an allowed topic with its type and ``cdr`` encoding."""
        type_name = self.client_topics.get(channel.topic)
        if type_name is None:
            log.warning('client %d advertised %s: clients may publish only on %s', client.id,
                        channel.topic, ', '.join(self.client_topics))
            return
        if channel.encoding != MESSAGE_ENCODING or \
                short_type_name(channel.schema_name) != short_type_name(type_name):
            log.warning('client %d advertised %s as %s (%s): expected %s (%s)', client.id,
                        channel.topic, channel.schema_name, channel.encoding, type_name,
                        MESSAGE_ENCODING)
            return
        with self._lock:
            self.client_channels[(client.id, channel.id)] = channel.topic

    def on_client_unadvertise(self, client: Client, client_channel_id: int) -> None:
        """Forget a client channel."""
        with self._lock:
            self.client_channels.pop((client.id, client_channel_id), None)

    def on_message_data(self, client: Client, client_channel_id: int, data: bytes) -> None:
        """Hand a message of an accepted client channel on (still CDR)."""
        with self._lock:
            topic = self.client_channels.get((client.id, client_channel_id))
        if topic is not None and self.on_client_message is not None:
            self.on_client_message(topic, bytes(data))

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        """Send a latched topic's last message again (every subscriber gets it: the same)."""
        with self._lock:
            last = self.latched.get(channel.topic)
        if last is not None:
            self.channels[channel.topic].log(last[0], log_time=last[1])

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        """Nothing to do: the server tracks its subscriptions."""
