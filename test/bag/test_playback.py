"""Bag playback without a ROS graph: settings, topic selection, offered QoS, pacing."""

import threading

import pytest

from ctrl_world_ros.bag import EpisodeReader, EpisodeWriter, TopicError
from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.episode_reader import RawMessage
from ctrl_world_ros.bag.playback import (
    clock_qos, Pacer, playback_items, playback_qos, PlaybackConfig, resolve_bag_path,
    select_topics, wall_offset_s)
from ctrl_world_ros.bag.qos import INFINITE_NS, qos_preset, QosProfile


@pytest.mark.parametrize('changes, quoted', [
    ({'rate': -1.0}, '-1.0'),
    ({'rate': float('inf')}, 'inf'),
    ({'rate': True}, 'True'),
    ({'topics': ('joint_states',)}, "'joint_states'"),
    ({'topics': ('/a', '/a')}, "['/a']"),
    ({'clock_topic': '/clock/'}, "'/clock/'"),
    ({'min_queue_depth': 0}, '0'),
    ({'delay_s': -0.5}, '-0.5'),
    ({'wait_for_subscribers_s': float('nan')}, 'nan'),
])
def test_bad_settings_are_refused_quoting_the_value(changes, quoted):
    with pytest.raises(ValueError) as error:
        PlaybackConfig(**changes)
    assert quoted in str(error.value)


def test_settings_coerce_and_report_the_mode():
    config = PlaybackConfig(rate=2, topics='/joint_states')
    assert config.rate == 2.0 and isinstance(config.rate, float)
    assert config.topics == ('/joint_states',)
    assert not config.as_fast_as_possible and PlaybackConfig(rate=0).as_fast_as_possible


def test_topic_selection_keeps_the_bag_order_and_replaces_the_recorded_clock(episode):
    with EpisodeReader(episode.path) as reader:
        available = reader.topics()
    every = select_topics(available, PlaybackConfig())
    assert T.CLOCK not in every and T.JOINT_STATES in every
    assert list(every) == [name for name in available if name != T.CLOCK]
    assert T.CLOCK in select_topics(available, PlaybackConfig(clock=False))
    chosen = select_topics(available, PlaybackConfig(topics=(T.WRIST_IMAGE, T.JOINT_STATES)))
    assert chosen == (T.WRIST_IMAGE, T.JOINT_STATES)  # the bag's order, not the request's
    assert select_topics(available, PlaybackConfig(topics=(T.CLOCK,))) == ()  # clock alone
    with pytest.raises(TopicError, match=r"no topic '/nope'; it has \[.*'/joint_states'"):
        select_topics(available, PlaybackConfig(topics=('/nope', T.JOINT_STATES)))
    assert select_topics(available, PlaybackConfig(topics=(T.CLOCK,), clock=False)) == (
        T.CLOCK,)  # the recorded clock, republished as it is
    with pytest.raises(ValueError, match='nothing to play'):
        select_topics({}, PlaybackConfig(clock=False))


def test_offered_qos_follows_the_recorded_offers():
    reliable = QosProfile(depth=30)
    sensor = qos_preset('sensor_data')
    latched = qos_preset('transient_local')
    assert playback_qos([reliable]) == QosProfile(depth=100)  # at least the minimum depth
    assert playback_qos([QosProfile(depth=500)]).depth == 500
    assert playback_qos([sensor]).reliability == 'best_effort'
    mixed = playback_qos([reliable, sensor], min_depth=1)
    assert (mixed.reliability, mixed.depth) == ('best_effort', 30)  # every reader accepts it
    assert playback_qos([latched], min_depth=1) == QosProfile(depth=1,
                                                              durability='transient_local')
    assert playback_qos([latched, reliable]).durability == 'volatile'
    assert playback_qos([]) == QosProfile(depth=100)
    deadline = QosProfile(deadline_ns=5_000_000, lifespan_ns=INFINITE_NS)
    kept = playback_qos([deadline])
    assert (kept.deadline_ns, kept.lifespan_ns) == (5_000_000, 0)  # infinite = unspecified
    assert playback_qos([deadline, reliable]).deadline_ns == 0  # offers disagree


