"""EpisodeWriter: rosbag2-compatible MCAP files, chunk flushing, relabelling, signals."""

import json
from pathlib import Path
import signal
import subprocess
import sys
import threading

from mcap.reader import make_reader
import numpy as np
import pytest
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import McapReader as RosbagsMcapReader
from rosbags.typesys import get_typestore, Stores
import yaml

from ctrl_world_ros.bag import (
    EpisodeClosedError, EpisodeReader, EpisodeWriter, IncompleteEpisodeError, is_complete,
    set_episode_outcome, TopicError)
from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.msg_definitions import get_message_definition
from ctrl_world_ros.bag.qos import (
    offered_qos_profiles_yaml, parse_offered_qos_profiles, qos_preset, QosProfile)
from ctrl_world_ros.bag.rewrite import IntactScan

HERE = Path(__file__).resolve().parent

SENSOR_DATA_YAML = """- history: keep_last
  depth: 5
  reliability: best_effort
  durability: volatile
  deadline:
    sec: 0
    nsec: 0
  lifespan:
    sec: 0
    nsec: 0
  liveliness: system_default
  liveliness_lease_duration:
    sec: 0
    nsec: 0
  avoid_ros_namespace_conventions: false"""


def _summary(path):
    with open(path, 'rb') as stream:
        reader = make_reader(stream)
        return reader.get_header(), reader.get_summary(), list(reader.iter_metadata())


def test_file_follows_the_ros2_profile_with_full_schemas_and_channel_metadata(episode):
    header, summary, _ = _summary(episode.path)
    assert header.profile == 'ros2'
    assert header.library.startswith('ctrl_world_ros ')
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert set(by_topic) == {spec.name for spec in T.default_topics()}
    for spec in T.default_topics():
        channel = by_topic[spec.name]
        schema = summary.schemas[channel.schema_id]
        definition = get_message_definition(spec.msg_type)
        assert channel.message_encoding == 'cdr'
        assert (schema.name, schema.encoding) == (spec.msg_type, 'ros2msg')
        assert schema.data == definition.data
        assert channel.metadata['topic_type_hash'] == definition.type_hash
        assert parse_offered_qos_profiles(channel.metadata['offered_qos_profiles']) == (
            qos_preset(spec.qos),)
    # one schema per type, shared by the topics of that type
    assert len(summary.schemas) == len({spec.msg_type for spec in T.default_topics()})
    assert by_topic[T.WRIST_IMAGE].metadata['offered_qos_profiles'] == SENSOR_DATA_YAML


def test_qos_yaml_is_what_rosbag2_and_rosbags_parse():
    profile = QosProfile(depth=1, durability='transient_local', deadline_ns=2**63 - 1,
                         lifespan_ns=1_500_000_000, liveliness='automatic')
    text = offered_qos_profiles_yaml([profile])
    node = yaml.safe_load(text)[0]
    assert list(node) == ['history', 'depth', 'reliability', 'durability', 'deadline',
                          'lifespan', 'liveliness', 'liveliness_lease_duration',
                          'avoid_ros_namespace_conventions']
    assert node['deadline'] == {'sec': 9223372036, 'nsec': 854775807}  # RMW_DURATION_INFINITE
    assert node['lifespan'] == {'sec': 1, 'nsec': 500_000_000}
    assert parse_offered_qos_profiles(text) == (profile,)
    parsed = parse_qos(text)[0]
    assert (parsed.depth, parsed.durability.name, parsed.liveliness.name) == (
        1, 'TRANSIENT_LOCAL', 'AUTOMATIC')
    with pytest.raises(ValueError, match='reliability'):
        QosProfile(reliability='sometimes')
    with pytest.raises(ValueError, match='unknown QoS preset'):
        qos_preset('fast')


