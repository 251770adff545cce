"""The world-model node as a real process, driven by a real rclpy client.

One node (tiny model, one sampler step, naive adapter, recording) serves the tests of
this module; the start-up failures, the parameter-file / ZED-preset / SIGTERM case and the
demo start fresh processes. Messages and log lines are awaited event by event.
"""

from dataclasses import dataclass
import json
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, String
import torch
import yaml

from ctrl_world_ros.bag.cdr import CdrSizer
from ctrl_world_ros.bag.episode_reader import EpisodeReader, image_to_rgb as bag_image_to_rgb
from ctrl_world_ros.bag.episode_writer import EpisodeWriter
from ctrl_world_ros.bag.recovery import is_complete
from ctrl_world_ros.model.checkpoint import save_checkpoint
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.robot.description import (
    DROID_RESET_POSE, GRIPPER_FINGER_TRAVEL, RobotDescription)
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.node_config import (
    camera_info_sibling, parameter_defaults, parameter_names, parameters_markdown,
    parameters_yaml, TOPIC_PRESETS, WorldModelNodeConfig)
from ctrl_world_ros.ros.world_model_setup import (
    default_history_indices, load_initial_observation, load_world_model, SetupError)

from .world_model_harness import (
    ARM_JOINTS, FAST_NODE_PARAMETERS, IMAGE_TOPICS, INFO_TOPICS,
    init_context, loopback_env, NodeProcess, reliable, SimTimeClient, stamps_ns, STEP_NS,
    WorldModelClient)

REPO_ROOT = Path(__file__).resolve().parents[2]
NODE_YAML = REPO_ROOT / 'config' / 'world_model_node.yaml'
ZED_YAML = REPO_ROOT / 'config' / 'zed_topics.yaml'
NODE_DOC = REPO_ROOT / 'msg_docs' / 'world_model_node.md'
OUTPUTS = (*IMAGE_TOPICS, *INFO_TOPICS, '/joint_states', '/droid/cartesian_pose')
TIMEOUT = 90.0
VIEW_SHAPE = (16, 24)  # the tiny model's views
CHUNK_TIMEOUT_S = 2.0  # long enough for a test to act on a partial chunk before it closes


# ---------------------------------------------------------------- plain checks (no graph)

def test_every_parameter_is_in_the_yaml_and_the_doc_and_nothing_else_is():
    names = set(parameter_names())
    assert NODE_YAML.read_text() == parameters_yaml(), (
        'config/world_model_node.yaml is out of date: write parameters_yaml() to it')
    yaml_params = yaml.safe_load(NODE_YAML.read_text())['world_model_node']['ros__parameters']
    assert set(yaml_params) == names
    defaults = parameter_defaults()
    for name, value in yaml_params.items():
        assert value == defaults[name], f'{name}: yaml {value!r}, default {defaults[name]!r}'
    doc = NODE_DOC.read_text()
    assert parameters_markdown() in doc, 'the parameter table of the doc is out of date'
    section = doc.split('\n## Parameters', 1)[1].split('\n## ', 1)[0]
    documented = set(re.findall(r'^\| `([a-z0-9_]+)` \|', section, flags=re.MULTILINE))
    assert documented == names, (sorted(names - documented), sorted(documented - names))


def test_the_zed_preset_file_matches_the_preset_table():
    loaded = yaml.safe_load(ZED_YAML.read_text())['world_model_node']['ros__parameters']
    assert loaded['topic_preset'] == 'zed' and loaded['image_encoding'] == 'bgra8'
    assert set(loaded) <= set(parameter_names())
    preset = TOPIC_PRESETS['zed']
    for name, value in loaded.items():
        if name.endswith('_topic'):
            assert value == preset[name], name
    topics = WorldModelNodeConfig(**loaded).topics()
    assert topics.images[0] == '/exterior_1/zed_node/left/image_rect_color'
    assert topics.camera_infos[0] == '/exterior_1/zed_node/left/camera_info'
    assert camera_info_sibling('/wrist/image') == '/wrist/camera_info'


