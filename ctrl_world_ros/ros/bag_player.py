"""The bag player node: republishes a recorded episode with its recorded times and /clock.

For users without rosbag2 (``ros2 bag play``): one publisher per recorded topic, offering
the QoS recorded in the file (see ``ctrl_world_ros.bag.playback.playback_qos``), the
stored CDR bytes published as they are (header stamps unchanged), and
``rosgraph_msgs/Clock`` ticks from the recorded log times, paced at a chosen rate. The
schedule, topic selection and QoS rules are plain Python in ``ctrl_world_ros.bag.playback``.
Run it as ``ctrl-world bag play BAG``.
"""

from dataclasses import dataclass, field
import importlib
from pathlib import Path
import sys
import threading
import time
from typing import Dict, Optional, Sequence, Union

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy)
from rosgraph_msgs.msg import Clock
from tqdm import tqdm

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.msg_definitions import split_type_name
from ctrl_world_ros.bag.playback import (
    clock_qos, Pacer, playback_items, playback_qos, PlaybackConfig, resolve_bag_path,
    select_topics)
from ctrl_world_ros.bag.qos import QosProfile
from ctrl_world_ros.ros.conversions import stamp

NODE_NAME = 'bag_player'
ACK_TIMEOUT_S = 5.0
"""Wall seconds the player waits at the end for reliable subscribers to acknowledge."""

_HISTORY = {'keep_last': HistoryPolicy.KEEP_LAST, 'keep_all': HistoryPolicy.KEEP_ALL,
            'system_default': HistoryPolicy.SYSTEM_DEFAULT}
_RELIABILITY = {'reliable': ReliabilityPolicy.RELIABLE,
                'best_effort': ReliabilityPolicy.BEST_EFFORT,
                'system_default': ReliabilityPolicy.SYSTEM_DEFAULT}
_DURABILITY = {'volatile': DurabilityPolicy.VOLATILE,
               'transient_local': DurabilityPolicy.TRANSIENT_LOCAL,
               'system_default': DurabilityPolicy.SYSTEM_DEFAULT}
_LIVELINESS = {'automatic': LivelinessPolicy.AUTOMATIC,
               'manual_by_topic': LivelinessPolicy.MANUAL_BY_TOPIC,
               'system_default': LivelinessPolicy.SYSTEM_DEFAULT}


class PlayerError(RuntimeError):
    """A topic of the bag cannot be played (its message type is not installed here)."""


def message_class(msg_type: str) -> type:
    """Return the installed rclpy message class of 'pkg/msg/Type'."""
    package, name = split_type_name(msg_type)
    try:
        module = importlib.import_module(f'{package}.msg')
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise PlayerError(f'message type {msg_type} is not installed here (no Python '
                          f'module {package}.msg with {name})') from None


def rclpy_qos(profile: QosProfile) -> QoSProfile:
    """Return the rclpy ``QoSProfile`` of a recorded ``QosProfile`` (0 durations = default)."""
    qos = QoSProfile(history=_HISTORY.get(profile.history, HistoryPolicy.KEEP_LAST),
                     depth=max(profile.depth, 1),
                     reliability=_RELIABILITY.get(profile.reliability,
                                                  ReliabilityPolicy.RELIABLE),
                     durability=_DURABILITY.get(profile.durability, DurabilityPolicy.VOLATILE),
                     liveliness=_LIVELINESS.get(profile.liveliness,
                                                LivelinessPolicy.SYSTEM_DEFAULT))
    for name, value in (('deadline', profile.deadline_ns), ('lifespan', profile.lifespan_ns),
                        ('liveliness_lease_duration', profile.liveliness_lease_duration_ns)):
        if value:
            setattr(qos, name, Duration(nanoseconds=value))
    return qos