def test_rosbag2_metadata_record_describes_the_bag(episode):
    _, summary, records = _summary(episode.path)
    bag = [r for r in records if r.name == 'rosbag2']
    assert len(bag) == 1 and list(bag[0].metadata) == ['serialized_metadata']
    meta = yaml.safe_load(bag[0].metadata['serialized_metadata'])
    total = sum(episode.counts.values())
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['ros_distro'] == 'jazzy'
    assert meta['message_count'] == total == summary.statistics.message_count
    assert meta['starting_time'] == {'nanoseconds_since_epoch': episode.times_ns[0]}
    assert meta['duration'] == {'nanoseconds': episode.times_ns[-1] - episode.times_ns[0]}
    assert meta['relative_file_paths'] == ['episode.mcap']
    assert meta['files'][0]['path'] == 'episode.mcap'
    assert meta['files'][0]['message_count'] == total
    assert (meta['compression_format'], meta['compression_mode']) == ('', '')
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    for name, topic in topics.items():
        assert topic['message_count'] == episode.counts.get(name, 0)
        assert topic['topic_metadata']['serialization_format'] == 'cdr'
        assert isinstance(topic['topic_metadata']['offered_qos_profiles'], list)
    image = topics[T.EXTERIOR_1_IMAGE]['topic_metadata']
    assert image['type'] == 'sensor_msgs/msg/Image'
    assert image['type_description_hash'] == get_message_definition(image['type']).type_hash
    assert meta['custom_data']['model_name'] == 'tiny'


def test_episode_metadata_round_trips_with_the_outcome(tmp_path, kit):
    written = kit.write_episode(tmp_path / 'labelled.mcap', steps=3, outcome='success')
    _, _, records = _summary(written.path)
    episode_records = [r for r in records if r.name == 'ctrl_world_episode']
    assert len(episode_records) == 2  # on open (crash safety) and complete on close
    assert episode_records[0].metadata['outcome'] == 'unlabelled'
    with EpisodeReader(written.path) as reader:
        metadata = reader.metadata
    assert (metadata.model_name, metadata.checkpoint_hash, metadata.seed) == (
        'tiny', 'sha256:abc', 7)
    assert metadata.instruction == 'put the marker in the cup'
    assert metadata.initial_observation == 'droid/val/episode_3'
    assert metadata.outcome == 'success'
    assert metadata.start_time.endswith('Z') and metadata.end_time >= metadata.start_time
    assert dict(metadata.extra) == {'operator': 'pytest'}


def test_raw_cdr_from_rclpy_reads_back_equal_through_rosbags_and_mcap_ros2(tmp_path):
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image, JointState

    image = Image(height=2, width=3, encoding='bgra8', is_bigendian=0, step=12,
                  data=bytes(range(24)))
    image.header.stamp.sec, image.header.stamp.nanosec = 12, 345
    image.header.frame_id = 'wrist_camera'
    joints = JointState(name=[f'fr3_joint{i}' for i in range(1, 8)],
                        position=[0.1 * i for i in range(7)], velocity=[-0.2] * 7)
    joints.header.stamp.sec = 12
    raw_image, raw_joints = serialize_message(image), serialize_message(joints)
    path = tmp_path / 'raw.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_topic(T.WRIST_IMAGE, T.IMAGE_TYPE, 'sensor_data')
        writer.register_topic(T.JOINT_STATES, T.JOINT_STATE_TYPE)
        writer.write(T.WRIST_IMAGE, raw_image, 12_000_000_345)
        writer.write(T.JOINT_STATES, raw_joints, 12_000_000_400, publish_time_ns=12_000_000_399)
    with EpisodeReader(path) as reader:
        raw = list(reader.raw_messages())
        decoded = {m.topic: m.message for m in reader.messages()}
    # Stored canonically: exactly what mcap_ros2's reference encoder writes for the same
    # message (zeroed padding, no slack). rclpy's JointState buffer carries 4 slack bytes
    # past the message (rmw sizes it by its estimate, which pads the empty effort).
    assert raw[0].data == _reference_encoding(T.IMAGE_TYPE, raw_image)
    assert raw[1].data == _reference_encoding(T.JOINT_STATE_TYPE, raw_joints)
    assert len(raw_image) == len(raw[0].data) and len(raw_joints) == len(raw[1].data) + 4
    assert [(m.log_time_ns, m.publish_time_ns) for m in raw] == [
        (12_000_000_345, 12_000_000_345), (12_000_000_400, 12_000_000_399)]
    got = decoded[T.WRIST_IMAGE]
    assert (got.height, got.width, got.encoding, got.step, bytes(got.data)) == (
        2, 3, 'bgra8', 12, bytes(range(24)))
    assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id) == (
        12, 345, 'wrist_camera')
    assert list(decoded[T.JOINT_STATES].position) == pytest.approx([0.1 * i for i in range(7)])
    store = get_typestore(Stores.ROS2_JAZZY)
    storage = RosbagsMcapReader(path)
    storage.open()
    try:
        out = {c.topic: store.deserialize_cdr(data, c.msgtype)
               for c, _, data in storage.messages(storage.connections)}
    finally:
        storage.close()
    assert out[T.WRIST_IMAGE].encoding == 'bgra8'
    assert out[T.WRIST_IMAGE].data.tobytes() == bytes(range(24))
    assert out[T.WRIST_IMAGE].header.frame_id == 'wrist_camera'
    assert list(out[T.JOINT_STATES].name) == list(joints.name)
    assert np.allclose(out[T.JOINT_STATES].velocity, -0.2)