@pytest.mark.parametrize('changes, quoted', [
    ({'image_encoding': 'yuv422'}, "'yuv422'"),
    ({'output_height': 64}, '(64, 0)'),
    ({'chunk_steps': 0}, '0'),
    ({'max_queued_steps': 10}, '10'),
    ({'guidance': 0.5}, '0.5'),
    ({'initial_observation': 'scene.png'}, "'scene.png'"),
    ({'initial_images': ['a.png']}, "('a.png',)"),
    ({'initial_joints': [0.0, 1.0]}, '(0.0, 1.0)'),
    ({'topic_preset': 'zed2'}, "'zed2'"),
    ({'joint_velocity_topic': '/bad topic'}, "'/bad topic'"),
    ({'realtime_pacing': 1}, '1'),
])
def test_bad_settings_are_refused_quoting_the_value(changes, quoted):
    with pytest.raises(ValueError, match=re.escape(quoted)):
        WorldModelNodeConfig(**changes)


def test_ros_parameter_types_are_coerced():
    config = WorldModelNodeConfig(guidance=2, initial_images=b'', model=7, steps=2.0)
    assert config.guidance == 2.0 and isinstance(config.guidance, float)
    assert config.initial_images == () and config.model == '7' and config.steps == 2
    with pytest.raises(ValueError, match='unknown world-model node parameters'):
        WorldModelNodeConfig.from_parameters({'chunk_step': 15})
    assert WorldModelNodeConfig(robot_model='panda').resolved_joint_prefix == 'panda_'


def test_conversions_round_trip():
    rng = np.random.default_rng(0)
    view = rng.integers(0, 255, (5, 7, 3), dtype=np.uint8)
    for encoding, channels in (('rgb8', 3), ('bgra8', 4)):
        message = conversions.image_message(view, encoding, 1_500_000_000, 'cam')
        assert (message.height, message.width, message.step) == (5, 7, 7 * channels)
        assert message.header.stamp.sec == 1 and message.header.stamp.nanosec == 500_000_000
        assert np.array_equal(conversions.image_to_rgb(message), view)
        assert np.array_equal(bag_image_to_rgb(message), view)
    from scipy.spatial.transform import Rotation
    euler = [0.3, -1.2, 2.5]
    pose = conversions.pose_message([0.1, 0.2, 0.3, *euler, 1.0], 0, 'fr3_link0')
    quaternion = [pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z,
                  pose.pose.orientation.w]
    assert np.allclose(Rotation.from_quat(quaternion).as_euler('xyz'), euler)
    info = conversions.camera_info_message(180, 320, 0, 'cam')
    assert info.k[2] == 160.0 and info.k[5] == 90.0 and info.k[0] == info.k[4] > 0
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    names = list(reversed(ARM_JOINTS)) + ['fr3_finger_joint']
    point = JointTrajectoryPoint(velocities=[7, 6, 5, 4, 3, 2, 1, 0.0],
                                 positions=[0.0] * 7 + [GRIPPER_FINGER_TRAVEL / 2])
    velocities, gripper = conversions.trajectory_chunk(
        JointTrajectory(joint_names=names, points=[point]), ARM_JOINTS, 'fr3_finger_joint')
    assert velocities.tolist() == [[1, 2, 3, 4, 5, 6, 7]] and np.allclose(gripper, [0.5])
    with pytest.raises(ValueError, match='unknown'):
        conversions.trajectory_chunk(JointTrajectory(joint_names=['panda_joint1']),
                                     ARM_JOINTS, 'fr3_finger_joint')


def test_history_indices_follow_the_reference_for_six_frames():
    assert default_history_indices(6) == (0, -16, -12, -8, -4, -1)
    assert default_history_indices(2) == (0, -1)


def test_initial_observation_from_image_files(tmp_path):
    paths = []
    for index in range(3):
        path = tmp_path / f'view{index}.png'
        cv2.imwrite(str(path), np.full((20, 30, 3), 40 * index, np.uint8))
        paths.append(str(path))
    joints = [0.1] * 7
    config = WorldModelNodeConfig(initial_images=paths, initial_joints=joints,
                                  initial_gripper=0.5)
    observation, warning = load_initial_observation(config, VIEW_SHAPE, RobotDescription())
    assert warning is None and observation.images.shape == (3, 20, 30, 3)
    assert np.allclose(observation.joint_position, joints)
    assert observation.gripper_position == 0.5
    observation, warning = load_initial_observation(
        WorldModelNodeConfig(initial_observation='neutral'), VIEW_SHAPE, RobotDescription())
    assert 'neutral' in warning and np.allclose(observation.joint_position, DROID_RESET_POSE)
    assert observation.images.shape == (3, *VIEW_SHAPE, 3)


