"""Write MCAP files in the ROS 2 profile, the way rosbag2's mcap storage plugin writes them.

What ``ros2 bag info/play`` (and Foxglove, and ``rosbags``) rely on:

- header profile ``ros2``; message encoding ``cdr`` (``rclpy.serialization`` output as is);
- one schema per type, encoding ``ros2msg``, data = the full concatenated ``.msg`` text;
- channel metadata ``offered_qos_profiles`` (a YAML list, rosbag2's version 9 layout) and
  ``topic_type_hash``;
- on :meth:`BagWriter.close`, a metadata record ``rosbag2`` holding ``serialized_metadata``
  (the bag's ``metadata.yaml`` content) and ``ros_distro``, then the summary and footer.

The file is chunked (zstd) and :meth:`BagWriter.maybe_flush` closes the open chunk every
``flush_period_s`` and flushes it to the OS, so a writer killed with ``kill -9`` loses at most
the last period: :func:`magcla_ros.bag.reader.read_messages` reads such a file up to its last
whole chunk and :func:`magcla_ros.bag.reader.recover` rewrites it finalized.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import time
from typing import Any, Mapping, Sequence

import yaml
from mcap.writer import CompressionType, Writer

from magcla_ros.bag import msgdefs

ROS_DISTRO = 'jazzy'
METADATA_VERSION = 9
INFINITE_DURATION = {'sec': 9223372036, 'nsec': 854775807}
"""How rosbag2 writes an infinite (default) deadline, lifespan or lease duration."""


def qos_dict(history: str = 'keep_last', depth: int = 10, reliability: str = 'reliable',
             durability: str = 'volatile', liveliness: str = 'automatic') -> dict[str, Any]:
    """Return one offered QoS profile in rosbag2's YAML layout (durations infinite)."""
    return {
        'history': history,
        'depth': int(depth),
        'reliability': reliability,
        'durability': durability,
        'deadline': dict(INFINITE_DURATION),
        'lifespan': dict(INFINITE_DURATION),
        'liveliness': liveliness,
        'liveliness_lease_duration': dict(INFINITE_DURATION),
        'avoid_ros_namespace_conventions': False,
    }


def dump_qos_profiles(profiles: Sequence[Mapping[str, Any]]) -> str:
    """Write ``offered_qos_profiles``: the YAML list rosbag2 stores per channel."""
    return yaml.safe_dump([dict(p) for p in profiles], default_flow_style=False,
                          sort_keys=False).rstrip('\n')


@dataclasses.dataclass
class _Topic:
    channel_id: int
    name: str
    type_name: str
    qos_text: str
    type_hash: str
    count: int = 0