def _reference_encoding(msg_type, data):
    """Decode CDR bytes and encode them again with mcap_ros2 (exact length, zero padding)."""
    from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

    text = get_message_definition(msg_type).text
    decoded = generate_dynamic(msg_type, text)[msg_type](data)
    return serialize_dynamic(msg_type, text)[msg_type](decoded)


def test_canonical_raw_cdr_round_trips_byte_for_byte(tmp_path, kit):
    from mcap_ros2._dynamic import serialize_dynamic

    image = kit.image_dict(9, kit.frame(2, 1, 5, 7), frame_id='odd_len')
    samples = {T.WRIST_IMAGE: (T.IMAGE_TYPE, image),
               T.JOINT_STATES: (T.JOINT_STATE_TYPE, kit.joint_state_dict(9, 4))}
    encoded = {}
    for topic, (msg_type, sample) in samples.items():
        encode = serialize_dynamic(msg_type, get_message_definition(msg_type).text)[msg_type]
        encoded[topic] = encode(_plain(sample))
    path = tmp_path / 'canonical.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_default_topics(list(samples))
        for topic, data in encoded.items():
            writer.write(topic, data, 9)
    with EpisodeReader(path) as reader:
        assert {m.topic: m.data for m in reader.raw_messages()} == encoded


def test_raw_cdr_is_cut_to_the_exact_message_and_checked_against_the_type(tmp_path):
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray, String
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    chunk = JointTrajectory(joint_names=['a', 'b'])
    for k in range(3):
        point = JointTrajectoryPoint(positions=[1.0 + k, 2.0], effort=[0.5, 0.5])
        point.time_from_start.sec, point.time_from_start.nanosec = k, 7
        chunk.points.append(point)
    messages = {T.ACTION_CHUNK: (chunk, JointTrajectory, T.JOINT_TRAJECTORY_TYPE),
                T.ACTION: (Float64MultiArray(), Float64MultiArray, T.FLOAT64_MULTI_ARRAY_TYPE)}
    path = tmp_path / 'cut.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_default_topics([T.ACTION_CHUNK, T.ACTION, T.INSTRUCTION])
        given = {topic: serialize_message(item[0]) for topic, item in messages.items()}
        for topic, data in given.items():
            writer.write(topic, data, 1)
        with pytest.raises(ValueError, match='not a message of the registered type'):
            writer.write(T.ACTION_CHUNK, serialize_message(String(data='x')), 2)
        with pytest.raises(ValueError, match='not a message of the registered type'):
            writer.write(T.ACTION, serialize_message(Float64MultiArray(data=[1.0]))[:-3], 2)
    store = get_typestore(Stores.ROS2_JAZZY)
    with EpisodeReader(path) as reader:
        stored = {m.topic: m.data for m in reader.raw_messages()}
    assert set(stored) == set(messages)
    for topic, (message, cls, msg_type) in messages.items():
        assert len(given[topic]) > len(stored[topic])
        assert stored[topic] == _reference_encoding(msg_type, given[topic])
        assert deserialize_message(stored[topic], cls) == message  # rclpy reads the cut bytes
    decoded = store.deserialize_cdr(stored[T.ACTION_CHUNK], 'trajectory_msgs/msg/JointTrajectory')
    assert [p.time_from_start.sec for p in decoded.points] == [0, 1, 2]
    with pytest.raises(Exception, match='size mismatch'):  # why the writer cuts the slack
        store.deserialize_cdr(serialize_message(chunk), 'trajectory_msgs/msg/JointTrajectory')