def test_the_default_initial_observation_is_the_shipped_simulator_frame():
    observation, warning = load_initial_observation(WorldModelNodeConfig(), VIEW_SHAPE,
                                                    RobotDescription())
    assert warning is None
    assert observation.images.shape == (3, 192, 320, 3) and observation.images.std() > 20
    assert np.allclose(observation.joint_position, DROID_RESET_POSE)
    assert 'block' in observation.instruction


@pytest.mark.shared_data
def test_initial_observation_from_a_droid_episode(droid_dir):
    annotation = droid_dir / 'droid_new_setup' / 'annotation' / 'val' / '0001.json'
    config = WorldModelNodeConfig(initial_observation=str(annotation), initial_frame=1)
    observation, warning = load_initial_observation(config, VIEW_SHAPE, RobotDescription())
    assert warning is None and observation.num_views == 3 and observation.instruction
    joints = json.loads(annotation.read_text())['joints'][1]
    assert np.allclose(observation.joint_position, joints[:7])


def test_a_checkpoint_folder_loads_with_its_hash(tmp_path):
    model = CtrlWorldModel.from_config('tiny')
    save_checkpoint(model, tmp_path / 'tiny_checkpoint')
    loaded = load_world_model(str(tmp_path / 'tiny_checkpoint'))
    assert not loaded.random_weights and loaded.name == 'tiny'
    assert loaded.checkpoint_hash.startswith('sha256:')
    random = load_world_model('tiny', seed=3)
    assert random.random_weights and random.checkpoint_hash == ''
    again = load_world_model('tiny', seed=3)
    first = next(iter(random.model.state_dict().values()))
    assert torch.equal(first, next(iter(again.model.state_dict().values())))


def test_unknown_models_fail_with_a_clear_message(tmp_path):
    with pytest.raises(SetupError, match="did you mean 'tiny'"):
        load_world_model('tinny')
    with pytest.raises(SetupError, match='no checkpoint folder at'):
        load_world_model(str(tmp_path / 'missing'))
    with pytest.raises(SetupError, match='has no config.json'):
        load_world_model(str(tmp_path))


# ---------------------------------------------------------------- the module's node

@dataclass
class Graph:
    """The module's node process, its client, recording folder, rclpy context and env."""

    node: NodeProcess
    client: WorldModelClient
    record: Path
    context: Context
    env: dict


@pytest.fixture(scope='module')
def graph(tmp_path_factory):
    """Start one node process and one client; yield them as a :class:`Graph`."""
    folder = tmp_path_factory.mktemp('world_model_node')
    env = loopback_env(folder / 'ros_log', domain_offset=1)
    record = folder / 'recordings'
    node = NodeProcess(env, folder / 'node.log', dict(
        FAST_NODE_PARAMETERS, record_folder=str(record), chunk_timeout_s=CHUNK_TIMEOUT_S))
    context = init_context(env)
    client = WorldModelClient(context)
    try:
        client.wait_for_node(timeout=TIMEOUT)
        yield Graph(node, client, record, context, env)
    finally:
        client.close()
        rclpy.try_shutdown(context=context)
        code = node.stop(signal.SIGINT)
        assert code == 0, node.log()


@pytest.fixture
def client(graph):
    """Return the module's client at the start of a fresh episode."""
    assert graph.node.process.poll() is None, f'the node died:\n{graph.node.log()}'
    graph.client.reset()
    return graph.client


def _episode_steps(client, mark, topic='/joint_states'):
    """Return the step numbers (from the episode start) of the messages after ``mark``."""
    stamps = stamps_ns(client.since(mark, topic))
    return np.rint((stamps - stamps[0]) / STEP_NS).astype(int), stamps


def _wait_for_clock(client, mark, time_ns):
    """Wait until /clock reached ``time_ns`` (it is published after each step's outputs)."""
    client.wait_until(lambda: len(client.since(mark, '/clock')) and stamps_ns(
        client.since(mark, '/clock')).max() >= time_ns, TIMEOUT, f'/clock at {time_ns} ns')


def _assert_contiguous(stamps):
    steps = np.diff(stamps)
    assert np.all(np.abs(steps - STEP_NS) <= 1), steps


