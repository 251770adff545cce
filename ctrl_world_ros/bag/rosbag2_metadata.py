"""The bag metadata rosbag2 (Jazzy) keeps in an MCAP file.

rosbag2's MCAP storage plugin writes, when a bag is closed, one MCAP metadata record named
``rosbag2`` whose key ``serialized_metadata`` holds the bag's ``BagMetadata`` as YAML
(version 9): ``version``, ``storage_identifier`` ('mcap'), ``duration``
(``{nanoseconds}``), ``starting_time`` (``{nanoseconds_since_epoch}``), ``message_count``,
``topics_with_message_count`` (``topic_metadata``: ``name``, ``type``,
``serialization_format``, ``offered_qos_profiles`` as a YAML sequence,
``type_description_hash``; and ``message_count``), ``compression_format``,
``compression_mode``, ``relative_file_paths``, ``files`` (``path``, ``starting_time``,
``duration``, ``message_count``), ``custom_data`` (string map) and ``ros_distro``.
When reading, rosbag2 takes the counts and times from the MCAP statistics record and the
topics from the channels, and this record for the version, ``ros_distro`` and
``custom_data``. The same mapping under ``rosbag2_bagfile_information`` is a bag
directory's ``metadata.yaml``.
"""

from dataclasses import dataclass
from typing import Any, Dict, Mapping, Sequence, Tuple

import yaml

from ctrl_world_ros.bag.qos import QosProfile

ROSBAG2_METADATA_NAME = 'rosbag2'
SERIALIZED_METADATA_KEY = 'serialized_metadata'
METADATA_VERSION = 9
STORAGE_IDENTIFIER = 'mcap'
ROS_DISTRO = 'jazzy'
SERIALIZATION_FORMAT = 'cdr'


@dataclass(frozen=True)
class TopicSummary:
    """One topic as rosbag2's bag metadata lists it.

    Attributes:
        name: topic name.
        msg_type: 'pkg/msg/Type'.
        offered_qos_profiles: the publishers' offered profiles.
        type_description_hash: RIHS01 hash, '' when unknown.
        message_count: messages recorded on the topic.
        serialization_format: 'cdr'.

    """

    name: str
    msg_type: str
    offered_qos_profiles: Tuple[QosProfile, ...]
    type_description_hash: str
    message_count: int
    serialization_format: str = SERIALIZATION_FORMAT

    def __post_init__(self):
        if self.message_count < 0:
            raise ValueError(f'message_count must be >= 0, got {self.message_count!r}')

    def to_rosbag2(self) -> Dict[str, Any]:
        """Return the ``TopicInformation`` mapping rosbag2 writes."""
        return {
            'topic_metadata': {
                'name': self.name,
                'type': self.msg_type,
                'serialization_format': self.serialization_format,
                'offered_qos_profiles': [p.to_rosbag2() for p in self.offered_qos_profiles],
                'type_description_hash': self.type_description_hash,
            },
            'message_count': self.message_count,
        }


def bag_metadata(file_name: str, topics: Sequence[TopicSummary], starting_time_ns: int,
                 duration_ns: int, custom_data: Mapping[str, str]) -> Dict[str, Any]:
    """Return rosbag2's ``BagMetadata`` mapping for a one-file MCAP bag.

    Args:
        file_name: the MCAP file's name (rosbag2 lists paths relative to the bag).
        topics: every topic with its message count.
        starting_time_ns: log time of the first message (ns since the epoch of the clock).
        duration_ns: last minus first log time (ns).
        custom_data: free string map (rosbag2's ``custom_data``).

    """
    message_count = sum(topic.message_count for topic in topics)
    return {
        'version': METADATA_VERSION,
        'storage_identifier': STORAGE_IDENTIFIER,
        'duration': {'nanoseconds': int(duration_ns)},
        'starting_time': {'nanoseconds_since_epoch': int(starting_time_ns)},
        'message_count': message_count,
        'topics_with_message_count': [topic.to_rosbag2() for topic in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [file_name],
        'files': [{
            'path': file_name,
            'starting_time': {'nanoseconds_since_epoch': int(starting_time_ns)},
            'duration': {'nanoseconds': int(duration_ns)},
            'message_count': message_count,
        }],
        'custom_data': {str(k): str(v) for k, v in custom_data.items()},
        'ros_distro': ROS_DISTRO,
    }


def serialize_bag_metadata(metadata: Mapping[str, Any]) -> str:
    """Return the YAML text of a ``BagMetadata`` mapping (the ``serialized_metadata`` value)."""
    return yaml.safe_dump(dict(metadata), sort_keys=False, default_flow_style=False)


def metadata_yaml_document(metadata: Mapping[str, Any]) -> str:
    """Return a bag directory's ``metadata.yaml`` text for a ``BagMetadata`` mapping."""
    return yaml.safe_dump({'rosbag2_bagfile_information': dict(metadata)}, sort_keys=False,
                          default_flow_style=False)


def parse_bag_metadata(text: str) -> Dict[str, Any]:
    """Parse a ``serialized_metadata`` YAML text into a mapping."""
    node = yaml.safe_load(text)
    if not isinstance(node, dict) or 'version' not in node:
        raise ValueError('serialized_metadata is not a rosbag2 BagMetadata mapping')
    return node
