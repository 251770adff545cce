"""Write one imagined episode to one rosbag2-compatible MCAP file (no rclpy needed).

The file follows the MCAP ``ros2`` profile as rosbag2 (Jazzy) writes it: one schema per
message type (encoding ``ros2msg``, the full definition text built from the installed
``.msg`` files), one channel per topic (message encoding ``cdr``, channel metadata
``offered_qos_profiles`` and ``topic_type_hash``), chunked messages with message
indexes, a summary with statistics, and on close the ``rosbag2`` metadata record.
Episode metadata goes into a ``ctrl_world_episode`` metadata record (written when the
file is opened and again, complete, when it is closed).

Crash safety: ``flush_chunk()`` ends the current chunk and pushes it to the file (call it
after every 1-s chunk of control steps); a killed process loses at most the chunk in
progress (``ctrl_world_ros.bag.recovery.recover_episode`` rebuilds the file).
SIGINT/SIGTERM: call ``close()`` in the process's shutdown path (the ROS node does, in
its ``finally``), or ``install_signal_finaliser(writer)``
(:mod:`ctrl_world_ros.bag.signal_finaliser`) in a plain-Python recorder. Each topic's
channel and message encoding: :mod:`ctrl_world_ros.bag.writer_channel`.
"""

from dataclasses import dataclass
import os
from pathlib import Path
import threading
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple, TYPE_CHECKING, Union

from mcap.writer import CompressionType, LIBRARY_IDENTIFIER, Writer
import numpy as np

import ctrl_world_ros
from ctrl_world_ros.bag.episode_metadata import (
    EPISODE_METADATA_NAME, EpisodeMetadata, utc_now_iso)
from ctrl_world_ros.bag.errors import EpisodeClosedError, TopicError
from ctrl_world_ros.bag.msg_definitions import (
    canonical_type_name, MessageDefinitionSource, SCHEMA_ENCODING)
from ctrl_world_ros.bag.qos import (
    offered_qos_profiles_yaml, parse_offered_qos_profiles, QosLike, QosProfile, resolve_qos)
from ctrl_world_ros.bag.rosbag2_metadata import (
    bag_metadata, ROSBAG2_METADATA_NAME, SERIALIZATION_FORMAT, serialize_bag_metadata,
    SERIALIZED_METADATA_KEY, TopicSummary)
from ctrl_world_ros.bag.topics import default_topics
from ctrl_world_ros.bag.writer_channel import WriterChannel

if TYPE_CHECKING:  # the finaliser's module imports this one
    from ctrl_world_ros.bag.signal_finaliser import SignalFinaliser

PROFILE = 'ros2'
QOS_METADATA_KEY = 'offered_qos_profiles'
TYPE_HASH_METADATA_KEY = 'topic_type_hash'
DEFAULT_CHUNK_SIZE = 64 * 1024 * 1024
COMPRESSIONS = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE}
RESERVED_METADATA_NAMES = (ROSBAG2_METADATA_NAME, EPISODE_METADATA_NAME)


def library_identifier() -> str:
    """Return the MCAP header's library string (this package and the mcap library)."""
    return f'ctrl_world_ros {ctrl_world_ros.__version__}; {LIBRARY_IDENTIFIER}'


@dataclass(frozen=True)
class EpisodeSummary:
    """What a closed episode file holds.

    Attributes:
        path: the MCAP file.
        message_count: messages written.
        topic_counts: messages per topic.
        start_time_ns: first log time (ns), 0 without messages.
        end_time_ns: last log time (ns), 0 without messages.
        chunk_count: chunks ended by ``flush_chunk()`` or by the chunk size.
        metadata: the final episode metadata.

    """

    path: Path
    message_count: int
    topic_counts: Mapping[str, int]
    start_time_ns: int
    end_time_ns: int
    chunk_count: int
    metadata: EpisodeMetadata