@pytest.mark.ros
def test_a_full_chunk_of_velocity_commands(client):
    mark = client.mark()
    first = client.topics['/joint_states'].messages[-1]
    client.send(client.gripper, [[1.0]])  # applies to the velocities received after it
    client.send(client.velocity, np.tile([0.5, 0, 0, 0, 0, 0, 0], (15, 1)))
    client.wait_for_new(mark, 15, TIMEOUT)
    for topic in OUTPUTS:
        assert len(client.since(mark, topic)) == 15, topic
    states = client.since(mark, '/joint_states')
    stamps = stamps_ns([first] + states)
    _assert_contiguous(stamps)
    assert list(states[0].name) == list(ARM_JOINTS) + ['fr3_finger_joint']
    positions = np.array([s.position for s in states])
    assert np.allclose(positions[:, 0], np.array(first.position[0]) + 0.1 * np.arange(1, 16))
    assert np.allclose(np.array([s.velocity for s in states])[:, 0], 1.5)
    assert np.allclose(positions[:, 7], 0.0)  # closed: finger opening 0 m
    assert np.isclose(states[0].velocity[7], -first.position[7] * 15)
    _wait_for_clock(client, mark, stamps[-1])
    clocks = stamps_ns(client.since(mark, '/clock'))
    assert clocks.max() - stamps[0] == 1_000_000_000  # 1 s of sim time per full chunk
    assert np.all(np.diff(clocks) >= 0)  # never backwards (idle repeats hold the value)
    for topic in IMAGE_TOPICS:
        images = client.since(mark, topic)
        assert [stamps_ns(images)[i] for i in (0, -1)] == [stamps[1], stamps[-1]]
        assert {(m.encoding, m.height, m.width, m.step, len(m.data)) for m in images} == {
            ('rgb8', *VIEW_SHAPE, VIEW_SHAPE[1] * 3, VIEW_SHAPE[0] * VIEW_SHAPE[1] * 3)}
    poses = client.since(mark, '/droid/cartesian_pose')
    assert poses[0].header.frame_id == 'fr3_link0'
    kinematics = ForwardKinematics()
    expected = kinematics.flange_pose_numpy(positions[:, :7])
    xyz = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in poses])
    assert np.allclose(xyz, expected[:, :3], atol=1e-6)
    info = client.since(mark, INFO_TOPICS[0])[0]
    assert (info.height, info.width) == VIEW_SHAPE and info.k[0] > 0
    assert client.best_effort_images.messages, 'a sensor-data subscriber got no image'


@pytest.mark.ros
def test_combined_actions_and_a_chunk_message(client):
    mark = client.mark()
    actions = np.zeros((15, 8))
    actions[:, 1] = -0.2
    actions[:, 7] = np.linspace(0, 1, 15)
    client.send(client.action, actions)
    client.wait_for_new(mark, 15, TIMEOUT)
    states = client.since(mark, '/joint_states')
    finger = np.array([s.position[7] for s in states])
    assert np.allclose(finger, (1 - np.linspace(0, 1, 15)) * GRIPPER_FINGER_TRAVEL)
    assert np.allclose(np.diff([s.position[1] for s in states]), -0.04)
    mark = client.mark()
    velocities = np.zeros((15, 7))
    velocities[:, 2] = 0.25
    client.send_chunk(velocities, gripper=np.full(15, 0.2))
    client.wait_for_new(mark, 15, TIMEOUT)
    chunk_states = client.since(mark, '/joint_states')
    assert np.allclose(np.diff([s.position[2] for s in chunk_states]), 0.05)
    assert np.allclose([s.position[7] for s in chunk_states], 0.8 * GRIPPER_FINGER_TRAVEL)
    _assert_contiguous(stamps_ns(states + chunk_states))


@pytest.mark.ros
def test_three_chunks_in_one_burst_reach_a_reliable_depth_100_subscriber_whole(client):
    mark = client.mark()
    client.send(client.action, np.tile([0.1, 0, 0, 0, 0, 0, 0, 0], (45, 1)))
    client.wait_for_new(mark, 45, TIMEOUT)
    for topic in OUTPUTS:
        messages = client.since(mark, topic)
        assert len(messages) == 45, topic
        _assert_contiguous(stamps_ns(messages))
    states = stamps_ns(client.since(mark, '/joint_states'))
    _wait_for_clock(client, mark, states[-1])
    clocks = np.unique(stamps_ns(client.since(mark, '/clock')))
    assert np.array_equal(clocks[-45:], states)  # /clock visits every step, 3 s in all


