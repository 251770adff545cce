"""One topic of an episode file being written: its channel, and its messages as CDR bytes.

:class:`WriterChannel` is what :class:`~ctrl_world_ros.bag.episode_writer.EpisodeWriter`
keeps per registered topic (MCAP channel id, schema text, offered QoS, type hash and
counters); :meth:`WriterChannel.encode` turns a message into the bytes stored: a dict of
fields (numpy arrays allowed, :func:`coerce_message`) is encoded to CDR, rclpy's CDR bytes
are checked and stored canonically (see :mod:`ctrl_world_ros.bag.cdr`).
"""

from dataclasses import dataclass
from typing import Any, Callable, Optional, Tuple

from mcap_ros2._dynamic import serialize_dynamic
import numpy as np

from ctrl_world_ros.bag.cdr import CdrLayoutError, CdrSizer
from ctrl_world_ros.bag.qos import QosProfile

_CDR_HEADERS = (b'\x00\x00', b'\x00\x01')


def coerce_message(value: Any) -> Any:
    """Make a dict message encodable: numpy arrays to bytes (uint8) or lists."""
    if isinstance(value, dict):
        return {key: coerce_message(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [coerce_message(item) for item in value]
    if isinstance(value, np.ndarray):
        if value.dtype == np.uint8:
            return np.ascontiguousarray(value).tobytes()
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass
class WriterChannel:
    """A registered topic: its channel, schema, QoS, counters and cached encoders.

    Attributes:
        name: the topic name.
        msg_type: the schema name ('pkg/msg/Type').
        channel_id: the MCAP channel.
        schema_text: the schema's definition text.
        profiles: the offered QoS profiles.
        type_hash: the type description hash ('' when unknown).
        canonicalise: raw CDR bytes are cut to length and their padding zeroed (False for
            copied channels, and once a type turns out not to be laid out by the sizer).
        count: messages written.
        sequence: the next default sequence number.
        encoder: the dict encoder (built on first use).
        sizer: the CDR sizer of raw messages (built on first use).

    """

    name: str
    msg_type: str
    channel_id: int
    schema_text: str
    profiles: Tuple[QosProfile, ...]
    type_hash: str
    canonicalise: bool = True
    count: int = 0
    sequence: int = 0
    encoder: Optional[Callable[[Any], bytes]] = None
    sizer: Optional[CdrSizer] = None

    def encode(self, message: Any) -> bytes:
        """Return the bytes to store of a dict message or of rclpy's CDR bytes.

        Raises:
            ValueError: raw bytes without a CDR header, or that do not fit the type.

        """
        if isinstance(message, (bytes, bytearray, memoryview)):
            data = bytes(message)
            if len(data) < 4 or data[:2] not in _CDR_HEADERS:
                raise ValueError(
                    f'raw message for {self.name!r} does not start with a CDR encapsulation '
                    f'header (got {data[:4]!r}); pass rclpy.serialization.serialize_message '
                    'output or a dict')
            if not self.canonicalise:
                return data
            if self.sizer is None:
                try:
                    self.sizer = CdrSizer(self.msg_type, self.schema_text)
                except CdrLayoutError:  # e.g. wstring fields: store the bytes as given
                    self.canonicalise = False
                    return data
            try:
                return self.sizer.canonical(data)
            except CdrLayoutError as error:
                raise ValueError(f'raw message for {self.name!r} ({self.msg_type}): '
                                 f'{error}') from None
        if self.encoder is None:
            self.encoder = serialize_dynamic(self.msg_type, self.schema_text)[self.msg_type]
        return self.encoder(coerce_message(message) if isinstance(message, dict) else message)