@dataclass
class PlaybackSummary:
    """What a playback published.

    Attributes:
        bag: the MCAP file played.
        topic_counts: messages published per topic (all loops).
        clock_ticks: /clock messages published.
        loops: complete passes through the bag.
        wall_s: wall-clock seconds from the first message to the last.
        interrupted: True when stopped before the end.

    """

    bag: Path
    topic_counts: Dict[str, int] = field(default_factory=dict)
    clock_ticks: int = 0
    loops: int = 0
    wall_s: float = 0.0
    interrupted: bool = False

    def to_dict(self) -> dict:
        """Return the summary as JSON-ready values."""
        return {'bag': str(self.bag), 'topic_counts': dict(self.topic_counts),
                'clock_ticks': self.clock_ticks, 'loops': self.loops,
                'wall_s': round(self.wall_s, 3), 'interrupted': self.interrupted}


class BagPlayerNode(Node):
    """Republishes one bag (see the module docstring); call :meth:`play`."""

    def __init__(self, bag: Union[str, Path], config: PlaybackConfig = None,
                 progress: bool = True, **node_options):
        """Open ``bag`` and create one publisher per selected topic (and the clock).

        Raises:
            FileNotFoundError: no bag at ``bag``.
            BagError: not a readable MCAP file, or a requested topic is not in it.
            PlayerError: a selected topic's message type is not installed.

        """
        self._config = config or PlaybackConfig()
        self._path = resolve_bag_path(bag)
        self._reader = EpisodeReader(self._path, require_episode=False)
        try:
            available = self._reader.topics()
            self._topics = select_topics(available, self._config)
            classes = {name: message_class(available[name].msg_type) for name in self._topics}
        except BaseException:
            self._reader.close()
            raise
        super().__init__(NODE_NAME, **node_options)
        self._stop = threading.Event()
        self._progress = progress
        self._counts = {name: available[name].message_count for name in self._topics}
        self._publishers_by_topic = {}
        for name in self._topics:
            qos = playback_qos(available[name].offered_qos_profiles,
                               self._config.min_queue_depth)
            self._publishers_by_topic[name] = self.create_publisher(classes[name], name,
                                                                    rclpy_qos(qos))
        self._summary = PlaybackSummary(self._path, dict.fromkeys(self._topics, 0))
        self._clock_pub = None
        if self._config.clock:
            self._clock_pub = self.create_publisher(
                Clock, self._config.clock_topic, rclpy_qos(clock_qos(available, self._config)))

    @property
    def bag(self) -> Path:
        """Return the MCAP file played."""
        return self._path

    @property
    def topics(self) -> Sequence[str]:
        """Return the republished topics."""
        return self._topics

    @property
    def summary(self) -> PlaybackSummary:
        """Return what the current (or last) playback published so far."""
        return self._summary

    def stop(self) -> None:
        """End playback at the next message (thread-safe)."""
        self._stop.set()

    def _running(self) -> bool:
        return not self._stop.is_set() and self.context.ok()

    def _wait_for_subscribers(self) -> None:
        timeout = self._config.wait_for_subscribers_s
        if not timeout:
            return
        publishers = [publisher for name, publisher in self._publishers_by_topic.items()
                      if self._counts[name]]
        if self._clock_pub is not None:
            publishers.append(self._clock_pub)
        deadline = time.monotonic() + timeout
        while self._running():
            missing = [p.topic_name for p in publishers if p.get_subscription_count() == 0]
            if not missing:
                return
            if time.monotonic() >= deadline:
                self.get_logger().warning(f'no subscriber within {timeout:g} s on {missing}; '
                                          'playing anyway')
                return
            self._stop.wait(0.05)

    def play(self) -> PlaybackSummary:
        """Publish the bag (again and again with ``loop``) until its end or :meth:`stop`."""
        config = self._config
        summary = PlaybackSummary(self._path, dict.fromkeys(self._topics, 0))
        self._summary = summary
        self._wait_for_subscribers()
        if config.delay_s and self._stop.wait(config.delay_s):
            summary.interrupted = True
            return summary
        total = sum(self._counts.values())
        self.get_logger().info(
            f'playing {self._path.name}: {total} messages on {len(self._topics)} topics'
            + (f', {config.clock_topic} from the recorded times' if self._clock_pub else '')
            + (' as fast as possible' if config.as_fast_as_possible
               else f' at rate {config.rate:g}') + (', looping' if config.loop else ''))
        started = time.monotonic()
        try:
            while self._running():
                if not self._play_once(summary, total):
                    summary.interrupted = True
                    break
                summary.loops += 1
                if not config.loop:
                    break
        finally:
            summary.wall_s = time.monotonic() - started
        self._wait_for_acks()
        return summary

    def _play_once(self, summary: PlaybackSummary, total: int) -> bool:
        """Publish the bag once; return False when stopped before its end."""
        pacer = Pacer(self._config.rate, stop=self._stop)
        # The clock alone (no topic selected) ticks at the log times of every message.
        messages = self._reader.raw_messages(self._topics or None)
        bar = tqdm(total=total, unit='msg', desc=f'play {self._path.name}',
                   disable=not self._progress, leave=False, file=sys.stderr)
        try:
            for index, item in enumerate(playback_items(messages,
                                                        clock=self._clock_pub is not None)):
                if index == 0:
                    pacer.start(item.time_ns)
                if not pacer.wait_until(item.time_ns) or not self._running():
                    return False
                if item.is_clock:
                    self._clock_pub.publish(Clock(clock=stamp(item.time_ns)))
                    summary.clock_ticks += 1
                    continue
                publisher = self._publishers_by_topic.get(item.topic)
                if publisher is not None:
                    publisher.publish(item.data)
                    summary.topic_counts[item.topic] += 1
                    bar.update(1)
        finally:
            bar.close()
        return True

    def _wait_for_acks(self) -> None:
        """Give reliable subscribers a moment to acknowledge the last messages."""
        if not self.context.ok():
            return
        publishers = list(self._publishers_by_topic.values())
        if self._clock_pub is not None:
            publishers.append(self._clock_pub)
        deadline = time.monotonic() + ACK_TIMEOUT_S
        for publisher in publishers:
            if publisher.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            left = deadline - time.monotonic()
            if left <= 0 or not publisher.wait_for_all_acked(Duration(nanoseconds=int(
                    left * 1e9))):
                self.get_logger().warning(f'not every subscriber of {publisher.topic_name} '
                                          f'acknowledged within {ACK_TIMEOUT_S:g} s')
                return

    def destroy_node(self) -> None:
        """Stop playback, close the bag, destroy the node."""
        self._stop.set()
        self._reader.close()
        super().destroy_node()


