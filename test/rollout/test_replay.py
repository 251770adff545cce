"""Open-loop replay of a recording's commands: batching, the imagined twin, its bytes."""

from mcap.reader import make_reader
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from scipy.spatial.transform import Rotation
import torch
import yaml

from ctrl_world_ros.bag import EpisodeReader, EpisodeWriter
from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.cdr import CdrSizer
from ctrl_world_ros.bag.qos import QosProfile
from ctrl_world_ros.robot.description import (
    DROID_RESET_POSE, GRIPPER_FINGER_TRAVEL, RobotDescription)
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.rollout.replay import (
    recorded_commands, replay_actions, ReplayConfig, SETTINGS_ATTACHMENT, twin_path)
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.node_config import SetupError, WorldModelNodeConfig

STEP_NS = 66_666_667
START_NS = 1_700_000_000_000_000_000
NAMES = [f'fr3_joint{i}' for i in range(1, 8)] + ['fr3_finger_joint']
TINY = ReplayConfig(model='tiny', steps=1, adapter='naive', torch_threads=1)
OUTPUTS = (*T.IMAGE_TOPICS, *T.CAMERA_INFO_TOPICS, T.JOINT_STATES, T.CARTESIAN_POSE, T.CLOCK)


@pytest.fixture(autouse=True, scope='module')
def _one_thread():
    """Keep torch at one thread here and restore it (the replays set it to 1)."""
    previous = torch.get_num_threads()
    yield
    torch.set_num_threads(previous)