@pytest.mark.parametrize('spec', T.default_topics(), ids=lambda spec: spec.name)
def test_cdr_sizer_measures_what_the_encoder_writes(spec, kit):
    from mcap_ros2._dynamic import serialize_dynamic

    from ctrl_world_ros.bag.cdr import CdrLayoutError, CdrSizer

    definition = get_message_definition(spec.msg_type)
    encode = serialize_dynamic(spec.msg_type, definition.text)[spec.msg_type]
    samples = {
        T.IMAGE_TYPE: kit.image_dict(5, kit.frame(1, 1, 5, 7)),
        T.JOINT_STATE_TYPE: kit.joint_state_dict(5, 3),
        T.JOINT_TRAJECTORY_TYPE: {'joint_names': ['a'], 'points': [
            {'positions': [1.0], 'velocities': []}, {'accelerations': [2.0, 3.0]}]},
        T.STRING_TYPE: {'data': 'hello'},
        T.FLOAT64_MULTI_ARRAY_TYPE: {'layout': {'dim': [{'label': 'x', 'size': 2}]},
                                     'data': [1.0, 2.0]},
    }
    sample = samples.get(spec.msg_type, {})
    data = encode(_plain(sample))
    sizer = CdrSizer(spec.msg_type, definition.text)
    assert sizer.length(data) == len(data)
    assert sizer.length(data + bytes(11)) == len(data)
    with pytest.raises(CdrLayoutError):
        sizer.length(data[:-1])  # the last byte always belongs to the message
    with pytest.raises(CdrLayoutError, match='encapsulation'):
        sizer.length(b'\x00\x07' + data[2:])


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tobytes() if value.dtype == np.uint8 else value.tolist()
    return value


def test_dict_messages_decode_to_the_values_written(tmp_path, kit):
    path = tmp_path / 'dict.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_default_topics([T.ACTION_CHUNK, T.CARTESIAN_POSE])
        writer.write(T.ACTION_CHUNK, {
            'joint_names': list(kit.ARM_JOINTS),
            'points': [{'velocities': np.full(7, 0.5 * k), 'time_from_start': {
                'sec': 0, 'nanosec': k * kit.STEP_NS}} for k in range(3)]}, 5)
        writer.write(T.CARTESIAN_POSE, {'header': {'frame_id': 'fr3_link0'}, 'pose': {
            'position': {'x': 0.5, 'y': np.float32(-0.25), 'z': 0.75},
            'orientation': {'w': 1.0}}}, 6)
    with EpisodeReader(path) as reader:
        chunk, pose = [m.message for m in reader.messages()]
    assert list(chunk.joint_names) == list(kit.ARM_JOINTS)
    assert [list(p.velocities) for p in chunk.points] == [[0.5 * k] * 7 for k in range(3)]
    assert chunk.points[2].time_from_start.nanosec == 2 * kit.STEP_NS
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.orientation.w) == (
        0.5, -0.25, 1.0)
    assert pose.header.frame_id == 'fr3_link0'


def test_flush_chunk_puts_each_chunk_on_disk(tmp_path, kit):
    path = tmp_path / 'chunks.mcap'
    writer = EpisodeWriter(path, {'model_name': 'tiny'})
    writer.register_topic(T.JOINT_STATES, T.JOINT_STATE_TYPE)
    sizes = [path.stat().st_size]
    for chunk in range(3):
        for step in range(15):
            t_ns = (chunk * 15 + step) * kit.STEP_NS
            writer.write(T.JOINT_STATES, kit.joint_state_dict(t_ns, step), t_ns)
        assert path.stat().st_size == sizes[-1]  # the chunk is still being built in memory
        writer.flush_chunk()
        sizes.append(path.stat().st_size)
        on_disk = IntactScan(path).run()  # what another process would read now
        assert (on_disk.chunks, on_disk.messages, on_disk.complete) == (
            chunk + 1, (chunk + 1) * 15, False)
    writer.flush_chunk()  # nothing new: no empty chunk
    summary = writer.close()
    assert sizes == sorted(set(sizes)) and len(sizes) == 4
    assert summary.chunk_count == 3 and summary.message_count == 45
    with EpisodeReader(path) as reader:
        assert reader.chunk_count == 3
        indexes = _summary(path)[1].chunk_indexes
        assert [(i.message_start_time, i.message_end_time) for i in indexes] == [
            (c * 15 * kit.STEP_NS, (c * 15 + 14) * kit.STEP_NS) for c in range(3)]


