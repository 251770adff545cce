"""MCAP episode recording: rosbag2-compatible writer, reader, recovery (no rclpy).

Video / contact-sheet export (OpenCV) lives in ``ctrl_world_ros.bag.export``; the default
topic names and types in ``ctrl_world_ros.bag.topics``.
"""

from ctrl_world_ros.bag.bag_directory import write_bag_directory
from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata, OUTCOMES
from ctrl_world_ros.bag.episode_reader import (
    DecodedMessage, EpisodeReader, ImageSeries, JointStateSeries, RawMessage, TopicInfo)
from ctrl_world_ros.bag.episode_writer import EpisodeSummary, EpisodeWriter
from ctrl_world_ros.bag.errors import (
    BagError, EpisodeClosedError, IncompleteEpisodeError, InvalidTypeNameError,
    MessageDefinitionNotFoundError, NotAnEpisodeError, RecoveryError, TopicError)
from ctrl_world_ros.bag.msg_definitions import (
    get_message_definition, MessageDefinition, MessageDefinitionSource)
from ctrl_world_ros.bag.qos import qos_preset, QosProfile
from ctrl_world_ros.bag.recovery import is_complete, recover_episode, RecoveryReport
from ctrl_world_ros.bag.rewrite import set_episode_outcome
from ctrl_world_ros.bag.signal_finaliser import install_signal_finaliser, SignalFinaliser

__all__ = [
    'BagError', 'DecodedMessage', 'EpisodeClosedError', 'EpisodeMetadata', 'EpisodeReader',
    'EpisodeSummary', 'EpisodeWriter', 'ImageSeries', 'IncompleteEpisodeError',
    'InvalidTypeNameError', 'JointStateSeries', 'MessageDefinition',
    'MessageDefinitionNotFoundError', 'MessageDefinitionSource', 'NotAnEpisodeError',
    'OUTCOMES', 'QosProfile', 'RawMessage', 'RecoveryError', 'RecoveryReport',
    'SignalFinaliser', 'TopicError', 'TopicInfo', 'get_message_definition',
    'install_signal_finaliser', 'is_complete', 'qos_preset', 'recover_episode',
    'set_episode_outcome', 'write_bag_directory',
]