@pytest.mark.ros
def test_a_short_chunk_after_the_timeout_publishes_only_its_steps(client):
    mark = client.mark()
    client.send(client.action, np.zeros((4, 8)))
    client.wait_for_new(mark, 4, TIMEOUT)
    client.send(client.action, np.zeros((15, 8)))
    client.wait_for_new(mark, 19, TIMEOUT)
    states = client.since(mark, '/joint_states')
    assert len(states) == 19  # 4 valid steps, no padding, then the full chunk
    _assert_contiguous(stamps_ns(states))


@pytest.mark.ros
def test_a_sim_time_client_paces_itself_with_the_model(graph, client):
    sim = SimTimeClient(graph.context, period_s=1.0, chunks=3)
    executor = SingleThreadedExecutor(context=graph.context)
    executor.add_node(sim.node)
    mark = client.mark()
    deadline = time.monotonic() + TIMEOUT
    try:
        client.wait_until(lambda: sim.publisher.get_subscription_count() > 0, TIMEOUT,
                          'the node to subscribe the sim-time client')
        while sim.now_ns() == 0:  # the idle /clock repeats tell a late joiner the time
            executor.spin_once(timeout_sec=0.1)
            assert time.monotonic() < deadline, 'no /clock reached the sim-time client'
        sim.start()
        while len(client.since(mark, '/joint_states')) < 45:
            executor.spin_once(timeout_sec=0.1)
            assert time.monotonic() < deadline, client.counts()
    finally:
        executor.shutdown()
        sim.node.destroy_node()
    states = client.since(mark, '/joint_states')
    assert len(states) == 45
    stamps = stamps_ns(states)
    _assert_contiguous(stamps)
    # Each chunk went out exactly when the previous one's last step reached the client's
    # clock: 1 s of sim time apart, however long the model took in wall-clock time.
    assert np.array_equal(np.diff(sim.sent_at), [1_000_000_000] * 2)
    assert sim.sent_at[1] == stamps[14] and sim.sent_at[2] == stamps[29]
    arrivals = client.topics['/joint_states'].wall_times[mark['/joint_states']:]
    assert sim.sent_wall[1] >= arrivals[14] - 0.05 and sim.sent_wall[2] >= arrivals[29] - 0.05


@pytest.mark.ros
def test_reset_mid_episode_discards_the_buffered_commands(client):
    started = time.monotonic()
    client.send(client.action, np.tile([0.3, 0, 0, 0, 0, 0, 0, 0], (7, 1)))
    mark = client.mark()
    response = client.reset()
    if time.monotonic() - started < CHUNK_TIMEOUT_S:  # the 7 steps did not time out
        # Each of the 7 was either buffered (then discarded) or arrived while the reset ran
        # (then refused): none reaches the new episode.
        discarded = re.search(r'discarded (\d+) buffered', response.message).group(1)
        refused = re.search(r'refused (\d+) commands', response.message).group(1)
        assert int(discarded) + int(refused) == 7, response.message
    step0 = client.since(mark, '/joint_states')
    assert len(step0) == 1 and np.allclose(step0[0].position[:7], DROID_RESET_POSE)
    mark = client.mark()
    client.send(client.action, np.tile([0.5, 0, 0, 0, 0, 0, 0, 0], (15, 1)))
    client.wait_for_new(mark, 15, TIMEOUT)
    states = client.since(mark, '/joint_states')
    assert len(states) == 15
    assert np.allclose([s.position[0] for s in states], 0.1 * np.arange(1, 16))
    _assert_contiguous(stamps_ns(step0 + states))


@pytest.mark.ros
def test_commands_during_a_reset_are_refused(client):
    logs = client.log_count()
    client.send(client.action, np.zeros((15, 8)))
    future = client.reset_async()
    sent = 0
    while not future.done() and sent < 1000:
        # Paced: an unpaced flood fills the reliable writer's history while the node is
        # busy resetting, and publish() then fails ('cannot publish data') in this process.
        client.send(client.action, np.zeros((1, 8)))
        sent += 1
        time.sleep(0.002)
    client.wait_until(future.done, TIMEOUT, 'the reset response')
    assert future.result().success
    refused = int(re.search(r'refused (\d+) commands', future.result().message).group(1))
    client.wait_for_log('refused: an episode reset is in progress', TIMEOUT, start=logs)
    assert refused >= 1
    client.drain_actions()  # the flood's tail reached the new episode: read it all,
    client.reset()  # then leave a clean episode