class BagWriter:
    """A ROS 2 MCAP bag at ``path``; add channels, write serialized messages, close.

    Args:
        path: the ``.mcap`` file to create (its folder is created; an existing file is an
            error, so a run never overwrites another's bag).
        compression: ``'zstd'`` or ``'none'``.
        chunk_size: bytes of messages per chunk before it is written out.
        flush_period_s: :meth:`maybe_flush` closes and flushes the open chunk this often.
    """

    def __init__(self, path: str | os.PathLike[str], compression: str = 'zstd',
                 chunk_size: int = 1024 * 1024, flush_period_s: float = 1.0) -> None:
        kinds = {'zstd': CompressionType.ZSTD, 'none': CompressionType.NONE}
        if compression not in kinds:  # checked first: a refused bag leaves no empty file
            raise ValueError(f'compression must be one of {sorted(kinds)}, got {compression!r}')
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, 'xb')
        self._compression = compression
        self._writer = Writer(self._stream, chunk_size=chunk_size,
                              compression=kinds[compression])
        self._writer.start(profile='ros2', library='magcla_ros')
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._flush_period_s = flush_period_s
        self._last_flush = time.monotonic()
        self._first_ns: int | None = None
        self._last_ns = 0
        self.closed = False
        self.flushed_messages = 0
        """Messages written out by the last successful :meth:`flush` (what a crash keeps)."""

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """Write an MCAP metadata record ``name`` now (so a cut-off bag keeps it too)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})
        self._stream.flush()

    @property
    def topics(self) -> dict[str, str]:
        """Map topic -> type name of every channel so far."""
        return {t.name: t.type_name for t in self._topics.values()}

    def add_topic(self, topic: str, type_name: str,
                  qos_profiles: Sequence[Mapping[str, Any]] = ()) -> int:
        """Register a channel (once per topic) and its schema; returns the channel id."""
        if topic in self._topics:
            return self._topics[topic].channel_id
        package, name = msgdefs.split_type_name(type_name)
        type_name = f'{package}/msg/{name}'
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=type_name, encoding='ros2msg',
                data=msgdefs.full_text(type_name).encode())
            self._schemas[type_name] = schema_id
        qos_text = dump_qos_profiles(qos_profiles) if qos_profiles else ''
        digest = msgdefs.type_hash(type_name)
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=schema_id,
            metadata={'offered_qos_profiles': qos_text, 'topic_type_hash': digest})
        self._topics[topic] = _Topic(channel_id, topic, type_name, qos_text, digest)
        return channel_id

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one serialized (CDR) message of a registered topic."""
        entry = self._topics[topic]
        self._writer.add_message(
            channel_id=entry.channel_id, log_time=int(log_time_ns), data=bytes(data),
            publish_time=int(publish_time_ns if publish_time_ns is not None else log_time_ns),
            sequence=entry.count)
        entry.count += 1
        if self._first_ns is None or log_time_ns < self._first_ns:
            self._first_ns = int(log_time_ns)
        self._last_ns = max(self._last_ns, int(log_time_ns))

    def maybe_flush(self) -> bool:
        """Close and flush the open chunk if ``flush_period_s`` has passed; True if it did."""
        now = time.monotonic()
        if now - self._last_flush < self._flush_period_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Write the open chunk out now (a killed writer keeps everything up to here)."""
        self._writer.flush()
        self._last_flush = time.monotonic()
        self.flushed_messages = self.message_count

    @property
    def message_count(self) -> int:
        """Messages written so far (some may still be in the open chunk)."""
        return sum(t.count for t in self._topics.values())

    def abandon(self) -> None:
        """Close the file without finalizing it, after a write failed (disk full).

        Nothing more is written on purpose; the file keeps what reached it (readable up to the
        last whole chunk, as after ``kill -9``). Errors of the close itself are ignored.
        """
        if self.closed:
            return
        self.closed = True
        try:
            self._stream.close()
        except OSError:
            pass  # the buffered tail could not be written either; the file stays as it is

    def metadata(self) -> dict[str, Any]:
        """Return the rosbag2 metadata of the bag, as a ``metadata.yaml`` would hold it."""
        start = self._first_ns or 0
        duration = max(0, self._last_ns - start)
        count = sum(t.count for t in self._topics.values())
        return {
            'version': METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': count,
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': t.name,
                        'type': t.type_name,
                        'serialization_format': 'cdr',
                        'offered_qos_profiles': t.qos_text,
                        'type_description_hash': t.type_hash,
                    },
                    'message_count': t.count,
                }
                for t in self._topics.values()
            ],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [self.path.name],
            'files': [{
                'path': self.path.name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': count,
            }],
            'custom_data': {},
            'ros_distro': ROS_DISTRO,
        }

    def close(self) -> None:
        """Write the rosbag2 metadata record, the summary and the footer; close the file."""
        if self.closed:
            return
        self.closed = True
        serialized = yaml.safe_dump(self.metadata(), default_flow_style=False, sort_keys=False)
        self._writer.add_metadata('rosbag2', {'serialized_metadata': serialized,
                                              'ros_distro': ROS_DISTRO})
        self._writer.finish()
        self._stream.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