def test_the_chunk_size_also_ends_chunks(tmp_path):
    path = tmp_path / 'small_chunks.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}, chunk_size=1000) as writer:
        writer.register_topic(T.INSTRUCTION, T.STRING_TYPE)
        for k in range(100):
            writer.write(T.INSTRUCTION, {'data': 'y' * 95}, k)
        summary = writer.close()
    with EpisodeReader(path) as reader:
        assert reader.chunk_count == summary.chunk_count > 5
        assert [m.log_time_ns for m in reader.raw_messages()] == list(range(100))
    with pytest.raises(ValueError, match='chunk_size'):
        EpisodeWriter(tmp_path / 'x.mcap', {'model_name': 'tiny'}, chunk_size=0)


@pytest.mark.parametrize('compression, stored', [('zstd', 'zstd'), ('lz4', 'lz4'),
                                                 ('none', ''), (None, '')])
def test_chunk_compression_options(tmp_path, kit, compression, stored):
    written = kit.write_episode(tmp_path / 'c.mcap', steps=4, compression=compression)
    indexes = _summary(written.path)[1].chunk_indexes
    assert {i.compression for i in indexes} == {stored}
    with EpisodeReader(written.path) as reader:
        assert reader.message_count == sum(written.counts.values())
        assert np.array_equal(reader.images(T.WRIST_IMAGE).frames[3], kit.frame(3, 2))


def test_misuse_raises_clear_errors(tmp_path, kit):
    path = tmp_path / 'misuse.mcap'
    writer = EpisodeWriter(path, {'model_name': 'tiny'})
    writer.register_topic(T.CLOCK, T.CLOCK_TYPE, 'clock')
    writer.register_topic(T.CLOCK, 'rosgraph_msgs/Clock', 'clock')  # same type: no-op
    with pytest.raises(TopicError, match='registered as rosgraph_msgs/msg/Clock'):
        writer.register_topic(T.CLOCK, T.STRING_TYPE)
    with pytest.raises(TopicError, match='not registered'):
        writer.write('/nope', {'data': 'x'}, 0)
    with pytest.raises(ValueError, match='CDR encapsulation'):
        writer.write(T.CLOCK, b'garbage', 0)
    with pytest.raises(ValueError, match='log_time_ns'):
        writer.write(T.CLOCK, {}, -1)
    with pytest.raises(ValueError, match='reserved'):
        writer.add_metadata_record('rosbag2', {})
    with pytest.raises(TopicError, match='not default episode topics'):
        writer.register_default_topics(['/camera'])
    with pytest.raises(ValueError, match='outcome'):
        writer.close(outcome='maybe')
    writer.close()
    assert writer.close().message_count == 0  # closing twice is fine
    with pytest.raises(EpisodeClosedError):
        writer.write(T.CLOCK, {}, 0)
    with pytest.raises(EpisodeClosedError):
        writer.flush_chunk()
    with pytest.raises(FileExistsError):
        EpisodeWriter(path, {'model_name': 'tiny'})
    with pytest.raises(ValueError, match='compression'):
        EpisodeWriter(tmp_path / 'b.mcap', {'model_name': 'tiny'}, compression='gzip')
    with pytest.raises(ValueError, match='outcome'):
        EpisodeWriter(tmp_path / 'c.mcap', {'model_name': 'tiny', 'outcome': 'great'})
    with pytest.raises(ValueError, match='UTC'):
        EpisodeWriter(tmp_path / 'd.mcap', {'model_name': 'x',
                                            'start_time': '2026-01-01T00:00:00+02:00'})
    assert not (tmp_path / 'b.mcap').exists()