class EpisodeWriter:
    """Writes one episode to one MCAP file; a context manager (closes on exit).

    Thread-safe: ``write`` may be called from an executor thread while another thread
    closes the file.
    """

    def __init__(self, path: Union[str, Path],
                 metadata: Union[EpisodeMetadata, Mapping[str, Any]], *,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, compression: Optional[str] = 'zstd',
                 fsync: bool = True, overwrite: bool = False,
                 definitions: Optional[MessageDefinitionSource] = None):
        """Create the file and write its header and the episode metadata.

        Args:
            path: the ``.mcap`` file to create (its folder must exist).
            metadata: ``EpisodeMetadata`` or a dict for ``EpisodeMetadata.from_dict``; an
                empty ``start_time`` is set to now (UTC).
            chunk_size: bytes after which a chunk is ended automatically (the default,
                64 MiB, leaves chunk boundaries to ``flush_chunk()``).
            compression: chunk compression, 'zstd', 'lz4' or 'none' / None.
            fsync: ``flush_chunk()`` also fsyncs the file (survives power loss).
            overwrite: replace an existing file instead of raising FileExistsError.
            definitions: where message definitions are found (default: installed ones).

        """
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f'chunk_size must be an int >= 1 (bytes), got {chunk_size!r}')
        compression_key = 'none' if compression is None else compression
        if compression_key not in COMPRESSIONS:
            raise ValueError(
                f'compression must be one of {tuple(COMPRESSIONS)} or None, got {compression!r}')
        if not isinstance(metadata, EpisodeMetadata):
            metadata = EpisodeMetadata.from_dict(metadata)
        if not metadata.start_time:
            metadata = metadata.with_changes(start_time=utc_now_iso())
        self._path = Path(path)
        self._metadata = metadata
        self._fsync = fsync
        self._definitions = definitions or MessageDefinitionSource()
        self._lock = threading.Lock()
        self._main_busy = False
        self._pending: Optional[Tuple['SignalFinaliser', int]] = None
        self._topics: Dict[str, WriterChannel] = {}
        self._schemas: Dict[Tuple[str, str, bytes], int] = {}
        self._message_count = 0
        self._chunk_count = 0
        self._start_ns: Optional[int] = None
        self._end_ns: Optional[int] = None
        self._closed = False
        self._stream = open(self._path, 'wb' if overwrite else 'xb')
        try:
            self._writer = Writer(self._stream, chunk_size=chunk_size,
                                  compression=COMPRESSIONS[compression_key])
            self._writer.start(profile=PROFILE, library=library_identifier())
            self._writer.add_metadata(EPISODE_METADATA_NAME, metadata.to_record())
            self._stream.flush()
        except BaseException:
            self._stream.close()
            raise

    @property
    def path(self) -> Path:
        """Return the MCAP file being written."""
        return self._path

    @property
    def metadata(self) -> EpisodeMetadata:
        """Return the episode's ``EpisodeMetadata`` (final once closed)."""
        return self._metadata

    @property
    def closed(self) -> bool:
        """Return True once ``close()`` ran."""
        return self._closed

    @property
    def message_count(self) -> int:
        """Return the number of messages written so far."""
        return self._message_count

    def topics(self) -> Dict[str, str]:
        """Return registered topic name -> message type."""
        return {name: topic.msg_type for name, topic in self._topics.items()}

    def register_topic(self, topic: str, msg_type: str, qos: QosLike = 'reliable') -> None:
        """Register a topic (its schema and channel); registering it again is a no-op.

        Args:
            topic: absolute topic name, e.g. '/joint_states'.
            msg_type: 'pkg/msg/Type' (the installed ``.msg`` definition is used).
            qos: offered QoS: a preset name ('sensor_data', 'reliable', 'transient_local',
                'clock', ...), a ``QosProfile`` or a sequence of them.

        """
        msg_type = canonical_type_name(msg_type)
        profiles = resolve_qos(qos)
        with self._locked():
            if self._known(topic, msg_type):
                return
            definition = self._definitions.definition(msg_type)
            channel_metadata = {QOS_METADATA_KEY: offered_qos_profiles_yaml(profiles),
                                TYPE_HASH_METADATA_KEY: definition.type_hash}
            self._add_channel(topic, msg_type, SCHEMA_ENCODING, definition.data,
                              channel_metadata, profiles, definition.type_hash)

    def register_default_topics(self, names: Optional[Iterable[str]] = None) -> None:
        """Register the default episode topics (all, or those named), with default QoS."""
        wanted = None if names is None else set(names)
        specs = [spec for spec in default_topics() if wanted is None or spec.name in wanted]
        if wanted is not None:
            unknown = wanted - {spec.name for spec in specs}
            if unknown:
                raise TopicError(f'not default episode topics: {sorted(unknown)}')
        for spec in specs:
            self.register_topic(spec.name, spec.msg_type, spec.qos)

    def copy_topic(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   channel_metadata: Mapping[str, str]) -> None:
        """Register a topic with a given schema and channel metadata (to copy a file)."""
        with self._locked():
            if self._known(topic, schema_name):
                return
            metadata = dict(channel_metadata)
            try:
                profiles = parse_offered_qos_profiles(metadata.get(QOS_METADATA_KEY, ''))
            except ValueError:
                profiles = ()
            self._add_channel(topic, schema_name, schema_encoding, bytes(schema_data), metadata,
                              profiles, metadata.get(TYPE_HASH_METADATA_KEY, ''),
                              canonicalise=False)

    def write(self, topic: str, message: Union[Mapping[str, Any], bytes, bytearray, memoryview],
              log_time_ns: int, publish_time_ns: Optional[int] = None,
              sequence: Optional[int] = None) -> None:
        """Write one message.

        Args:
            topic: a registered topic.
            message: a dict of the message's fields (encoded to CDR here; numpy arrays
                allowed), or the CDR bytes rclpy serialized (``serialize_message``); raw
                bytes are checked against the topic's type and stored canonically: cut to
                the message's exact length, alignment padding zeroed (rmw's buffers carry
                slack and uninitialised padding, see ``ctrl_world_ros.bag.cdr``).
            log_time_ns: receive / record time in ns (the episode's sim time).
            publish_time_ns: publish time in ns (default: ``log_time_ns``).
            sequence: message sequence number (default: per-topic counter from 0).

        """
        for name, value in (('log_time_ns', log_time_ns), ('publish_time_ns', publish_time_ns)):
            if value is not None and (not isinstance(value, (int, np.integer)) or value < 0):
                raise ValueError(f'{name} must be an int >= 0 (ns), got {value!r}')
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        with self._locked():
            entry = self._topics.get(topic)
            if entry is None:
                raise TopicError(f'topic {topic!r} is not registered; call register_topic first')
            data = entry.encode(message)
            seq = entry.sequence if sequence is None else int(sequence)
            before = self._stream.tell()
            self._writer.add_message(entry.channel_id, log_time=log_time_ns, data=data,
                                     publish_time=publish_time_ns, sequence=seq)
            if self._stream.tell() != before:  # the chunk size was reached: a chunk ended
                self._chunk_count += 1
            entry.sequence = seq + 1
            entry.count += 1
            self._message_count += 1
            self._start_ns = log_time_ns if self._start_ns is None else min(self._start_ns,
                                                                            log_time_ns)
            self._end_ns = log_time_ns if self._end_ns is None else max(self._end_ns, log_time_ns)

    def add_metadata_record(self, name: str, data: Mapping[str, str]) -> None:
        """Write a further MCAP metadata record (names 'rosbag2' and the episode's reserved)."""
        if name in RESERVED_METADATA_NAMES:
            raise ValueError(f'metadata record name {name!r} is reserved')
        record = {str(k): str(v) for k, v in data.items()}
        with self._locked():
            self._writer.add_metadata(name, record)

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0,
                       create_time_ns: int = 0) -> None:
        """Write an MCAP attachment (e.g. the node's parameters file)."""
        with self._locked():
            self._writer.add_attachment(create_time=create_time_ns, log_time=log_time_ns,
                                        name=name, media_type=media_type, data=bytes(data))

    def flush_chunk(self) -> None:
        """End the current chunk and push it to the file (fsync'd when ``fsync``)."""
        with self._locked():
            self._flush()

    def close(self, outcome: Optional[str] = None, labeller: str = '') -> EpisodeSummary:
        """Finish the file: final chunk, rosbag2 and episode metadata, summary, footer.

        Args:
            outcome: set the episode outcome ('success' / 'failure' / 'unlabelled').
            labeller: who set the outcome.

        Returns:
            what the file holds. Closing twice returns the same summary.

        """
        with _WriterLock(self, allow_closed=True):
            if self._closed:
                return self._summary()
            changes: Dict[str, str] = {}
            if outcome is not None:
                changes.update(outcome=outcome, labeller=labeller, labelled_at=utc_now_iso())
            if not self._metadata.end_time:
                changes['end_time'] = utc_now_iso()
            metadata = self._metadata.with_changes(**changes) if changes else self._metadata
            try:
                self._flush()
                self._writer.add_metadata(ROSBAG2_METADATA_NAME, {
                    SERIALIZED_METADATA_KEY: serialize_bag_metadata(self._bag_metadata(metadata))})
                self._writer.add_metadata(EPISODE_METADATA_NAME, metadata.to_record())
                self._writer.finish()
                self._metadata = metadata
                self._stream.flush()
                if self._fsync:
                    os.fsync(self._stream.fileno())
            finally:
                self._closed = True
                self._stream.close()
            return self._summary()

    def __enter__(self) -> 'EpisodeWriter':
        """Return self."""
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        """Close the file (outcome unchanged), also when an exception escapes."""
        self.close()

    # internals

    def _locked(self) -> '_WriterLock':
        return _WriterLock(self)

    def _known(self, topic: str, msg_type: str) -> bool:
        existing = self._topics.get(topic)
        if existing is None:
            return False
        if existing.msg_type != msg_type:
            raise TopicError(
                f'topic {topic!r} is registered as {existing.msg_type}, not {msg_type}')
        return True

    def _add_channel(self, topic: str, msg_type: str, encoding: str, data: bytes,
                     channel_metadata: Dict[str, str], profiles: Tuple[QosProfile, ...],
                     type_hash: str, canonicalise: bool = True) -> None:
        if not isinstance(topic, str) or not topic.startswith('/'):
            raise TopicError(f'topic name must be absolute, like /joint_states, got {topic!r}')
        key = (msg_type, encoding, data)
        if key not in self._schemas:
            self._schemas[key] = self._writer.register_schema(
                name=msg_type, encoding=encoding, data=data)
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=SERIALIZATION_FORMAT, schema_id=self._schemas[key],
            metadata=channel_metadata)
        self._topics[topic] = WriterChannel(topic, msg_type, channel_id, data.decode('utf-8'),
                                            profiles, type_hash, canonicalise=canonicalise)

    def _flush(self) -> None:
        self._check_open()
        before = self._stream.tell()
        self._writer.flush()
        if self._stream.tell() != before:
            self._chunk_count += 1
        if self._fsync:
            os.fsync(self._stream.fileno())

    def _check_open(self) -> None:
        if self._closed:
            raise EpisodeClosedError(f'episode {self._path} is closed')

    def _bag_metadata(self, metadata: EpisodeMetadata) -> Dict[str, Any]:
        topics = [TopicSummary(name=t.name, msg_type=t.msg_type, offered_qos_profiles=t.profiles,
                               type_description_hash=t.type_hash, message_count=t.count)
                  for t in self._topics.values()]
        start = self._start_ns or 0
        duration = (self._end_ns - self._start_ns) if self._start_ns is not None else 0
        return bag_metadata(self._path.name, topics, start, duration, metadata.to_record())

    def _summary(self) -> EpisodeSummary:
        return EpisodeSummary(
            path=self._path, message_count=self._message_count,
            topic_counts={name: t.count for name, t in self._topics.items()},
            start_time_ns=self._start_ns or 0, end_time_ns=self._end_ns or 0,
            chunk_count=self._chunk_count, metadata=self._metadata)

    def _signal_arrived(self, finaliser: 'SignalFinaliser', signum: int) -> bool:
        """Return True (and defer the signal) while the main thread is inside the writer."""
        if self._main_busy:
            self._pending = (finaliser, signum)
            return True
        return False


class _WriterLock:
    """Holds the writer's lock; runs a signal finalisation deferred while it was held.

    Signal handlers run in the main thread; while the main thread is inside (or waiting
    for) the lock, a signal is only recorded, and handled on the way out.
    """

    def __init__(self, writer: EpisodeWriter, allow_closed: bool = False):
        self._writer = writer
        self._allow_closed = allow_closed
        self._main = False

    def __enter__(self) -> None:
        writer = self._writer
        self._main = threading.current_thread() is threading.main_thread()
        if self._main:
            writer._main_busy = True
        writer._lock.acquire()
        if writer._closed and not self._allow_closed:
            self.__exit__(None, None, None)
            raise EpisodeClosedError(f'episode {writer.path} is closed')

    def __exit__(self, exc_type, exc, traceback) -> None:
        writer = self._writer
        writer._lock.release()
        if self._main:
            writer._main_busy = False
            pending, writer._pending = writer._pending, None
            if pending is not None:
                finaliser, signum = pending
                finaliser.finalise(signum, None)
