"""recorder_node: writes every topic of the graph to one MCAP bag that ``ros2 bag`` reads.

The bag is ``<bag_dir>/magcla_<task>_<YYYYmmdd-HHMMSS>.mcap`` (or ``path``), in the ROS 2
profile (:mod:`magcla_ros.bag.writer`). Messages are stored as the CDR bytes that arrived
(raw subscriptions: nothing is deserialized), stamped with the receive time. The graph's topics
(:func:`magcla_ros.nodes.topics.graph_topics`) are subscribed at start, so the first steps are
in the bag; any other topic that appears is added within ``discover_period`` s, with QoS
adapted to its publishers as rosbag2 does. Chunks are flushed every ``flush_period`` s, so a
``kill -9`` loses at most that much; SIGINT/SIGTERM finalize the file. If writing fails (disk
full, file size limit), the recorder says so on stderr, closes the file without writing more
(readable up to its last flush, as after ``kill -9``) and exits with code 1; a bad parameter
(or an existing ``path``) exits with code 2 before anything is recorded.

Parameters: ``task`` (for the file name), ``bag_dir`` (``bags``), ``path`` (overrides the
name), ``agents`` (command topics to subscribe up front; ``''``: the six fingers),
``compression`` (``zstd``/``none``), ``flush_period`` (1.0), ``discover_period`` (1.0),
``run_info`` (a JSON object of strings, e.g. the model, noise and seeds ``magcla launch`` ran
the graph with; written at once as the bag's metadata record ``magcla``, which
``magcla bag info`` prints).

``/recorder/progress`` (rosgraph_msgs/Clock, every 50 ms when it moved) carries the stamp of
the newest ``/episode/status`` written: a lockstep simulator with ``recorder_lag_steps`` waits
for it, so a recorder that falls behind slows the graph down instead of losing steps.
"""
from __future__ import annotations

import json
import pathlib
import struct
import sys
import time
from typing import Any

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock

from magcla_ros.bag.msgdefs import interface_class
from magcla_ros.bag.writer import BagWriter, qos_dict
from magcla_ros.core.env.hand import AGENT_NAMES
from magcla_ros.nodes import spinning, topics
from magcla_ros.nodes.introspection import subscription_qos

RECORDER_DEPTH = 100
"""Reader history: the recorder may fall behind a few steps under load and loses nothing."""
SKIPPED_TOPICS = ('/rosout', '/parameter_events', topics.RECORDER_PROGRESS)
RUN_INFO_RECORD = 'magcla'
"""Name of the metadata record holding ``run_info``."""
PROGRESS_PERIOD_S = 0.05
"""How often ``/recorder/progress`` is published (when it moved)."""
PROGRESS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)


def header_stamp(data: bytes) -> Time | None:
    """Return the ``header.stamp`` of a serialized message starting with a Header, or None.

    CDR: a 4-byte encapsulation header (byte 1: 1 little endian, 0 big endian), then the
    stamp's int32 sec and uint32 nanosec. Read without deserializing the rest.
    """
    if len(data) < 12 or data[1] not in (0, 1):
        return None
    sec, nanosec = struct.unpack_from('<iI' if data[1] == 1 else '>iI', data, 4)
    return Time(sec=sec, nanosec=nanosec)


class RecordingError(RuntimeError):
    """Writing the bag failed (disk full, file too large): recording stopped."""


def bag_path(bag_dir: str, task: str) -> pathlib.Path:
    """Return a new ``<bag_dir>/magcla_<task>_<YYYYmmdd-HHMMSS>.mcap`` (never existing)."""
    stem = f'magcla_{task}_{time.strftime("%Y%m%d-%H%M%S")}'
    path = pathlib.Path(bag_dir) / f'{stem}.mcap'
    suffix = 1
    while path.exists():
        path = pathlib.Path(bag_dir) / f'{stem}-{suffix}.mcap'
        suffix += 1
    return path


def message_class(type_name: str) -> Any:
    """Import the Python message class of ``'pkg/msg/Type'`` (an installed interface)."""
    return interface_class(type_name)


def profile_dict(profile: QoSProfile) -> dict[str, Any]:
    """Convert a QoS profile to rosbag2's offered_qos_profiles layout."""
    def name(policy: Any) -> str:
        return policy.name.lower()

    return qos_dict(history=name(profile.history), depth=profile.depth,
                    reliability=name(profile.reliability), durability=name(profile.durability),
                    liveliness=name(profile.liveliness))