def _stamp(t_ns):
    return {'sec': t_ns // 1_000_000_000, 'nanosec': t_ns % 1_000_000_000}


def _recording(path, commands, first_joints=DROID_RESET_POSE, finger=GRIPPER_FINGER_TRAVEL,
               seed=None, size=(24, 40)):
    """Write a recording: one first frame (3 views + joint state) and ``commands``.

    ``commands`` holds (topic, message dict) pairs, written 1/15 s apart after the frame.
    """
    metadata = {'model_name': 'real_robot', 'instruction': 'wave'}
    if seed is not None:
        metadata['seed'] = seed
    with EpisodeWriter(path, metadata) as writer:
        writer.register_default_topics()
        height, width = size
        for view, topic in enumerate(T.IMAGE_TOPICS):
            pixels = np.full((height, width, 3), 60 * view + 20, np.uint8)
            writer.write(topic, {'header': {'stamp': _stamp(START_NS), 'frame_id': 'cam'},
                                 'height': height, 'width': width, 'encoding': 'rgb8',
                                 'step': width * 3, 'data': pixels}, START_NS)
        writer.write(T.JOINT_STATES, {'header': {'stamp': _stamp(START_NS)}, 'name': NAMES,
                                      'position': list(first_joints) + [finger],
                                      'velocity': [0.0] * 8}, START_NS)
        for index, (topic, message) in enumerate(commands):
            writer.write(topic, message, START_NS + (index + 1) * STEP_NS)
    return path


def _action(values):
    return (T.ACTION, {'data': [float(v) for v in values]})


def _chunk(velocities, gripper):
    names = NAMES[:7] + ['gripper']
    points = [{'velocities': list(map(float, row)) + [0.0],
               'positions': [0.0] * 7 + [float(g)]} for row, g in zip(velocities, gripper)]
    return (T.ACTION_CHUNK, {'joint_names': names, 'points': points})


def test_commands_are_batched_as_the_node_batches_them(tmp_path):
    commands = [(T.GRIPPER_COMMANDS, {'data': [1.0]})]  # applies to the velocities after it
    commands += [(T.JOINT_VELOCITY_COMMANDS, {'data': [0.5] + [0.0] * 6})] * 7
    commands += [_action([0.1] * 7 + [0.4])] * 10  # 8 fill the first chunk, 2 stay open
    commands += [_chunk(np.full((4, 7), -0.2), [0.3] * 4)]  # closes the 2, then its own 4
    commands += [_action([4.0] + [0.0] * 6 + [0.0])]  # rescaled as DROID does
    commands += [_action([0.0] * 9)]  # wrong length: refused
    commands += [_action([0.0] * 6 + [float('nan'), 0.0])]  # refused
    commands += [_action([0.2] * 7 + [1.5])]  # gripper clipped
    bag = _recording(tmp_path / 'r.mcap', commands)
    description = RobotDescription()
    topics = WorldModelNodeConfig().topics()
    with EpisodeReader(bag) as reader:
        replayed = recorded_commands(reader, topics, description, initial_gripper=0.0)
        limited = recorded_commands(reader, topics, description, max_steps=16)
    assert [c.num_steps for c in replayed.chunks] == [15, 2, 4, 2]
    assert [c.reason for c in replayed.chunks] == ['full', 'chunk_message', 'chunk_message',
                                                   'flush']
    first = replayed.chunks[0]
    assert np.allclose(first.velocities[:7, 0], 0.5) and np.allclose(first.gripper[:7], 1.0)
    assert np.allclose(first.velocities[7:], 0.1) and np.allclose(first.gripper[7:], 0.4)
    assert np.allclose(replayed.chunks[2].velocities, -0.2)
    assert np.allclose(replayed.chunks[2].gripper, 0.3)
    last = replayed.chunks[3]
    assert np.allclose(last.velocities[0], [1.0] + [0.0] * 6) and last.gripper[1] == 1.0
    assert replayed.num_steps == 23 and replayed.message_count == len(commands)
    texts = ' | '.join(text for text, _ in replayed.warnings)
    for expected in ('rescaled as DROID does', 'action must have 8 values, got 9', 'NaN',
                     'clipped to [0, 1]'):
        assert expected in texts
    assert all(text.startswith(T.ACTION) for text, _ in replayed.warnings)
    assert [c.num_steps for c in limited.chunks] == [15, 1]


def test_the_twin_is_an_episode_of_the_node_topics_from_the_first_frame(tmp_path):
    velocity = np.array([0.5, 0.0, -0.25, 0.0, 0.0, 0.0, 0.1])
    commands = [_action(list(velocity) + [g]) for g in np.linspace(0.0, 1.0, 20)]
    bag = _recording(tmp_path / 'recording.mcap', commands, seed=4)
    summary = replay_actions(bag, config=TINY, progress=False, log=lambda text: None)
    assert summary.out == twin_path(bag) == tmp_path / 'recording.imagined.mcap'
    assert (summary.steps, summary.chunks, summary.seed) == (20, 2, 4)  # the bag's seed
    assert summary.random_weights and summary.model == 'tiny'
    with EpisodeReader(summary.out) as twin:
        topics = twin.topics()
        for topic in OUTPUTS:
            assert topics[topic].message_count == 21, topic  # step 0 + 20 commanded steps
            assert topics[topic].offered_qos_profiles == (QosProfile(depth=30),)
        assert topics[T.ACTION].message_count == 20  # the commands, copied
        states = twin.joint_states(joints=NAMES)
        images = twin.images(T.WRIST_IMAGE)
        metadata = twin.metadata
        assert twin.message_count == summary.message_count == 21 * len(OUTPUTS) + 20
    assert states.stamps_ns.tolist() == [START_NS + round(k * 1e9 / 15) for k in range(21)]
    # naive adapter: q_k = q_0 + 0.2 k v, from the recording's first joint state
    expected = DROID_RESET_POSE + 0.2 * np.arange(21)[:, None] * velocity
    assert np.allclose(states.positions[:, :7], expected)
    assert np.allclose(states.positions[1:, 7],
                       (1 - np.linspace(0, 1, 20)) * GRIPPER_FINGER_TRAVEL)
    assert states.positions[0, 7] == GRIPPER_FINGER_TRAVEL  # the recorded first frame
    assert images.frames.shape == (21, 16, 24, 3)  # the tiny model's view size
    assert np.all(np.abs(images.frames[0].astype(int) - 140) <= 1)  # the first frame, resized
    assert metadata.extra['replay'] == 'open_loop_actions'
    assert metadata.extra['replayed_from'] == str(bag) and metadata.instruction == 'wave'
    assert metadata.extra['source_model_name'] == 'real_robot'
    with open(summary.out, 'rb') as stream:
        attachments = {a.name: a.data for a in make_reader(stream).iter_attachments()}
    settings = yaml.safe_load(attachments[SETTINGS_ATTACHMENT])
    assert settings['adapter'] == 'naive' and settings['seed'] == 4

    again = replay_actions(bag, config=TINY, overwrite=True, progress=False,
                           log=lambda text: None)
    with EpisodeReader(again.out) as twin:
        assert np.array_equal(twin.images(T.WRIST_IMAGE).frames, images.frames)  # seeded
    other = replay_actions(bag, tmp_path / 'seed9.mcap', ReplayConfig(
        model='tiny', steps=1, adapter='naive', seed=9), progress=False, log=lambda text: None)
    with EpisodeReader(other.out) as twin:
        assert other.seed == 9
        assert not np.array_equal(twin.images(T.WRIST_IMAGE).frames[1:], images.frames[1:])


def test_twin_messages_are_byte_for_byte_what_the_node_would_publish(tmp_path):
    commands = [_action([0.3, -0.1, 0.0, 0.2, 0.0, 0.1, 0.0, 0.7])] * 15
    bag = _recording(tmp_path / 'r.mcap', commands)
    out = replay_actions(bag, config=TINY, progress=False, log=lambda text: None).out
    kinematics = ForwardKinematics()
    with EpisodeReader(out) as twin:
        stored = {(m.topic, m.log_time_ns): m.data for m in twin.raw_messages()}
        schemas = {topic: twin.schema_text(topic) for topic in OUTPUTS}
        decoded = {(m.topic, m.log_time_ns): m.message for m in twin.messages(
            [T.JOINT_STATES, T.WRIST_IMAGE, T.CARTESIAN_POSE])}
    time_ns = START_NS + round(7 * 1e9 / 15)
    state = decoded[(T.JOINT_STATES, time_ns)]
    view = conversions.image_to_rgb(decoded[(T.WRIST_IMAGE, time_ns)])
    recorded_pose = decoded[(T.CARTESIAN_POSE, time_ns)]
    xyz = [getattr(recorded_pose.pose.position, axis) for axis in 'xyz']
    quaternion = [getattr(recorded_pose.pose.orientation, axis) for axis in 'xyzw']
    expected_pose = kinematics.flange_pose_numpy(np.asarray(state.position[:7])[None])[0]
    assert np.allclose(xyz, expected_pose[:3], atol=1e-9)
    assert np.allclose(Rotation.from_quat(quaternion).as_euler('xyz'), expected_pose[3:6],
                       atol=1e-9)
    pose = conversions.pose_message([0.0] * 6, time_ns, 'fr3_link0')
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = xyz
    (pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z,
     pose.pose.orientation.w) = quaternion
    frame = 'wrist_camera_optical_frame'
    node_messages = {
        T.WRIST_IMAGE: conversions.image_message(view, 'rgb8', time_ns, frame),
        T.WRIST_CAMERA_INFO: conversions.camera_info_message(16, 24, time_ns, frame),
        T.JOINT_STATES: conversions.joint_state_message(NAMES, state.position, state.velocity,
                                                        time_ns),
        T.CARTESIAN_POSE: pose,
        T.CLOCK: conversions.clock_message(time_ns),
    }
    for topic, message in node_messages.items():
        msg_type = {T.WRIST_IMAGE: T.IMAGE_TYPE, T.WRIST_CAMERA_INFO: T.CAMERA_INFO_TYPE,
                    T.JOINT_STATES: T.JOINT_STATE_TYPE, T.CARTESIAN_POSE: T.POSE_STAMPED_TYPE,
                    T.CLOCK: T.CLOCK_TYPE}[topic]
        canonical = CdrSizer(msg_type, schemas[topic]).canonical(serialize_message(message))
        assert stored[(topic, time_ns)] == canonical, topic


def test_replay_refuses_what_it_cannot_do(tmp_path):
    empty = _recording(tmp_path / 'empty.mcap', [])
    with pytest.raises(ValueError, match='no usable commands .* nothing to replay'):
        replay_actions(empty, config=TINY, progress=False)
    refused = _recording(tmp_path / 'refused.mcap', [_action([0.0] * 3)])
    with pytest.raises(ValueError, match='action must have 8 values, got 3'):
        replay_actions(refused, config=TINY, progress=False)
    bag = _recording(tmp_path / 'r.mcap', [_action([0.0] * 8)])
    with pytest.raises(ValueError, match='is the recording itself'):
        replay_actions(bag, bag, TINY, progress=False)
    twin_path(bag).write_bytes(b'')
    with pytest.raises(ValueError, match='exists; pass --overwrite'):
        replay_actions(bag, config=TINY, progress=False)
    with pytest.raises(FileNotFoundError, match='no bag at'):
        replay_actions(tmp_path / 'missing.mcap', config=TINY, progress=False)
    with EpisodeWriter(tmp_path / 'images_only.mcap', {'model_name': 'x'}) as writer:
        writer.register_topic(T.WRIST_IMAGE, T.IMAGE_TYPE)
    with pytest.raises(SetupError, match='no image topics'):
        replay_actions(tmp_path / 'images_only.mcap', config=TINY, progress=False)
    with pytest.raises(SetupError, match="unknown model 'tinny'"):
        replay_actions(bag, tmp_path / 'x.mcap', ReplayConfig(model='tinny'), progress=False,
                       log=lambda text: None)


@pytest.mark.parametrize('changes, quoted', [
    ({'steps': -1}, '-1'),
    ({'seed': -2}, '-2'),
    ({'max_steps': 1.5}, '1.5'),
    ({'topic_preset': 'ros1'}, "'ros1'"),
    ({'sampler_preset': 'slow'}, "'slow'"),
    ({'chunk_steps': 0}, '0'),
])
def test_bad_replay_settings_are_refused_quoting_the_value(changes, quoted):
    with pytest.raises(ValueError) as error:
        ReplayConfig(**changes)
    assert quoted in str(error.value)