BAD_INPUTS = [
    ('velocity', [0.0] * 6, 'joint velocity must have 7 values, got 6'),
    ('velocity', [0.0] * 6 + [float('nan')], 'NaN or Inf'),
    ('gripper', [0.5, 0.5], 'gripper command must have 1 value, got 2'),
    ('gripper', [float('inf')], 'gripper command is inf'),
    ('action', [0.0] * 9, 'action must have 8 values, got 9'),
    ('action', [float('-inf')] + [0.0] * 7, 'NaN or Inf'),
    ('chunk_too_long', None, 'chunk of 16 steps is longer than 15: refused'),
    ('chunk_bad_joints', None, 'joint_names must hold the arm joints'),
    ('chunk_nan', None, 'NaN or Inf'),
]


@pytest.mark.ros
@pytest.mark.parametrize('kind, values, warning', BAD_INPUTS,
                         ids=[f'{kind}-{index}' for index, (kind, _, _) in
                              enumerate(BAD_INPUTS)])
def test_bad_input_is_refused_with_a_reason_and_the_episode_stays_whole(client, kind, values,
                                                                        warning):
    logs = client.log_count()
    mark = client.mark()
    if kind in ('velocity', 'gripper', 'action'):
        client.send(getattr(client, kind), [values])
    elif kind == 'chunk_too_long':
        client.send_chunk(np.zeros((16, 7)))
    elif kind == 'chunk_bad_joints':
        client.send_chunk(np.zeros((15, 7)), joint_names=[f'panda_joint{i}' for i in range(7)])
    else:
        velocities = np.zeros((15, 7))
        velocities[3, 3] = np.nan
        client.send_chunk(velocities)
    client.wait_for_log(warning, TIMEOUT, start=logs)
    client.send(client.action, np.zeros((15, 8)))
    client.wait_for_new(mark, 15, TIMEOUT)
    states = client.since(mark, '/joint_states')
    assert len(states) == 15  # nothing of the bad command made it into the episode
    _assert_contiguous(stamps_ns(states))


@pytest.mark.ros
def test_out_of_range_velocities_are_rescaled_as_droid_does(client):
    logs = client.log_count()
    mark = client.mark()
    first = client.topics['/joint_states'].messages[-1]
    client.send(client.velocity, np.tile([0, 0, 0, 0, 0, 0, 4.0], (15, 1)))
    client.send(client.gripper, [[1.7]])
    client.wait_for_log('rescaled as DROID does', TIMEOUT, start=logs)
    client.wait_for_log('clipped to [0, 1]', TIMEOUT, start=logs)
    client.wait_for_new(mark, 15, TIMEOUT)
    states = client.since(mark, '/joint_states')
    assert np.allclose([s.position[6] for s in states],
                       first.position[6] + 0.2 * np.arange(1, 16))


@pytest.mark.ros
def test_a_flood_of_commands_is_bounded_and_logged_and_none_is_lost_unseen(client):
    logs = client.log_count()
    mark = client.mark()
    path = Path(re.search(r'recording to (\S+\.mcap)', client.last_reset.message).group(1))
    client.send(client.action, np.zeros((600, 8)))
    client.wait_for_log('command queue full', TIMEOUT, start=logs)
    client.wait_for_new(mark, 150, TIMEOUT)  # at least the queue bound is imagined
    client.drain_actions()
    client.reset()  # discards what is still queued, closes the episode file
    with EpisodeReader(path) as reader:
        # every command reached the node (recorded as received), accepted or refused
        assert reader.topics()['/droid/action'].message_count == 600 + 1  # + the drain
    mark = client.mark()
    client.send(client.action, np.zeros((15, 8)))
    client.wait_for_new(mark, 15, TIMEOUT)
    assert len(client.since(mark, '/joint_states')) == 15


