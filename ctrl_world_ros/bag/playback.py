"""Plain-Python parts of bag playback: settings, topic selection, offered QoS, pacing.

``ctrl-world bag play`` (the rclpy side is ``ctrl_world_ros.ros.bag_player``) republishes
the stored CDR bytes of an episode's topics in log-time order, so every message keeps
its recorded header stamp, and publishes ``/clock`` from the recorded log times: one
``rosgraph_msgs/Clock`` before the first message of every distinct log time. Message i
goes out ``(t_i - t_0) / rate`` wall-clock seconds after playback started (rate 0: as
fast as possible). Nothing here imports rclpy.
"""

from dataclasses import dataclass
import math
from pathlib import Path
import threading
import time
from typing import Callable, Iterable, Iterator, Mapping, NamedTuple, Sequence, Tuple, Union

from ctrl_world_ros.bag.episode_reader import RawMessage, TopicInfo
from ctrl_world_ros.bag.errors import TopicError
from ctrl_world_ros.bag.qos import INFINITE_NS, qos_preset, QosProfile
from ctrl_world_ros.bag.topics import CLOCK, CLOCK_TYPE
from ctrl_world_ros.robot.actions import NS_PER_S

DEFAULT_MIN_QUEUE_DEPTH = 100
"""Publisher queue depth at least this deep: a player publishes whole chunks in bursts."""


