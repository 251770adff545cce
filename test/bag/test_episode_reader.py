"""EpisodeReader: topics, messages, numpy extraction, errors; rosbags and mcap read the files."""

from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2.storage_mcap import McapReader as RosbagsMcapReader
from rosbags.typesys import get_typestore, Stores

from ctrl_world_ros.bag import (
    BagError, EpisodeReader, EpisodeWriter, IncompleteEpisodeError, NotAnEpisodeError,
    TopicError)
from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.bag_directory import write_bag_directory
from ctrl_world_ros.bag.qos import qos_preset


def test_topics_report_types_counts_qos_and_hashes(episode):
    with EpisodeReader(episode.path) as reader:
        topics = reader.topics()
        assert reader.message_count == sum(episode.counts.values())
        assert (reader.start_time_ns, reader.end_time_ns) == (episode.times_ns[0],
                                                              episode.times_ns[-1])
        assert reader.chunk_count == 2
    assert {name: info.message_count for name, info in topics.items() if info.message_count} == (
        episode.counts)
    assert topics[T.EXTERIOR_2_CAMERA_INFO].message_count == 0
    assert topics[T.JOINT_STATES].msg_type == 'sensor_msgs/msg/JointState'
    assert topics[T.WRIST_IMAGE].offered_qos_profiles == (qos_preset('sensor_data'),)
    assert topics[T.INSTRUCTION].offered_qos_profiles == (qos_preset('transient_local'),)
    assert topics[T.CLOCK].type_hash.startswith('RIHS01_')


def test_messages_are_in_log_time_order_and_filtered(episode, kit):
    with EpisodeReader(episode.path) as reader:
        everything = list(reader.messages())
        clock = list(reader.messages(T.CLOCK))
        window = list(reader.messages([T.CLOCK, T.ACTION], start_ns=episode.times_ns[5],
                                      end_ns=episode.times_ns[8]))
        with pytest.raises(TopicError, match="no topic '/nope'"):
            list(reader.messages(['/nope']))
    times = [m.log_time_ns for m in everything]
    assert times == sorted(times) and len(everything) == sum(episode.counts.values())
    assert [m.log_time_ns for m in clock] == list(episode.times_ns)
    assert [(m.message.clock.sec, m.message.clock.nanosec) for m in clock] == [
        (t // 10**9, t % 10**9) for t in episode.times_ns]
    assert [(m.topic, m.log_time_ns) for m in window] == [
        (topic, episode.times_ns[k]) for k in (5, 6, 7) for topic in (T.CLOCK, T.ACTION)]
    assert [list(m.message.data) for m in window if m.topic == T.ACTION][0] == pytest.approx(
        [0.5] * 8)
    assert [m.message.data for m in everything if m.topic == T.INSTRUCTION] == [
        'put the marker in the cup']


def test_images_come_back_exactly_as_rgb_arrays(episode, kit):
    with EpisodeReader(episode.path) as reader:
        for view, topic in enumerate(T.IMAGE_TOPICS):
            images = reader.images(topic)
            assert images.frames.shape == (episode.steps, 24, 40, 3)
            assert images.frames.dtype == np.uint8
            expected = np.stack([kit.frame(step, view) for step in range(episode.steps)])
            assert np.array_equal(images.frames, expected)
            assert list(images.log_times_ns) == list(episode.times_ns)
            assert list(images.stamps_ns) == list(episode.times_ns)
            assert images.encodings == ('rgb8',) * episode.steps
        with pytest.raises(TopicError, match='carries sensor_msgs/msg/JointState'):
            reader.images(T.JOINT_STATES)


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'rgba8', 'bgra8'])
@pytest.mark.parametrize('row_padding', [0, 5])
def test_every_supported_encoding_reads_back_as_the_same_rgb(tmp_path, kit, encoding,
                                                             row_padding):
    path = tmp_path / f'{encoding}.mcap'
    frames = [kit.frame(step, 1, height=6, width=9) for step in range(3)]
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_topic(T.WRIST_IMAGE, T.IMAGE_TYPE, 'sensor_data')
        for step, rgb in enumerate(frames):
            writer.write(T.WRIST_IMAGE, kit.image_dict(step, rgb, encoding,
                                                       row_padding=row_padding), step)
    with EpisodeReader(path) as reader:
        images = reader.images(T.WRIST_IMAGE)
    assert images.encodings == (encoding,) * 3
    assert np.array_equal(images.frames, np.stack(frames))


def test_unsupported_or_inconsistent_images_raise(tmp_path, kit):
    path = tmp_path / 'odd.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_topic('/mono', T.IMAGE_TYPE)
        writer.register_topic('/sizes', T.IMAGE_TYPE)
        mono = kit.image_dict(0, kit.frame(0, 0, 4, 4))
        mono.update(encoding='mono8', step=4, data=bytes(16))
        writer.write('/mono', mono, 0)
        writer.write('/sizes', kit.image_dict(0, kit.frame(0, 0, 4, 4)), 0)
        writer.write('/sizes', kit.image_dict(1, kit.frame(0, 0, 4, 6)), 1)
    with EpisodeReader(path) as reader:
        with pytest.raises(BagError, match="encoding 'mono8' is not supported"):
            reader.images('/mono')
        with pytest.raises(BagError, match=r'image 1 is \(4, 6\)'):
            reader.images('/sizes')