@pytest.mark.ros
def test_the_recorded_episode_holds_exactly_what_was_published(client):
    logs = client.log_count()
    client.instruction.publish(String(data='pick up the cup'))
    client.wait_for_log("instruction 'pick up the cup'", TIMEOUT, start=logs)
    response = client.reset()  # the instruction applies from this episode on
    path = Path(re.search(r'recording to (\S+\.mcap)', response.message).group(1))
    mark = client.mark()
    client.send(client.action, np.tile([0.2, 0, 0, 0, 0, 0, 0, 1.0], (15, 1)))
    client.wait_for_new(mark, 15, TIMEOUT)
    client.reset()  # closes the episode file
    assert is_complete(path)
    with EpisodeReader(path) as reader:
        topics = reader.topics()
        for topic in OUTPUTS:
            assert topics[topic].message_count == 16, topic  # step 0 + one chunk
        assert topics['/droid/action'].message_count == 15
        assert reader.metadata.model_name == 'tiny'
        assert reader.metadata.instruction == 'pick up the cup'
        assert reader.metadata.extra['random_weights'] == 'true'
        assert reader.metadata.outcome == 'unlabelled'
        schema = reader.schema_text(IMAGE_TOPICS[1])
        stored = {m.log_time_ns: m.data for m in reader.raw_messages(IMAGE_TOPICS[1])}
        states = reader.joint_states()
    received = client.since(mark, IMAGE_TOPICS[1])[7]
    canonical = CdrSizer('sensor_msgs/msg/Image', schema).canonical(serialize_message(received))
    assert stored[conversions.stamp_to_ns(received.header.stamp)] == canonical
    published = [conversions.stamp_to_ns(state.header.stamp)
                 for state in client.since(mark, '/joint_states')[:15]]
    assert states.stamps_ns[1:].tolist() == published


@pytest.mark.ros
def test_the_documented_example_client_drives_the_node(graph, tmp_path):
    example = re.search(r'## Example client\n\n```python\n(.*?)```', NODE_DOC.read_text(),
                        flags=re.DOTALL).group(1)
    script = tmp_path / 'example_client.py'
    script.write_text(example)
    result = subprocess.run([sys.executable, str(script)], env=graph.env, capture_output=True,
                            text=True, timeout=TIMEOUT)
    assert result.returncode == 0, result.stdout + result.stderr
    lines = [line for line in result.stdout.splitlines() if line.startswith('sim time')]
    assert len(lines) == 3 and lines[-1].endswith(f'{VIEW_SHAPE[1]}x{VIEW_SHAPE[0]} rgb8')


# ---------------------------------------------------------------- fresh processes

@pytest.mark.ros
@pytest.mark.parametrize('parameters, message', [
    ({'model': 'no_such_model'}, "unknown model 'no_such_model'"),
    ({'model': '/nonexistent/checkpoint'}, 'no checkpoint folder at'),
    ({'image_encoding': 'yuv422'}, 'parameter image_encoding must be one of'),
])
def test_a_node_that_cannot_start_says_why_and_exits_non_zero(ros_env, tmp_path,
                                                              parameters, message):
    node = NodeProcess(ros_env, tmp_path / 'node.log', dict(FAST_NODE_PARAMETERS, **parameters))
    code = node.wait(timeout=TIMEOUT)
    assert code != 0
    assert message in node.log() and 'cannot start' in node.log()


def _write_start_episode(path: Path, joints, colours):
    """Write an MCAP episode with one image per view and one joint state."""
    with EpisodeWriter(path, {'model_name': 'test', 'instruction': 'from the bag'}) as writer:
        writer.register_default_topics()
        for topic, colour in zip(IMAGE_TOPICS, colours):
            image = conversions.image_message(np.full((16, 24, 3), colour, np.uint8), 'rgb8',
                                              0, 'cam')
            writer.write(topic, serialize_message(image), 0)
        state = conversions.joint_state_message(
            list(ARM_JOINTS) + ['fr3_finger_joint'], list(joints) + [0.0], [0.0] * 8, 0)
        writer.write('/joint_states', serialize_message(state), 0)


