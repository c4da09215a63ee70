"""Read our ROS 2 MCAP bags back, finalized or cut off by a killed writer.

:func:`read_messages` streams the file record by record, so it needs no summary or footer: a
bag whose recorder died yields every message of its complete chunks, and stops quietly where
the file ends mid-record. :func:`recover` rewrites such a bag as a finalized one (what
``ros2 bag reindex`` does for rosbag2), so every other tool reads it too.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import struct
from typing import Iterator

import yaml
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from magcla_ros.bag.writer import BagWriter


@dataclasses.dataclass(frozen=True)
class BagMessage:
    """One message of a bag: its topic, type, CDR bytes and log time (ns)."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


@dataclasses.dataclass
class BagContents:
    """What :func:`scan` found: header profile, channels, metadata records, completeness."""

    profile: str = ''
    schemas: dict[int, Schema] = dataclasses.field(default_factory=dict)
    channels: dict[int, Channel] = dataclasses.field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    message_count: int = 0
    finalized: bool = False
    """True if the file ends with a footer (its writer closed it)."""
    stopped: str = ''
    """Why reading stopped before the end of the file ('' if it did not): the file ends inside
    a record (a killed writer), or a record is corrupt (its length, CRC or contents)."""


def _records(path: pathlib.Path, contents: BagContents) -> Iterator[object]:
    with open(path, 'rb') as stream:
        # No record can be longer than the file: a corrupt length fails here, before the
        # reader allocates for it. CRCs are checked where the writer stored them.
        size = os.fstat(stream.fileno()).st_size
        reader = StreamReader(stream, record_size_limit=size, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Header):
                    contents.profile = record.profile
                elif isinstance(record, Schema):
                    contents.schemas[record.id] = record
                elif isinstance(record, Channel):
                    contents.channels[record.id] = record
                elif isinstance(record, Metadata):
                    contents.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    contents.finalized = True
                yield record
        except (EndOfFile, EOFError) as error:
            # The file ends inside a record: its writer was killed. Everything before that
            # record is intact (chunks are written whole, then flushed).
            contents.stopped = f'the file ends inside a record ({type(error).__name__}) ' \
                f'at byte {stream.tell()} of {size}'
        except (McapError, ValueError, struct.error, UnicodeDecodeError) as error:
            contents.stopped = f'corrupt record near byte {stream.tell()} of {size}: ' \
                f'{type(error).__name__}: {error}'


def read_messages(path: str | os.PathLike[str], contents: BagContents | None = None
                  ) -> Iterator[BagMessage]:
    """Every message of the bag in file order; tolerates a file cut off by a killed writer.

    Pass ``contents`` to also collect the header, schemas, channels and metadata.
    """
    contents = contents if contents is not None else BagContents()
    for record in _records(pathlib.Path(path), contents):
        if isinstance(record, Message):
            channel = contents.channels[record.channel_id]
            schema = contents.schemas.get(channel.schema_id)
            contents.message_count += 1
            yield BagMessage(channel.topic, schema.name if schema else '', record.data,
                             record.log_time, record.publish_time)


def scan(path: str | os.PathLike[str]) -> BagContents:
    """Read the whole bag and return what it holds (messages counted, not kept)."""
    contents = BagContents()
    for _ in read_messages(path, contents):
        pass
    return contents


def recover(path: str | os.PathLike[str], output: str | os.PathLike[str]) -> int:
    """Rewrite a (possibly cut-off) bag at ``output``, finalized; returns the message count."""
    contents = BagContents()
    count = 0
    with BagWriter(output) as writer:
        for message in read_messages(path, contents):
            if message.topic not in writer.topics:
                channel = next(c for c in contents.channels.values() if c.topic == message.topic)
                qos = yaml.safe_load(channel.metadata.get('offered_qos_profiles') or '[]') or []
                writer.add_topic(message.topic, message.type_name, qos)
            writer.write(message.topic, message.data, message.log_time_ns,
                         message.publish_time_ns)
            count += 1
    return count