def check_playable(bag: Union[str, Path], config: PlaybackConfig) -> Path:
    """Return the MCAP file of ``bag`` once it, its topics and their types are playable.

    Raises:
        FileNotFoundError, BagError, PlayerError: as :class:`BagPlayerNode` would.

    """
    path = resolve_bag_path(bag)
    with EpisodeReader(path, require_episode=False) as reader:
        available = reader.topics()
    for name in select_topics(available, config):
        message_class(available[name].msg_type)
    return path


def play_bag(bag: Union[str, Path], config: PlaybackConfig = None, progress: bool = True,
             ros_args: Optional[Sequence[str]] = None) -> PlaybackSummary:
    """Play ``bag`` in a fresh rclpy context until its end, SIGINT or SIGTERM.

    Args:
        bag: an MCAP file, or a rosbag2 folder holding one.
        config: playback settings.
        progress: show a tqdm progress bar on stderr.
        ros_args: ROS arguments (e.g. ``['-r', '/joint_states:=/robot/joint_states']``).

    Raises:
        FileNotFoundError, BagError, PlayerError: the bag or a topic cannot be played.

    """
    check_playable(bag, config or PlaybackConfig())  # fail before joining a ROS graph
    rclpy.init(args=['ctrl-world-bag-play', '--ros-args', *ros_args] if ros_args else None)
    node = None
    try:
        node = BagPlayerNode(bag, config, progress=progress)
        try:
            return node.play()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except RuntimeError:
            # rclpy raises RCLError (a RuntimeError) when a signal shut the context down
            # while a message was being published.
            if node.context.ok():
                raise
        node.summary.interrupted = True
        return node.summary
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