@pytest.mark.ros
def test_params_files_zed_preset_pacing_episode_limit_and_sigterm(ros_env, tmp_path):
    start = tmp_path / 'start.mcap'
    joints = [0.1, -0.5, 0.0, -2.0, 0.0, 1.8, 0.3]
    _write_start_episode(start, joints, colours=((200, 0, 0), (0, 200, 0), (0, 0, 200)))
    record = tmp_path / 'recordings'
    checkpoint = save_checkpoint(CtrlWorldModel.from_config('tiny'), tmp_path / 'checkpoint')
    # The default adapter (impedance_history, from the params file): the second chunk is
    # given the first one's commands and joints.
    node = NodeProcess(ros_env, tmp_path / 'node.log', {
        'model': str(checkpoint), 'steps': 1, 'torch_threads': 1,
        'output_height': 32, 'output_width': 48,
        'realtime_pacing': True, 'max_episode_steps': 20, 'record_folder': str(record),
        'initial_observation': str(start)}, params_files=(NODE_YAML, ZED_YAML),
        remaps={'/gripper_controller/commands': '/robot/gripper'})
    zed = TOPIC_PRESETS['zed']
    images = [zed[f'{view}_image_topic'] for view in ('exterior_1', 'exterior_2', 'wrist')]
    infos = [camera_info_sibling(topic) for topic in images]
    context = init_context(ros_env)
    client = WorldModelClient(context, 'zed_test_client', image_topics=images,
                              info_topics=infos)
    try:
        client.wait_for_node(timeout=TIMEOUT, remapped=['/gripper_controller/commands'])
        client.reset()
        step0 = client.topics[images[0]].messages[-1]
        assert (step0.encoding, step0.height, step0.width, step0.step) == (
            'bgra8', 32, 48, 48 * 4)
        rgb = conversions.image_to_rgb(step0)
        assert np.all(np.abs(rgb.astype(int) - (200, 0, 0)) <= 2)  # the bag's first image
        assert np.allclose(client.topics['/joint_states'].messages[-1].position[:7], joints)
        logs = client.log_count()
        mark = client.mark()
        client.send(client.action, np.zeros((30, 8)))
        client.wait_for_new(mark, 20, TIMEOUT, topics=['/joint_states', images[0]])
        client.wait_for_log('reached max_episode_steps=20', TIMEOUT, start=logs)
        arrivals = client.topics['/joint_states'].wall_times[mark['/joint_states']:]
        assert arrivals[14] - arrivals[0] >= 0.8  # 15 steps paced at 15 Hz, wall clock
        gripper = client.node.create_publisher(Float64MultiArray, '/robot/gripper',
                                               reliable(10))
        client.wait_until(lambda: gripper.get_subscription_count() > 0, TIMEOUT, 'remap')
        gripper.publish(Float64MultiArray(data=[2.0]))  # refused: the episode is full
        client.wait_for_log('/robot/gripper refused: episode', TIMEOUT, start=logs)
        assert len(client.since(mark, '/joint_states')) == 20
    finally:
        client.close()
        rclpy.try_shutdown(context=context)
        code = node.stop(signal.SIGTERM)
    assert code == 0, node.log()
    (path,) = [p for p in record.glob('*.mcap') if _holds_steps(p, 21)]
    assert is_complete(path)
    with EpisodeReader(path) as reader:
        assert reader.topics()[images[2]].message_count == 21
        assert '/robot/gripper' in reader.topics()  # recorded under its remapped name
        assert reader.metadata.instruction == 'from the bag'
        assert reader.metadata.checkpoint_hash.startswith('sha256:')
        assert reader.metadata.extra['random_weights'] == 'false'
        assert reader.metadata.extra['adapter'] == 'impedance_history'
    assert 'UNTRAINED' not in node.log()


def _holds_steps(path: Path, count: int) -> bool:
    with EpisodeReader(path) as reader:
        return reader.topics()['/joint_states'].message_count == count


@pytest.mark.ros
def test_the_demo_drives_records_and_exports_an_episode(ros_env, tmp_path):
    result = subprocess.run(
        [sys.executable, '-m', 'ctrl_world_ros.ros.demo', '--model', 'tiny', '--steps', '1',
         '--chunks', '2', '--torch-threads', '1', '--adapter', 'naive',
         '--record-folder', str(tmp_path / 'recordings')],
        env=ros_env, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    paths = dict(re.findall(r'^(episode|video|contact sheet): (.+)$', result.stdout,
                            flags=re.MULTILINE))
    assert set(paths) == {'episode', 'video', 'contact sheet'}, result.stdout
    for path in paths.values():
        assert Path(path).is_file() and Path(path).stat().st_size > 0
    with EpisodeReader(paths['episode']) as reader:
        assert reader.topics()['/joint_states'].message_count == 31
    assert 'RANDOM' in result.stdout + result.stderr