def test_clock_qos_is_the_recorded_one_or_best_effort(tmp_path):
    with EpisodeWriter(tmp_path / 'e.mcap', {'model_name': 'tiny'}) as writer:
        writer.register_topic(T.CLOCK, T.CLOCK_TYPE, QosProfile(depth=30))
        writer.write(T.CLOCK, {'clock': {'sec': 1, 'nanosec': 0}}, 1_000_000_000)
    with EpisodeReader(tmp_path / 'e.mcap') as reader:
        available = reader.topics()
    assert clock_qos(available, PlaybackConfig()) == QosProfile(depth=30)  # as recorded
    assert clock_qos({}, PlaybackConfig()) == qos_preset('clock')  # rclpy's /clock QoS


def _raw(topic, time_ns):
    return RawMessage(topic, time_ns, time_ns, 0, b'\x00\x01\x00\x00')


def test_playback_items_tick_the_clock_once_per_new_time():
    messages = [_raw('/a', 10), _raw('/b', 10), _raw('/a', 20), _raw('/b', 30)]
    items = list(playback_items(messages))
    assert [(item.time_ns, item.topic) for item in items] == [
        (10, ''), (10, '/a'), (10, '/b'), (20, ''), (20, '/a'), (30, ''), (30, '/b')]
    assert items[0].is_clock and not items[1].is_clock
    assert [item.topic for item in playback_items(messages, clock=False)] == [
        '/a', '/b', '/a', '/b']


class FakeClock:
    """A wall clock that moves only when someone waits on it."""

    def __init__(self):
        self.now = 100.0
        self.waits = []

    def __call__(self):
        return self.now


class FakeStop(threading.Event):
    """A stop event whose waits advance the fake clock instead of sleeping."""

    def __init__(self, clock):
        super().__init__()
        self.clock = clock

    def wait(self, timeout=None):
        self.clock.waits.append(round(timeout, 9))
        self.clock.now += timeout
        return self.is_set()


def test_the_pacer_waits_recorded_time_over_rate():
    clock = FakeClock()
    pacer = Pacer(2.0, clock=clock, stop=FakeStop(clock))
    pacer.start(1_000_000_000)
    assert pacer.wait_until(1_000_000_000) and clock.waits == []  # the first is due now
    assert pacer.wait_until(2_000_000_000) and clock.waits == [0.5]
    clock.now += 1.0  # publishing was slow: the next one is late, no wait
    assert pacer.wait_until(2_500_000_000) and clock.waits == [0.5]
    assert pacer.due_in_s(3_000_000_000) == pytest.approx(-0.5)  # 0.5 s late
    pacer.stop_event.set()
    assert not pacer.wait_until(5_000_000_000)
    fast = Pacer(0.0, clock=clock, stop=FakeStop(clock))
    fast.start(0)
    assert fast.wait_until(10 ** 12) and clock.waits == [0.5]
    assert wall_offset_s(3_000_000_000, 1_000_000_000, 4.0) == 0.5
    assert wall_offset_s(3_000_000_000, 1_000_000_000, 0.0) == 0.0
    with pytest.raises(RuntimeError, match='start'):
        Pacer(1.0).due_in_s(0)


def test_bag_paths_resolve_files_and_single_file_folders(tmp_path, kit):
    (tmp_path / 'bag').mkdir()
    written = kit.write_episode(tmp_path / 'bag' / 'episode.mcap', steps=2)
    assert resolve_bag_path(written.path) == written.path
    assert resolve_bag_path(tmp_path / 'bag') == written.path
    with pytest.raises(FileNotFoundError, match='no bag at'):
        resolve_bag_path(tmp_path / 'missing.mcap')
    kit.write_episode(tmp_path / 'bag' / 'second.mcap', steps=2)
    with pytest.raises(FileNotFoundError, match='holds 2 .mcap files'):
        resolve_bag_path(tmp_path / 'bag')