def test_concurrent_writers_threads_lose_nothing(tmp_path):
    path = tmp_path / 'threads.mcap'
    topics = [f'/thread_{i}' for i in range(4)]
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        for topic in topics:
            writer.register_topic(topic, T.STRING_TYPE)

        def work(topic):
            for k in range(200):
                writer.write(topic, {'data': f'{topic}:{k}'}, k)
                if k % 50 == 49:
                    writer.flush_chunk()

        threads = [threading.Thread(target=work, args=(t,)) for t in topics]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    with EpisodeReader(path) as reader:
        assert {n: i.message_count for n, i in reader.topics().items()} == dict.fromkeys(
            topics, 200)
        got = sorted(m.message.data for m in reader.messages())
    assert got == sorted(f'{t}:{k}' for t in topics for k in range(200))


def test_relabel_keeps_every_message_and_record(episode):
    before = _read_everything(episode.path)
    metadata = set_episode_outcome(episode.path, 'failure', labeller='annotator:ana')
    assert (metadata.outcome, metadata.labeller) == ('failure', 'annotator:ana')
    after = _read_everything(episode.path)
    assert after['raw'] == before['raw']  # topic, times, sequence, bytes of every message
    assert after['chunks'] == before['chunks'] == 2
    assert after['topics'] == before['topics']
    old, new = before['metadata'], after['metadata']
    assert new.outcome == 'failure' and new.labelled_at and old.outcome == 'unlabelled'
    assert new.with_changes(outcome='unlabelled', labeller='', labelled_at='') == old
    assert sorted(p.name for p in episode.path.parent.iterdir()) == ['episode.mcap']
    set_episode_outcome(episode.path, 'success', labeller='detector')
    assert _read_everything(episode.path)['metadata'].outcome == 'success'
    with pytest.raises(ValueError, match='outcome'):
        set_episode_outcome(episode.path, 'perhaps')
    assert _read_everything(episode.path)['raw'] == before['raw']


def test_relabel_refuses_an_unclosed_file_and_leaves_it_alone(episode, tmp_path):
    data = episode.path.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) // 2])
    with pytest.raises(IncompleteEpisodeError, match='recover_episode'):
        set_episode_outcome(cut, 'success')
    assert cut.read_bytes() == data[:len(data) // 2]
    with pytest.raises(FileNotFoundError):
        set_episode_outcome(tmp_path / 'missing.mcap', 'success')


def _read_everything(path):
    with EpisodeReader(path) as reader:
        return {'raw': list(reader.raw_messages()), 'metadata': reader.metadata,
                'chunks': reader.chunk_count,
                'topics': {n: (i.msg_type, i.message_count, i.offered_qos_profiles, i.type_hash)
                           for n, i in reader.topics().items()}}


@pytest.mark.parametrize('signum, exit_code', [(signal.SIGTERM, 128 + signal.SIGTERM),
                                               (signal.SIGINT, -signal.SIGINT)])
def test_a_signal_finalises_the_file_of_a_recording_process(tmp_path, signum, exit_code):
    path = tmp_path / 'signalled.mcap'
    process = subprocess.Popen(
        [sys.executable, str(HERE / 'recorder_process.py'), str(path), '--finaliser'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in process.stdout:
            if line.startswith('flushed 3 '):
                break
        process.send_signal(signum)  # the process is writing chunk 4 as fast as it can
        out, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == exit_code, err
    report = json.loads(out.strip().splitlines()[-1])
    assert report['closed'] is True
    assert is_complete(path)
    with EpisodeReader(path) as reader:
        assert reader.message_count == report['messages'] >= 3 * 15 * 4
        counts = {name: info.message_count for name, info in reader.topics().items()}
        assert counts == report['topic_counts']
        assert reader.end_time_ns == report['end_time_ns']
        joint_times = [m.log_time_ns for m in reader.raw_messages(T.JOINT_STATES)]
        assert len(joint_times) == counts[T.JOINT_STATES]
        assert joint_times == [(k + 1) * 66_666_667 for k in range(len(joint_times))]
        assert reader.metadata.end_time and reader.rosbag2_metadata['message_count'] == (
            report['messages'])
        # every step is written image, image, image, joints: a step may be cut short only
        # by the signal, so the per-topic counts differ by at most one
        assert max(counts.values()) - min(counts.values()) <= 1