@dataclass(frozen=True)
class PlaybackConfig:
    """How a bag is played.

    Attributes:
        rate: playback speed, recorded seconds per wall second (2 = twice as fast);
            0 = as fast as possible.
        topics: the topics to republish (absolute names); empty = every topic.
        loop: start again from the beginning after the last message (until stopped).
        clock: publish ``clock_topic`` from the recorded log times (then a recorded
            ``rosgraph_msgs/Clock`` topic of that name is not republished).
        clock_topic: name of the published clock topic.
        min_queue_depth: every publisher keeps at least this many messages (keep last).
        delay_s: wall-clock seconds to wait before the first message.
        wait_for_subscribers_s: wait up to this long (wall clock) before starting until
            every selected topic that has messages (and the clock) has a subscriber
            (0 = do not wait).

    """

    rate: float = 1.0
    topics: Tuple[str, ...] = ()
    loop: bool = False
    clock: bool = True
    clock_topic: str = CLOCK
    min_queue_depth: int = DEFAULT_MIN_QUEUE_DEPTH
    delay_s: float = 0.0
    wait_for_subscribers_s: float = 0.0

    def __post_init__(self):
        if isinstance(self.rate, bool) or not isinstance(self.rate, (int, float)) \
                or not math.isfinite(self.rate) or self.rate < 0:
            raise ValueError(f'rate must be a finite number >= 0 (0 = as fast as possible), '
                             f'got {self.rate!r}')
        object.__setattr__(self, 'rate', float(self.rate))
        topics = (self.topics,) if isinstance(self.topics, str) else tuple(self.topics)
        for name in (*topics, self.clock_topic):
            if not isinstance(name, str) or not name.startswith('/') or name.endswith('/') \
                    or '//' in name or any(c.isspace() for c in name):
                raise ValueError(f'topic names must be absolute, like /joint_states, got '
                                 f'{name!r}')
        repeated = sorted({name for name in topics if topics.count(name) > 1})
        if repeated:
            raise ValueError(f'topics named more than once: {repeated}')
        object.__setattr__(self, 'topics', topics)
        if isinstance(self.min_queue_depth, bool) or not isinstance(self.min_queue_depth, int) \
                or self.min_queue_depth < 1:
            raise ValueError(f'min_queue_depth must be an int >= 1, got {self.min_queue_depth!r}')
        for name in ('delay_s', 'wait_for_subscribers_s'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value < 0:
                raise ValueError(f'{name} must be a number of seconds >= 0, got {value!r}')

    @property
    def as_fast_as_possible(self) -> bool:
        """Return True when messages are not paced (rate 0)."""
        return self.rate == 0.0


def resolve_bag_path(path: Union[str, Path]) -> Path:
    """Return the MCAP file of ``path``: the file itself, or the one ``.mcap`` of a folder.

    Raises:
        FileNotFoundError: nothing at ``path``, or a folder without exactly one ``.mcap``.

    """
    path = Path(path).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        files = sorted(path.glob('*.mcap'))
        if len(files) == 1:
            return files[0]
        raise FileNotFoundError(f'bag folder {path} holds {len(files)} .mcap files, expected '
                                f'one: {[f.name for f in files]}')
    raise FileNotFoundError(f'no bag at {path} (expected an .mcap file or a rosbag2 folder)')


def is_recorded_clock(info: TopicInfo, config: PlaybackConfig) -> bool:
    """Return True when ``info`` is the recorded clock topic that the player replaces."""
    return config.clock and info.name == config.clock_topic and info.msg_type == CLOCK_TYPE


def select_topics(available: Mapping[str, TopicInfo], config: PlaybackConfig) -> Tuple[str, ...]:
    """Return the topics to republish, in the bag's order.

    With ``config.clock`` the recorded clock topic is left out (the player publishes the
    clock itself, from the same recorded times).

    Raises:
        TopicError: a requested topic is not in the bag (the message lists the bag's).
        ValueError: nothing would be played.

    """
    unknown = [name for name in config.topics if name not in available]
    if unknown:
        raise TopicError(f'the bag has no topic {", ".join(map(repr, unknown))}; it has '
                         f'{sorted(available)}')
    wanted = set(config.topics) if config.topics else set(available)
    selected = tuple(name for name, info in available.items()
                     if name in wanted and not is_recorded_clock(info, config))
    if not selected and not config.clock:
        raise ValueError('nothing to play: no topic selected and the clock is off')
    return selected


def playback_qos(profiles: Sequence[QosProfile],
                 min_depth: int = DEFAULT_MIN_QUEUE_DEPTH) -> QosProfile:
    """Return the QoS a player offers for a topic recorded with ``profiles``.

    As rosbag2's player adapts to the recorded offers: reliable only when every recorded
    publisher was reliable (best effort otherwise, which every subscriber accepts),
    transient local only when every one was (volatile otherwise); the deadline, lifespan
    and liveliness of the first offer when all agree. History is keep last, at least
    ``min_depth`` deep (the recorded depth when larger). No recorded offer: reliable,
    volatile.
    """
    if not profiles:
        return QosProfile(depth=max(min_depth, QosProfile().depth))
    reliable = all(p.reliability == 'reliable' for p in profiles)
    latched = all(p.durability == 'transient_local' for p in profiles)
    first = profiles[0]
    same = all((p.deadline_ns, p.lifespan_ns, p.liveliness, p.liveliness_lease_duration_ns)
               == (first.deadline_ns, first.lifespan_ns, first.liveliness,
                   first.liveliness_lease_duration_ns) for p in profiles)
    depth = max([min_depth] + [p.depth for p in profiles if p.history == 'keep_last'])
    return QosProfile(
        history='keep_last', depth=depth,
        reliability='reliable' if reliable else 'best_effort',
        durability='transient_local' if latched else 'volatile',
        deadline_ns=_finite(first.deadline_ns) if same else 0,
        lifespan_ns=_finite(first.lifespan_ns) if same else 0,
        liveliness=first.liveliness if same else 'system_default',
        liveliness_lease_duration_ns=(_finite(first.liveliness_lease_duration_ns)
                                      if same else 0))


def clock_qos(available: Mapping[str, TopicInfo], config: PlaybackConfig) -> QosProfile:
    """Return the QoS of the published clock: the recorded clock's, else best effort, depth 1.

    Best effort keep-last-1 is the QoS of rclpy's and rclcpp's /clock subscriptions.
    """
    info = available.get(config.clock_topic)
    if info is not None and info.msg_type == CLOCK_TYPE and info.offered_qos_profiles:
        return playback_qos(info.offered_qos_profiles, min_depth=1)
    return qos_preset('clock')


def _finite(nanoseconds: int) -> int:
    return 0 if nanoseconds >= INFINITE_NS else nanoseconds


class PlaybackItem(NamedTuple):
    """One thing to publish: a clock tick or a stored message.

    Attributes:
        time_ns: the recorded log time (the clock value of a tick).
        topic: the message's topic ('' for a clock tick).
        data: the stored CDR bytes (b'' for a clock tick).

    """

    time_ns: int
    topic: str
    data: bytes

    @property
    def is_clock(self) -> bool:
        """Return True for a clock tick."""
        return not self.topic


def playback_items(messages: Iterable[RawMessage], clock: bool = True
                   ) -> Iterator[PlaybackItem]:
    """Yield the messages in order, a clock tick before each new log time (with ``clock``).

    ``messages`` must come in log-time order (``EpisodeReader.raw_messages`` yields them
    so); the clock never goes back.
    """
    last = None
    for message in messages:
        if clock and (last is None or message.log_time_ns > last):
            yield PlaybackItem(message.log_time_ns, '', b'')
            last = message.log_time_ns
        yield PlaybackItem(message.log_time_ns, message.topic, message.data)


def wall_offset_s(time_ns: int, start_ns: int, rate: float) -> float:
    """Return the wall-clock seconds after the start at which ``time_ns`` is played."""
    if rate == 0.0:
        return 0.0
    return (int(time_ns) - int(start_ns)) / NS_PER_S / rate


class Pacer:
    """Waits until each recorded time is due in wall-clock time.

    ``start(first_ns)`` sets the origin; ``wait_until(t_ns)`` sleeps until
    ``(t_ns - first_ns) / rate`` seconds after it. With ``stop`` set, waiting ends early.
    """

    def __init__(self, rate: float, clock: Callable[[], float] = time.monotonic,
                 stop: threading.Event = None):
        """Pace at ``rate`` (0 = never wait), measuring time with ``clock`` (seconds)."""
        if rate < 0:
            raise ValueError(f'rate must be >= 0, got {rate!r}')
        self._rate = float(rate)
        self._clock = clock
        self._stop = stop or threading.Event()
        self._origin_wall = None
        self._origin_ns = 0

    @property
    def stop_event(self) -> threading.Event:
        """Return the event that ends waiting."""
        return self._stop

    def start(self, first_ns: int) -> None:
        """Play ``first_ns`` now."""
        self._origin_wall = self._clock()
        self._origin_ns = int(first_ns)

    def due_in_s(self, time_ns: int) -> float:
        """Return the wall seconds until ``time_ns`` is due (<= 0: now or late)."""
        if self._origin_wall is None:
            raise RuntimeError('call start() first')
        target = self._origin_wall + wall_offset_s(time_ns, self._origin_ns, self._rate)
        return target - self._clock()

    def wait_until(self, time_ns: int) -> bool:
        """Sleep until ``time_ns`` is due; return False if stopped first."""
        if self._stop.is_set():
            return False
        if self._rate == 0.0:
            return True
        delay = self.due_in_s(time_ns)
        if delay > 0:
            return not self._stop.wait(delay)
        return True
