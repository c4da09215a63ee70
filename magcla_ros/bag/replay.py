"""Publish a recorded bag again, at its recorded timing, for Foxglove, RViz or analysis nodes.

Every message goes out as the CDR bytes the recorder stored (rclpy publishes raw bytes), on a
publisher whose QoS is the channel's recorded ``offered_qos_profiles`` (reliability, durability,
history, depth), so a transient-local topic is latched again. Timing follows the receive times
(``log_time``) divided by ``rate``.

Nothing from the file is executed: a topic's type name only selects a message class when it is
a well-formed ``pkg/msg/Type`` whose ``.msg`` definition is installed (an interface package);
any other topic is skipped and reported.
"""
from __future__ import annotations

import dataclasses
import os
import re
import time
from typing import Any, Callable, Iterable

import yaml

from magcla_ros.bag import msgdefs, reader

TYPE_NAME = re.compile(r'^([a-z][a-z0-9_]*)/msg/([A-Z][A-Za-z0-9]*)$')


@dataclasses.dataclass
class ReplayResult:
    """What a replay published and skipped."""

    published: dict[str, int] = dataclasses.field(default_factory=dict)
    skipped_topics: dict[str, str] = dataclasses.field(default_factory=dict)
    wall_time_s: float = 0.0


def message_class(type_name: str) -> Any:
    """Return the message class of an installed interface type; ``LookupError`` otherwise."""
    if not TYPE_NAME.match(type_name):
        raise LookupError(f'{type_name!r} is not a pkg/msg/Type name')
    return msgdefs.interface_class(type_name)


def qos_from_metadata(text: str) -> Any:
    """Build an rclpy ``QoSProfile`` from a channel's ``offered_qos_profiles`` YAML."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    profiles = yaml.safe_load(text or '') or []
    offered = profiles[0] if isinstance(profiles, list) and profiles else {}
    if not isinstance(offered, dict):
        offered = {}
    reliability = {'best_effort': ReliabilityPolicy.BEST_EFFORT}.get(
        str(offered.get('reliability', '')).lower(), ReliabilityPolicy.RELIABLE)
    durability = {'transient_local': DurabilityPolicy.TRANSIENT_LOCAL}.get(
        str(offered.get('durability', '')).lower(), DurabilityPolicy.VOLATILE)
    history = {'keep_all': HistoryPolicy.KEEP_ALL}.get(
        str(offered.get('history', '')).lower(), HistoryPolicy.KEEP_LAST)
    depth = offered.get('depth', 10)
    depth = int(depth) if isinstance(depth, int) and 0 < depth < 100000 else 10
    return QoSProfile(history=history, depth=depth, reliability=reliability,
                      durability=durability)


class ReplayError(ValueError):
    """A replay that cannot be what was asked: a bad rate or wait, a topic not in the bag."""


def check_replay(path: str | os.PathLike[str], rate: float, topics: Iterable[str] | None,
                 discovery_wait_s: float, wait_acked_s: float | None = None
                 ) -> reader.BagContents:
    """Return the bag's contents, or raise :class:`ReplayError` saying why it cannot replay."""
    if wait_acked_s is not None and not wait_acked_s > 0:
        raise ReplayError(f'the wait for acknowledgements must be positive, got {wait_acked_s}')
    if not rate > 0:  # NaN too: it never slept, a replay at full speed
        raise ReplayError(f'rate must be positive, got {rate}')
    if not discovery_wait_s >= 0:
        raise ReplayError(f'the wait for subscribers must not be negative, got '
                          f'{discovery_wait_s}')
    contents = reader.scan(path)
    recorded = {channel.topic for channel in contents.channels.values()}
    missing = sorted(set(topics or ()) - recorded)
    if missing:  # was: 0 messages published, exit 0, as if the bag had been replayed
        raise ReplayError(f'no topic {missing} in the bag (its topics: '
                          f'{", ".join(sorted(recorded)) or "none"})')
    return contents


def replay(path: str | os.PathLike[str], rate: float = 1.0, domain_id: int | None = None,
           topics: Iterable[str] | None = None, discovery_wait_s: float = 1.0,
           linger_s: float = 1.0, say: Callable[[str], None] = print,
           wait_for_subscribers: bool = False, wait_acked_s: float | None = None
           ) -> ReplayResult:
    """Publish the bag's messages (or those of ``topics``) at ``rate`` x recorded speed.

    Publishing starts ``discovery_wait_s`` after the publishers are created, or, with
    ``wait_for_subscribers``, as soon as every topic has a subscriber (at most that long).
    ``wait_acked_s`` (as ``ros2 bag play --wait-for-all-acked``): after each message of a
    reliable topic, wait at most that long until every subscriber acknowledged it. Without it a
    fast replay can lose a reliable topic's first messages: a writer keeps only its depth of
    unacknowledged samples while a just-matched reader completes its side of the match.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.qos import ReliabilityPolicy

    contents = check_replay(path, rate, topics, discovery_wait_s, wait_acked_s)
    wanted = set(topics) if topics else None
    context = Context()
    kwargs = {'domain_id': domain_id} if domain_id is not None else {}
    rclpy.init(context=context, **kwargs)
    result = ReplayResult()
    try:
        node = rclpy.create_node('magcla_bag_replay', context=context)
        # All publishers first, then one discovery wait: no topic's first messages are lost.
        publishers: dict[str, Any] = {}
        for channel in sorted(contents.channels.values(), key=lambda c: c.id):
            topic = channel.topic
            if (wanted is not None and topic not in wanted) or topic in publishers:
                continue
            schema = contents.schemas.get(channel.schema_id)
            type_name = schema.name if schema is not None else ''
            try:
                cls = message_class(type_name)
            except (LookupError, ImportError) as error:
                result.skipped_topics[topic] = str(error)
                say(f'skipping {topic}: {error}')
                continue
            publishers[topic] = node.create_publisher(
                cls, topic, qos_from_metadata(channel.metadata.get('offered_qos_profiles')))
        deadline = time.monotonic() + discovery_wait_s
        while time.monotonic() < deadline:
            if wait_for_subscribers and all(p.get_subscription_count() > 0
                                            for p in publishers.values()):
                break
            time.sleep(0.05)
        started = time.monotonic()
        first_log = None
        for message in reader.read_messages(path):
            publisher = publishers.get(message.topic)
            if publisher is None:
                continue
            if first_log is None:
                first_log = message.log_time_ns
            delay = started + (message.log_time_ns - first_log) / 1e9 / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            publisher.publish(bytes(message.data))
            if (wait_acked_s is not None
                    and publisher.qos_profile.reliability == ReliabilityPolicy.RELIABLE):
                publisher.wait_for_all_acked(Duration(nanoseconds=int(wait_acked_s * 1e9)))
            result.published[message.topic] = result.published.get(message.topic, 0) + 1
        time.sleep(linger_s)  # reliable writers hand out their last samples
        result.wall_time_s = time.monotonic() - started
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    return result