class RecorderNode(Node):
    """Subscribes to every topic (raw) and writes the bytes to the bag."""

    def __init__(self) -> None:
        super().__init__('recorder_node')
        task = self.declare_parameter('task', 'block').value
        bag_dir = self.declare_parameter('bag_dir', 'bags').value
        path = self.declare_parameter('path', '').value
        agents_text = self.declare_parameter('agents', '').value
        compression = self.declare_parameter('compression', 'zstd').value
        flush_period = float(self.declare_parameter('flush_period', 1.0).value)
        discover_period = float(self.declare_parameter('discover_period', 1.0).value)
        run_info = self.declare_parameter('run_info', '').value
        agents = tuple(a.strip() for a in agents_text.split(',') if a.strip()) or AGENT_NAMES
        self.messages = 0
        self.writer = BagWriter(path or bag_path(bag_dir, task), compression=compression,
                                flush_period_s=flush_period)
        try:
            self._start(agents, run_info, flush_period, discover_period)
        except BaseException:
            # A stop signal while starting makes rclpy refuse the next subscription: the bag
            # is finalized (empty), never left open without its footer.
            self.close()
            raise

    def _start(self, agents: tuple[str, ...], run_info: str, flush_period: float,
               discover_period: float) -> None:
        """Subscribe to the graph's topics and start the timers; the bag is open."""
        if run_info:
            try:
                info = json.loads(run_info)
                if not isinstance(info, dict):
                    raise ValueError('not a JSON object')
            except ValueError as error:
                self.get_logger().warning(f'run_info ignored: {error}')
            else:
                self.writer.add_metadata(RUN_INFO_RECORD, info)
        self.subscribed: dict[str, str] = {}
        self.declared_qos: dict[str, QoSProfile] = {}
        graph = topics.graph_topics(agents, AGENT_NAMES)
        for topic, (type_name, profile) in graph.items():
            self.subscribe(topic, type_name, profile)
        self.create_timer(discover_period, self.discover)
        # Every period, unconditionally: a timer that asked "has a period passed?" skipped
        # ticks that came a hair early and flushed only every 1.5 periods.
        self.create_timer(flush_period, self.flush)
        # How far the bag has got, for a lockstep simulator that waits for a slow recorder
        # instead of letting DDS drop what the recorder did not take in time.
        self.progress: Time | None = None
        self.progress_sent: Time | None = None
        self.progress_pub = self.create_publisher(Clock, topics.RECORDER_PROGRESS,
                                                  PROGRESS_QOS)
        self.create_timer(PROGRESS_PERIOD_S, self.publish_progress)
        self.get_logger().info(f'recording to {self.writer.path}')

    def subscribe(self, topic: str, type_name: str, profile: QoSProfile) -> None:
        """Subscribe (raw) to ``topic`` with ``profile``'s reliability and durability."""
        reader_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=RECORDER_DEPTH,
                                reliability=profile.reliability, durability=profile.durability)
        self.create_subscription(message_class(type_name), topic,
                                 lambda data, topic=topic: self.on_message(topic, data),
                                 reader_qos, raw=True)
        self.subscribed[topic] = type_name
        self.declared_qos[topic] = profile

    def discover(self) -> None:
        """Subscribe to topics that appeared since (QoS adapted to their publishers)."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subscribed or topic in SKIPPED_TOPICS or len(types) != 1:
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            # As rosbag2: only what every publisher offers (else some would not match).
            profile = subscription_qos(infos, depth=RECORDER_DEPTH)
            try:
                self.subscribe(topic, types[0], profile)
            except (LookupError, ValueError) as error:  # a type not installed here
                self.get_logger().warning(f'cannot record {topic} ({types[0]}): {error}')
                self.subscribed[topic] = types[0]  # do not retry every period
                continue
            self.get_logger().info(f'recording {topic} ({types[0]})')

    def on_message(self, topic: str, data: bytes) -> None:
        """Append one message; the channel is registered with its first message."""
        if topic not in self.writer.topics:
            infos = self.get_publishers_info_by_topic(topic)
            offered = [profile_dict(i.qos_profile) for i in infos] or \
                [profile_dict(self.declared_qos[topic])]
            try:
                self.writer.add_topic(topic, self.subscribed[topic], offered)
            except OSError as error:
                self.fail(error)
        try:
            self.writer.write(topic, data, time.time_ns())
        except OSError as error:
            self.fail(error)
        self.messages += 1
        if topic == topics.EPISODE_STATUS:
            self.progress = header_stamp(bytes(data))

    def publish_progress(self) -> None:
        """Publish the newest written step on ``/recorder/progress`` (if it moved)."""
        if self.progress is not None and self.progress != self.progress_sent:
            self.progress_pub.publish(Clock(clock=self.progress))
            self.progress_sent = self.progress

    def flush(self) -> None:
        """Write the open chunk out (every ``flush_period``)."""
        try:
            self.writer.flush()
        except OSError as error:
            self.fail(error)

    def fail(self, error: OSError) -> None:
        """Stop recording after a failed write: close the file as it is, raise RecordingError."""
        self.writer.abandon()
        raise RecordingError(
            f'writing {self.writer.path} failed: {error}; recording stopped. The bag keeps the '
            f'{self.writer.flushed_messages} messages written up to its last flush (and the '
            f'chunk being written if it reached the disk whole): read it '
            f'(magcla bag info) or finalize a copy with magcla_ros.bag.reader.recover') from None

    def close(self) -> bool:
        """Finalize the bag; False (after saying why) if it could not be written."""
        if self.writer.closed:
            return True
        try:
            self.writer.close()
        except OSError as error:
            self.writer.abandon()
            print(f'recorder_node: finalizing {self.writer.path} failed: {error}; it keeps the '
                  f'{self.writer.flushed_messages} messages written up to its last flush '
                  f'(magcla_ros.bag.reader.recover finalizes a copy)', file=sys.stderr,
                  flush=True)
            return False
        # print: the node's logger may already be gone with the context (SIGINT).
        print(f'wrote {self.messages} messages to {self.writer.path}', flush=True)
        return True


def main(args: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM, then finalize the bag.

    Exit codes: 0 after a normal stop, 1 if writing the bag failed, 2 for a bad parameter.
    """
    spinning.init_rclpy(args, 'recorder_node')
    node = None
    code = 0
    try:
        try:
            node = RecorderNode()
        except (ValueError, OSError, ParameterException) as error:
            if not rclpy.ok():  # a stop signal while the node was being built
                return 0
            # A bad parameter, an existing path, a folder that cannot be written.
            print(f'recorder_node: {error}', file=sys.stderr)
            return 2
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RecordingError as error:
        print(f'recorder_node: {error}', file=sys.stderr, flush=True)
        code = 1
    except Exception:  # noqa: B902 - rclpy's RCLError, among others
        # A signal shut the context down while spin built its wait set, or while the node was
        # being built (spinning.run_node): a stop, not an error.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            if not node.close():
                code = 1
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
