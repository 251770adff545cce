"""Read an episode MCAP file without rclpy: metadata, topics, messages, numpy arrays.

Messages are decoded with ``mcap_ros2`` from the schema texts stored in the file, so any
rosbag2 MCAP file of the ``ros2`` profile can be read (``require_episode=False`` for files
without ``ctrl_world_episode`` metadata, e.g. real-robot recordings).
"""

from dataclasses import dataclass
from pathlib import Path
from typing import (
    Any, Dict, Iterable, Iterator, List, NamedTuple, Optional, Sequence, Tuple, Union)

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np

from ctrl_world_ros.bag.episode_metadata import EPISODE_METADATA_NAME, EpisodeMetadata
from ctrl_world_ros.bag.episode_writer import PROFILE, QOS_METADATA_KEY, TYPE_HASH_METADATA_KEY
from ctrl_world_ros.bag.errors import (
    BagError, IncompleteEpisodeError, NotAnEpisodeError, TopicError)
from ctrl_world_ros.bag.qos import parse_offered_qos_profiles, QosProfile
from ctrl_world_ros.bag.recovery import is_complete, recover_hint
from ctrl_world_ros.bag.rewrite import MCAP_MAGIC
from ctrl_world_ros.bag.rosbag2_metadata import (
    parse_bag_metadata, ROSBAG2_METADATA_NAME, SERIALIZED_METADATA_KEY)
from ctrl_world_ros.bag.topics import JOINT_STATES
from ctrl_world_ros.robot.actions import NS_PER_S

IMAGE_ENCODINGS = {'rgb8': (3, (0, 1, 2)), 'bgr8': (3, (2, 1, 0)),
                   'rgba8': (4, (0, 1, 2)), 'bgra8': (4, (2, 1, 0))}
TopicSelection = Optional[Union[str, Iterable[str]]]


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a file.

    Attributes:
        name: topic name.
        msg_type: 'pkg/msg/Type' (the schema name).
        message_count: messages on the topic.
        offered_qos_profiles: QoS recorded in the channel metadata (may be empty).
        type_hash: RIHS01 type hash from the channel metadata ('' if absent).

    """

    name: str
    msg_type: str
    message_count: int
    offered_qos_profiles: Tuple[QosProfile, ...]
    type_hash: str


class DecodedMessage(NamedTuple):
    """A message decoded by ``mcap_ros2`` (fields as attributes)."""

    topic: str
    log_time_ns: int
    message: Any


class RawMessage(NamedTuple):
    """A message as stored: CDR bytes and its record times."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


@dataclass(frozen=True)
class ImageSeries:
    """The images of one camera topic.

    Attributes:
        frames: [N, H, W, 3] uint8 RGB.
        log_times_ns: [N] int64 log (record) times.
        stamps_ns: [N] int64 header stamps.
        encodings: the encoding of each source message.

    """

    frames: np.ndarray
    log_times_ns: np.ndarray
    stamps_ns: np.ndarray
    encodings: Tuple[str, ...]


@dataclass(frozen=True)
class JointStateSeries:
    """Joint states of the selected joints.

    Attributes:
        names: the J joint names, in column order.
        positions: [N, J] float64 positions (rad; m for prismatic joints).
        velocities: [N, J] float64 velocities (rad/s), NaN where not published.
        log_times_ns: [N] int64 log (record) times.
        stamps_ns: [N] int64 header stamps.

    """

    names: Tuple[str, ...]
    positions: np.ndarray
    velocities: np.ndarray
    log_times_ns: np.ndarray
    stamps_ns: np.ndarray


def stamp_ns(header: Any) -> int:
    """Return a std_msgs/Header's stamp in ns."""
    return int(header.stamp.sec) * NS_PER_S + int(header.stamp.nanosec)