def test_joint_states_as_arrays(episode, kit):
    with EpisodeReader(episode.path) as reader:
        arm = reader.joint_states()
        picked = reader.joint_states(joints=['fr3_finger_joint', 'fr3_joint2'])
        with pytest.raises(BagError, match="lacks joints \\['elbow'\\]"):
            reader.joint_states(joints=['elbow'])
    assert arm.names == kit.ARM_JOINTS
    assert arm.positions.shape == arm.velocities.shape == (episode.steps, 7)
    expected_positions = np.stack([kit.joint_positions(s) for s in range(episode.steps)])
    expected_velocities = np.stack([kit.joint_velocities(s) for s in range(episode.steps)])
    assert np.array_equal(arm.positions, expected_positions[:, :7])
    assert np.array_equal(arm.velocities, expected_velocities[:, :7])
    assert list(arm.stamps_ns) == list(arm.log_times_ns) == list(episode.times_ns)
    assert picked.names == ('fr3_finger_joint', 'fr3_joint2')
    assert np.array_equal(picked.positions, expected_positions[:, [7, 1]])


def test_joint_states_without_velocities_give_nan(tmp_path):
    path = tmp_path / 'no_velocity.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_topic(T.JOINT_STATES, T.JOINT_STATE_TYPE)
        writer.write(T.JOINT_STATES, {'name': [f'j{i}' for i in range(7)],
                                      'position': [1.0] * 7}, 3)
    with EpisodeReader(path) as reader:
        states = reader.joint_states()
    assert np.array_equal(states.positions, np.ones((1, 7)))
    assert np.isnan(states.velocities).all() and states.velocities.shape == (1, 7)


def test_clear_errors_for_files_that_are_not_episodes(tmp_path, episode):
    with pytest.raises(FileNotFoundError, match='no episode file'):
        EpisodeReader(tmp_path / 'missing.mcap')
    text = tmp_path / 'notes.mcap'
    text.write_text('hello, not an mcap file')
    with pytest.raises(NotAnEpisodeError, match='not an MCAP file'):
        EpisodeReader(text)
    other = tmp_path / 'other_profile.mcap'
    with open(other, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros1', library='test')
        writer.finish()
    with pytest.raises(NotAnEpisodeError, match="profile 'ros1'"):
        EpisodeReader(other)
    plain = tmp_path / 'plain_ros2.mcap'
    with open(plain, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='test')
        writer.finish()
    with pytest.raises(NotAnEpisodeError, match='ctrl_world_episode'):
        EpisodeReader(plain)
    with EpisodeReader(plain, require_episode=False) as reader:
        assert reader.metadata is None and reader.topics() == {}
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(episode.path.read_bytes()[:-100])
    with pytest.raises(IncompleteEpisodeError, match='recover_episode'):
        EpisodeReader(cut)


def test_the_mcap_library_reads_and_decodes_the_file(episode):
    with open(episode.path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages(topics=[T.JOINT_STATES, T.INSTRUCTION]))
        stats = reader.get_summary().statistics
    assert stats.message_count == sum(episode.counts.values())
    assert len(decoded) == episode.steps + 1
    assert decoded[0].decoded_message.data == 'put the marker in the cup'
    assert list(decoded[-1].decoded_message.name)[:7] == [f'fr3_joint{i}' for i in range(1, 8)]


def test_rosbags_reads_the_single_file_with_its_jazzy_typestore(episode, kit):
    store = get_typestore(Stores.ROS2_JAZZY)
    storage = RosbagsMcapReader(episode.path)
    storage.open()
    try:
        assert storage.metadata.message_count == sum(episode.counts.values())
        by_topic = {c.topic: c for c in storage.connections}
        assert by_topic[T.WRIST_IMAGE].msgtype == 'sensor_msgs/msg/Image'
        images = [store.deserialize_cdr(data, c.msgtype)
                  for c, _, data in storage.messages([by_topic[T.WRIST_IMAGE]])]
        states = [store.deserialize_cdr(data, c.msgtype)
                  for c, _, data in storage.messages([by_topic[T.JOINT_STATES]])]
    finally:
        storage.close()
    assert len(images) == len(states) == episode.steps
    last = images[-1]
    assert (last.height, last.width, last.encoding, last.step) == (24, 40, 'rgb8', 120)
    assert np.array_equal(last.data.reshape(24, 40, 3), kit.frame(episode.steps - 1, 2))
    assert list(states[3].name) == list(kit.JOINT_NAMES)
    assert np.array_equal(states[3].position, kit.joint_positions(3))
    assert np.array_equal(states[3].velocity, kit.joint_velocities(3))


def test_rosbags_anyreader_opens_a_bag_directory_of_the_episode(episode, tmp_path, kit):
    bag = write_bag_directory(episode.path, tmp_path / 'bag')
    assert sorted(p.name for p in bag.iterdir()) == ['episode.mcap', 'metadata.yaml']
    with AnyReader([bag]) as reader:  # checks each type hash against the stored schema
        assert reader.message_count == sum(episode.counts.values())
        connections = [c for c in reader.connections if c.topic == T.JOINT_STATES]
        assert connections[0].digest.startswith('RIHS01_')
        states = [reader.deserialize(raw, c.msgtype)
                  for c, _, raw in reader.messages(connections=connections)]
    assert len(states) == episode.steps
    assert np.array_equal(states[-1].position, kit.joint_positions(episode.steps - 1))