def image_to_rgb(message: Any) -> np.ndarray:
    """Return a sensor_msgs/Image (rgb8, bgr8, rgba8 or bgra8) as [H, W, 3] uint8 RGB."""
    encoding = str(message.encoding)
    if encoding not in IMAGE_ENCODINGS:
        raise BagError(
            f'image encoding {encoding!r} is not supported; use one of {tuple(IMAGE_ENCODINGS)}')
    channels, order = IMAGE_ENCODINGS[encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    if step < width * channels:
        raise BagError(f'image step {step} is less than width {width} x {channels} channels')
    data = np.frombuffer(bytes(message.data), dtype=np.uint8)
    if data.size < height * step:
        raise BagError(f'image data has {data.size} bytes, expected {height} x {step}')
    rows = data[:height * step].reshape(height, step)[:, :width * channels]
    pixels = rows.reshape(height, width, channels)
    return np.ascontiguousarray(pixels[:, :, list(order)])


class EpisodeReader:
    """Reads one MCAP episode file; a context manager."""

    def __init__(self, path: Union[str, Path], *, require_episode: bool = True):
        """Open ``path`` and read its summary and metadata.

        Raises:
            FileNotFoundError: no file at ``path``.
            NotAnEpisodeError: not an MCAP file of the ros2 profile, or (with
                ``require_episode``) without ``ctrl_world_episode`` metadata.
            IncompleteEpisodeError: the file has no footer / summary (see recover_episode).

        """
        self._path = Path(path)
        if not self._path.is_file():
            raise FileNotFoundError(f'no episode file at {self._path}')
        with open(self._path, 'rb') as stream:
            magic = stream.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise NotAnEpisodeError(f'{self._path} is not an MCAP file (bad magic {magic!r})')
        if not is_complete(self._path):
            raise IncompleteEpisodeError(
                f'{self._path} has no MCAP footer (its writer did not close it); '
                f'{recover_hint(self._path)}')
        self._stream = open(self._path, 'rb')
        try:
            self._open(require_episode)
        except BaseException:
            self._stream.close()
            raise

    def _open(self, require_episode: bool) -> None:
        self._reader = make_reader(self._stream, decoder_factories=[DecoderFactory()])
        try:
            header = self._reader.get_header()
            summary = self._reader.get_summary()
            records = list(self._reader.iter_metadata())
        except (McapError, ValueError) as error:
            raise NotAnEpisodeError(f'{self._path} is not a readable MCAP file: {error}') from None
        if header.profile != PROFILE:
            raise NotAnEpisodeError(
                f'{self._path} has MCAP profile {header.profile!r}, not {PROFILE!r}')
        if summary is None or summary.statistics is None:
            raise IncompleteEpisodeError(
                f'{self._path} has no summary statistics; {recover_hint(self._path)}')
        self._summary = summary
        self._library = header.library
        episode = [r for r in records if r.name == EPISODE_METADATA_NAME]
        bag = [r for r in records if r.name == ROSBAG2_METADATA_NAME]
        self._metadata: Optional[EpisodeMetadata] = None
        if episode:
            try:
                self._metadata = EpisodeMetadata.from_record(episode[-1].metadata)
            except (TypeError, ValueError) as error:
                raise NotAnEpisodeError(f'{self._path}: bad episode metadata: {error}') from None
        elif require_episode:
            raise NotAnEpisodeError(
                f'{self._path} has no {EPISODE_METADATA_NAME!r} metadata record: not a '
                'ctrl_world_ros episode (pass require_episode=False to read it anyway)')
        self._bag_metadata: Optional[Dict[str, Any]] = None
        if bag and SERIALIZED_METADATA_KEY in bag[-1].metadata:
            try:
                self._bag_metadata = parse_bag_metadata(bag[-1].metadata[SERIALIZED_METADATA_KEY])
            except ValueError:
                self._bag_metadata = None
        self._other_metadata = {r.name: dict(r.metadata) for r in records
                                if r.name not in (EPISODE_METADATA_NAME, ROSBAG2_METADATA_NAME)}

    @property
    def path(self) -> Path:
        """Return the file read."""
        return self._path

    @property
    def metadata(self) -> Optional[EpisodeMetadata]:
        """Return the episode's ``EpisodeMetadata`` (None for a non-episode file)."""
        return self._metadata

    @property
    def rosbag2_metadata(self) -> Optional[Dict[str, Any]]:
        """Return the parsed ``rosbag2`` ``serialized_metadata`` record, if any."""
        return self._bag_metadata

    @property
    def metadata_records(self) -> Dict[str, Dict[str, str]]:
        """Return further metadata records by name (not the episode or rosbag2 ones)."""
        return {name: dict(data) for name, data in self._other_metadata.items()}

    @property
    def library(self) -> str:
        """Return the MCAP header's library string."""
        return self._library

    @property
    def message_count(self) -> int:
        """Return the number of messages in the file."""
        return int(self._summary.statistics.message_count)

    @property
    def start_time_ns(self) -> int:
        """Return the first log time (ns)."""
        return int(self._summary.statistics.message_start_time)

    @property
    def end_time_ns(self) -> int:
        """Return the last log time (ns)."""
        return int(self._summary.statistics.message_end_time)

    @property
    def chunk_count(self) -> int:
        """Return the number of chunks."""
        return len(self._summary.chunk_indexes)

    def topics(self) -> Dict[str, TopicInfo]:
        """Return topic name -> ``TopicInfo`` (type, message count, QoS, type hash)."""
        counts = self._summary.statistics.channel_message_counts
        result: Dict[str, TopicInfo] = {}
        for channel_id, channel in sorted(self._summary.channels.items()):
            schema = self._summary.schemas.get(channel.schema_id)
            try:
                profiles = parse_offered_qos_profiles(channel.metadata.get(QOS_METADATA_KEY, ''))
            except ValueError:
                profiles = ()
            result[channel.topic] = TopicInfo(
                name=channel.topic, msg_type=schema.name if schema else '',
                message_count=int(counts.get(channel_id, 0)), offered_qos_profiles=profiles,
                type_hash=channel.metadata.get(TYPE_HASH_METADATA_KEY, ''))
        return result

    def schema_text(self, topic: str) -> str:
        """Return the stored ``ros2msg`` schema text of ``topic``."""
        for channel in self._summary.channels.values():
            if channel.topic == topic:
                return self._summary.schemas[channel.schema_id].data.decode('utf-8')
        raise self._unknown(topic)

    def messages(self, topics: TopicSelection = None, start_ns: Optional[int] = None,
                 end_ns: Optional[int] = None) -> Iterator[DecodedMessage]:
        """Yield decoded messages in log-time order, in ``[start_ns, end_ns)``."""
        selected = self._select(topics)
        for _, channel, message, decoded in self._reader.iter_decoded_messages(
                topics=selected, starting_at=start_ns, ending_before=end_ns,
                log_time_order=True):
            yield DecodedMessage(channel.topic, int(message.log_time), decoded)

    def raw_messages(self, topics: TopicSelection = None, start_ns: Optional[int] = None,
                     end_ns: Optional[int] = None) -> Iterator[RawMessage]:
        """Yield stored CDR messages in log-time order, in ``[start_ns, end_ns)``."""
        selected = self._select(topics)
        for _, channel, message in self._reader.iter_messages(
                topics=selected, starting_at=start_ns, ending_before=end_ns,
                log_time_order=True):
            yield RawMessage(channel.topic, int(message.log_time), int(message.publish_time),
                             int(message.sequence), bytes(message.data))

    def images(self, topic: str) -> ImageSeries:
        """Return every image of a sensor_msgs/Image topic as [N, H, W, 3] uint8 RGB."""
        self._require_type(topic, 'sensor_msgs/msg/Image')
        frames: List[np.ndarray] = []
        log_times: List[int] = []
        stamps: List[int] = []
        encodings: List[str] = []
        for item in self.messages(topic):
            frame = image_to_rgb(item.message)
            if frames and frame.shape != frames[0].shape:
                raise BagError(f'{topic}: image {len(frames)} is {frame.shape[:2]}, the first '
                               f'is {frames[0].shape[:2]} (H, W)')
            frames.append(frame)
            log_times.append(item.log_time_ns)
            stamps.append(stamp_ns(item.message.header))
            encodings.append(str(item.message.encoding))
        stacked = np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)
        return ImageSeries(frames=stacked, log_times_ns=np.asarray(log_times, np.int64),
                           stamps_ns=np.asarray(stamps, np.int64), encodings=tuple(encodings))

    def joint_states(self, topic: str = JOINT_STATES, joints: Optional[Sequence[str]] = None,
                     num_joints: int = 7) -> JointStateSeries:
        """Return joint positions / velocities [N, J] of the named joints.

        Args:
            topic: a sensor_msgs/JointState topic.
            joints: joint names to extract, in column order; default: the first
                ``num_joints`` names of the first message (the arm's 7 joints).
            num_joints: J when ``joints`` is not given.

        """
        self._require_type(topic, 'sensor_msgs/msg/JointState')
        names: Optional[Tuple[str, ...]] = tuple(joints) if joints is not None else None
        positions: List[np.ndarray] = []
        velocities: List[np.ndarray] = []
        log_times: List[int] = []
        stamps: List[int] = []
        for item in self.messages(topic):
            message = item.message
            message_names = [str(n) for n in message.name]
            if names is None:
                if len(message_names) < num_joints:
                    raise BagError(f'{topic}: first message has {len(message_names)} joints, '
                                   f'fewer than {num_joints}')
                names = tuple(message_names[:num_joints])
            index = {name: i for i, name in enumerate(message_names)}
            missing = [name for name in names if name not in index]
            if missing:
                raise BagError(f'{topic}: message {len(positions)} lacks joints {missing}')
            columns = [index[name] for name in names]
            position = np.asarray(message.position, np.float64)
            velocity = np.asarray(message.velocity, np.float64)
            positions.append(position[columns])
            velocities.append(velocity[columns] if velocity.size == position.size
                              else np.full(len(columns), np.nan))
            log_times.append(item.log_time_ns)
            stamps.append(stamp_ns(message.header))
        width = len(names) if names is not None else num_joints
        return JointStateSeries(
            names=names or (),
            positions=np.asarray(positions, np.float64).reshape(-1, width),
            velocities=np.asarray(velocities, np.float64).reshape(-1, width),
            log_times_ns=np.asarray(log_times, np.int64), stamps_ns=np.asarray(stamps, np.int64))

    def close(self) -> None:
        """Close the file."""
        self._stream.close()

    def __enter__(self) -> 'EpisodeReader':
        """Return self."""
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        """Close the file."""
        self.close()

    def _select(self, topics: TopicSelection) -> Optional[List[str]]:
        if topics is None:
            return None
        selected = [topics] if isinstance(topics, str) else list(topics)
        known = {channel.topic for channel in self._summary.channels.values()}
        for topic in selected:
            if topic not in known:
                raise self._unknown(topic)
        return selected

    def _require_type(self, topic: str, msg_type: str) -> None:
        info = self.topics().get(topic)
        if info is None:
            raise self._unknown(topic)
        if info.msg_type != msg_type:
            raise TopicError(f'{topic!r} carries {info.msg_type}, not {msg_type}')

    def _unknown(self, topic: str) -> TopicError:
        known = sorted({channel.topic for channel in self._summary.channels.values()})
        return TopicError(f'{self._path.name} has no topic {topic!r}; it has {known}')
