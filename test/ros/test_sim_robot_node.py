"""The simulator robot node as a real process, driven by a real rclpy client.

One node (48x64 views, recording, started from the generated parameters file) serves the
tests of this module; the start-up failures and the one-client-two-robots test start fresh
processes. Messages and log lines are awaited event by event.
"""

from dataclasses import dataclass, fields
import json
from pathlib import Path
import re
import signal
import subprocess
import sys

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger
import yaml

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.recovery import is_complete
from ctrl_world_ros.robot.description import DROID_RESET_POSE
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.node_config import WorldModelNodeConfig
from ctrl_world_ros.ros.sim_robot_config import SimRobotNodeConfig
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.scripted import ScriptedExpert

from .world_model_harness import (
    ARM_JOINTS, FAST_NODE_PARAMETERS, IMAGE_TOPICS, INFO_TOPICS, init_context, loopback_env,
    NodeProcess, Received, stamps_ns, STEP_NS, WorldModelClient)

HERE = Path(__file__).resolve().parent
REPO_ROOT = HERE.parents[1]
NODE_MODULE = 'ctrl_world_ros.ros.sim_robot_node'
NODE_YAML = REPO_ROOT / 'config' / 'sim_robot_node.yaml'
NODE_DOC = REPO_ROOT / 'msg_docs' / 'sim_robot_node.md'
OUTPUTS = (*IMAGE_TOPICS, *INFO_TOPICS, '/joint_states', '/droid/cartesian_pose')
SIZE = (48, 64)  # small views keep the tests fast
SMALL = {'output_height': SIZE[0], 'output_width': SIZE[1]}
TIMEOUT = 60.0
SUCCESS_TASK, SUCCESS_SEED = 'pick_place', 1


# ---------------------------------------------------------------- plain checks (no graph)

def test_the_yaml_and_the_doc_match_the_config():
    names = set(SimRobotNodeConfig.parameter_names())
    assert NODE_YAML.read_text() == SimRobotNodeConfig.parameters_yaml(), (
        'config/sim_robot_node.yaml is out of date: write parameters_yaml() to it')
    loaded = yaml.safe_load(NODE_YAML.read_text())['sim_robot_node']['ros__parameters']
    assert loaded == SimRobotNodeConfig.parameter_defaults()
    doc = NODE_DOC.read_text()
    assert SimRobotNodeConfig.parameters_markdown() in doc, 'the parameter table is out of date'
    section = doc.split('\n## Parameters', 1)[1].split('\n## ', 1)[0]
    documented = set(re.findall(r'^\| `([a-z0-9_]+)` \|', section, flags=re.MULTILINE))
    assert documented == names, (sorted(names - documented), sorted(documented - names))


def test_the_parameters_both_nodes_have_mean_the_same():
    world = {item.name: item for item in fields(WorldModelNodeConfig)}
    sim = {item.name: item for item in fields(SimRobotNodeConfig)}
    common = set(world) & set(sim)
    assert {'chunk_steps', 'chunk_timeout_s', 'max_queued_steps', 'velocity_units',
            'image_encoding', 'record_folder', 'topic_preset'} <= common
    assert {name for name in world if name.endswith('_topic')} <= set(sim), (
        'a world-model topic the simulator has not got')
    world_defaults = WorldModelNodeConfig.parameter_defaults()
    sim_defaults = SimRobotNodeConfig.parameter_defaults()
    for name in common - {'seed', 'output_height', 'output_width'}:
        assert world_defaults[name] == sim_defaults[name], name
    assert WorldModelNodeConfig().topics() == SimRobotNodeConfig().topics()
    assert SimRobotNodeConfig(topic_preset='zed').topics() == WorldModelNodeConfig(
        topic_preset='zed').topics()


@pytest.mark.parametrize('changes, quoted', [
    ({'task': 'stak'}, "did you mean 'stack'"),
    ({'seed': -2}, '-2'),
    ({'output_height': 4}, '4'),
    ({'physics_substeps': 1}, '1'),
    ({'chunk_steps': 0}, '0'),
    ({'success_topic': 'a b'}, "'a b'"),
])
def test_bad_settings_are_refused_quoting_the_value(changes, quoted):
    with pytest.raises(ValueError, match=re.escape(quoted)):
        SimRobotNodeConfig(**changes)


def _expert_actions(task: str, seed: int) -> np.ndarray:
    """Return the scripted expert's DROID actions [N, 8] for one episode, until success."""
    with DroidSimEnv(DroidSimConfig(task=task, render=False)) as env:
        env.reset(seed=seed)
        expert = ScriptedExpert(env)
        actions = []
        for _ in range(300):
            actions.append(expert.act())
            env.step(actions[-1])
            if expert.done and env.success():
                return np.array(actions)
    raise AssertionError(f'the expert did not solve {task} seed {seed}')


# ---------------------------------------------------------------- the module's node

class SimClient(WorldModelClient):
    """The world-model test client, for the sim node: its services and latched topics."""

    def __init__(self, context: Context):
        """Create the client, the parameter client and the latched subscriptions."""
        super().__init__(context, 'sim_test_client', node_name='sim_robot_node')
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.latched = {}  # kept apart from self.topics, which wait_for_new waits on
        for msg_type, topic in ((Bool, '/sim_robot_node/success'),
                                (String, '/sim_robot_node/evaluation'),
                                (String, '/droid/instruction')):
            store = self.latched[topic] = Received()
            self.node.create_subscription(
                msg_type, topic, lambda message, store=store: self._store(store, message),
                latched)
        self.parameters = AsyncParameterClient(self.node, 'sim_robot_node')
        self.evaluate_client = self.node.create_client(Trigger, '/sim_robot_node/evaluate')

    def reset(self, timeout: float = TIMEOUT) -> Trigger.Response:
        """Call ~/reset; return once every output holds the new episode's step 0.

        A step 0 of an earlier episode that arrives late cannot pass for the new one: the
        latest message of every output must carry the start time of the response.
        """
        response = super().reset(timeout)
        seconds = re.search(r'started at sim time ([0-9.]+) s', response.message).group(1)
        start = round(float(seconds) * 1e9)

        def started() -> bool:
            return all(abs(stamps_ns(store.messages[-1:])[0] - start) < 1_000_000
                       for topic, store in self.topics.items() if topic != '/clock')

        self.wait_until(started, timeout, f'step 0 at {seconds} s on every output')
        return response

    def set_parameters(self, **values):
        """Set parameters of the node; return the SetParametersResult list."""
        assert self.parameters.wait_for_services(timeout_sec=TIMEOUT)
        future = self.parameters.set_parameters(
            [Parameter(name, value=value) for name, value in values.items()])
        self.wait_until(future.done, TIMEOUT, 'the parameters to be set')
        return future.result().results

    def evaluate(self) -> Trigger.Response:
        """Call ~/evaluate."""
        assert self.evaluate_client.wait_for_service(timeout_sec=TIMEOUT)
        future = self.evaluate_client.call_async(Trigger.Request())
        self.wait_until(future.done, TIMEOUT, 'the ~/evaluate response')
        return future.result()

    def latest(self, topic: str):
        """Return the latest message received on ``topic`` (None if none)."""
        with self._condition:
            messages = (self.latched.get(topic) or self.topics[topic]).messages
            return messages[-1] if messages else None

    def latest_evaluation(self) -> dict:
        """Return the latest ~/evaluation JSON."""
        return json.loads(self.latest('/sim_robot_node/evaluation').data)

    def wait_for_truth(self, step: int) -> dict:
        """Wait for the ~/evaluation of ``step`` of the episode of the last reset."""
        episode = int(re.match(r'episode (\d+)', self.last_reset.message).group(1))

        def arrived() -> bool:
            latest = self.latest('/sim_robot_node/evaluation')
            truth = json.loads(latest.data) if latest is not None else {}
            return (truth.get('episode'), truth.get('step')) == (episode, step)

        self.wait_until(arrived, TIMEOUT, f'the evaluation of step {step}')
        return self.latest_evaluation()


@dataclass
class Graph:
    """The module's node process, its client, recording folder, rclpy context and env."""

    node: NodeProcess
    client: SimClient
    record: Path
    context: Context
    env: dict


@pytest.fixture(scope='module')
def graph(tmp_path_factory):
    """Start one node process (from the generated parameters file) and one client."""
    folder = tmp_path_factory.mktemp('sim_robot_node')
    env = loopback_env(folder / 'ros_log', domain_offset=2)
    record = folder / 'recordings'
    node = NodeProcess(env, folder / 'node.log', dict(SMALL, record_folder=str(record)),
                       params_files=(NODE_YAML,), module=NODE_MODULE)
    context = init_context(env)
    client = SimClient(context)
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
    """Return the module's client at the start of a fresh episode of the default task."""
    assert graph.node.process.poll() is None, f'the node died:\n{graph.node.log()}'
    results = graph.client.set_parameters(task='pick_place', seed=-1)
    assert all(result.successful for result in results)
    graph.client.reset()
    return graph.client


def _recording(response) -> Path:
    return Path(re.search(r'recording to (\S+\.mcap)', response.message).group(1))


def _assert_contiguous(stamps):
    assert np.all(np.abs(np.diff(stamps) - STEP_NS) <= 1), np.diff(stamps)


@pytest.mark.ros
def test_the_interface_counts_shapes_encodings_stamps_and_clock(client):
    mark = client.mark()
    first = client.latest('/joint_states')
    assert np.allclose(first.position[:7], DROID_RESET_POSE)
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
    assert np.all(np.diff(positions[:, 0]) > 0) and positions[-1, 0] > 0.1  # the arm lags
    assert positions[-1, 7] < first.position[7]  # the gripper closes
    client.wait_until(lambda: stamps_ns(client.since(mark, '/clock')).max() >= stamps[-1],
                      TIMEOUT, '/clock at the last step')
    clocks = stamps_ns(client.since(mark, '/clock'))
    assert clocks.max() - stamps[0] == 1_000_000_000 and np.all(np.diff(clocks) >= 0)
    for topic in IMAGE_TOPICS:
        images = client.since(mark, topic)
        assert np.array_equal(stamps_ns(images), stamps[1:])
        assert {(m.encoding, m.height, m.width, m.step, len(m.data)) for m in images} == {
            ('rgb8', *SIZE, SIZE[1] * 3, SIZE[0] * SIZE[1] * 3)}
    rgb = conversions.image_to_rgb(client.since(mark, IMAGE_TOPICS[0])[-1])
    assert rgb.std() > 5  # a rendered scene, not a flat image
    info = client.since(mark, INFO_TOPICS[2])[0]
    assert (info.height, info.width, info.header.frame_id) == (
        *SIZE, 'wrist_camera_optical_frame')
    assert info.k[2] == (SIZE[1] - 1) / 2 and info.k[0] == info.k[4] > 0  # true intrinsics
    poses = client.since(mark, '/droid/cartesian_pose')
    assert poses[0].header.frame_id == 'fr3_link0'
    xyz = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in poses])
    expected = ForwardKinematics().flange_pose_numpy(positions[:, :7])[:, :3]
    assert np.allclose(xyz, expected, atol=2e-3)  # MuJoCo's flange, one substep behind
    assert client.best_effort_images.messages, 'a sensor-data subscriber got no image'
    evaluation = client.wait_for_truth(15)
    assert evaluation['stamp_ns'] == stamps[-1] and evaluation['task'] == 'pick_place'
    assert client.latest('/droid/instruction').data == evaluation['instruction']


@pytest.mark.ros
def test_reset_starts_the_task_and_seed_the_parameters_hold(client):
    results = client.set_parameters(task='stak')
    assert not results[0].successful and "did you mean 'stack'" in results[0].reason
    assert all(result.successful for result in client.set_parameters(task='stack', seed=5))
    mark = client.mark()
    response = client.reset()
    assert re.match(r'episode \d+ \(task stack, seed 5\) started', response.message)
    with DroidSimEnv(DroidSimConfig(task='stack', image_height=SIZE[0],
                                    image_width=SIZE[1])) as env:
        expected = env.reset(seed=5)
        for view, topic in zip(('exterior_1', 'exterior_2', 'wrist'), IMAGE_TOPICS):
            received = conversions.image_to_rgb(client.since(mark, topic)[0])
            difference = np.abs(received.astype(int) - expected.images[view].astype(int))
            assert difference.mean() < 1.0, view  # the same scene and cameras
    client.wait_until(lambda: client.latest('/droid/instruction').data
                      == expected.instruction, TIMEOUT, 'the episode instruction')
    evaluation = client.wait_for_truth(0)
    assert (evaluation['task'], evaluation['seed']) == ('stack', 5)
    assert all(result.successful for result in client.set_parameters(seed=-1))
    assert '(task stack, seed 6)' in client.reset().message


@pytest.mark.ros
def test_a_scripted_success_through_ros_is_a_success(client):
    actions = _expert_actions(SUCCESS_TASK, SUCCESS_SEED)
    assert all(r.successful for r in client.set_parameters(task=SUCCESS_TASK,
                                                           seed=SUCCESS_SEED))
    path = _recording(client.reset())
    assert not client.wait_for_truth(0)['success']
    assert client.latest('/sim_robot_node/success').data is False
    mark = client.mark()
    half = len(actions) // 2
    client.send(client.action, actions[:half])  # per-step DROID actions, then chunks
    # Messages on two topics have no common order: the chunks go once the actions are in.
    client.wait_for_new(mark, half, TIMEOUT, topics=['/joint_states'])
    for start in range(half, len(actions), 15):
        rows = actions[start:start + 15]
        client.send_chunk(rows[:, :7], gripper=rows[:, 7])
    client.wait_for_new(mark, len(actions), TIMEOUT, topics=['/joint_states'])
    evaluation = client.wait_for_truth(len(actions))
    assert evaluation['success'] and evaluation['instruction_followed'], evaluation
    assert client.latest('/sim_robot_node/success').data is True
    response = client.evaluate()
    assert response.success and json.loads(response.message)['step'] == len(actions)
    last = client.since(mark, '/joint_states')[-1]
    client.reset()  # closes the episode file with its outcome
    assert is_complete(path)
    with EpisodeReader(path) as reader:
        metadata = reader.metadata
        assert (metadata.outcome, metadata.labeller) == ('success', 'sim_robot_node')
        assert metadata.model_name == 'droid_sim' and metadata.seed == SUCCESS_SEED
        assert metadata.extra['task'] == SUCCESS_TASK
        assert metadata.instruction == evaluation['instruction']
        topics = reader.topics()
        assert topics['/joint_states'].message_count == len(actions) + 1
        assert topics['/droid/action'].message_count == half
        assert topics['/sim_robot_node/success'].message_count == len(actions) + 1
        states = reader.joint_states()
        assert np.array_equal(states.positions[-1], last.position[:7])


@pytest.mark.ros
def test_doing_nothing_is_not_a_success(client):
    path = _recording(client.last_reset)
    assert not client.wait_for_truth(0)['success']
    mark = client.mark()
    client.send(client.action, np.zeros((15, 8)))
    client.wait_for_new(mark, 15, TIMEOUT)
    assert not client.wait_for_truth(15)['success']
    response = client.evaluate()
    truth = json.loads(response.message)
    assert not response.success and not truth['success'] and not truth['instruction_followed']
    assert client.latest('/sim_robot_node/success').data is False
    client.reset()
    with EpisodeReader(path) as reader:
        assert reader.metadata.outcome == 'failure'
        assert reader.topics()['/joint_states'].message_count == 16


BAD_INPUTS = [
    ('velocity', [0.0] * 6, 'joint velocity must have 7 values, got 6'),
    ('action', [float('nan')] + [0.0] * 7, 'NaN or Inf'),
    ('gripper', [float('inf')], 'gripper command is inf'),
    ('chunk_too_long', None, 'chunk of 16 steps is longer than 15: refused'),
]


@pytest.mark.ros
@pytest.mark.parametrize('kind, values, warning', BAD_INPUTS,
                         ids=[kind for kind, _, _ in BAD_INPUTS])
def test_bad_input_is_refused_with_a_reason_and_the_episode_stays_whole(client, kind, values,
                                                                        warning):
    logs = client.log_count()
    mark = client.mark()
    if kind == 'chunk_too_long':
        client.send_chunk(np.zeros((16, 7)))
    else:
        client.send(getattr(client, kind), [values])
    client.wait_for_log(warning, TIMEOUT, start=logs)
    client.send(client.action, np.zeros((15, 8)))
    client.wait_for_new(mark, 15, TIMEOUT)
    states = client.since(mark, '/joint_states')
    assert len(states) == 15  # nothing of the bad command became a step
    _assert_contiguous(stamps_ns(states))


@pytest.mark.ros
def test_out_of_range_commands_are_rescaled_as_droid_does(client):
    logs = client.log_count()
    mark = client.mark()
    client.send(client.velocity, np.tile([0, 0, 0, 0, 0, 0, 4.0], (15, 1)))
    client.send(client.gripper, [[1.7]])
    client.wait_for_log('rescaled as DROID does', TIMEOUT, start=logs)
    client.wait_for_log('clipped to [0, 1]', TIMEOUT, start=logs)
    client.wait_for_new(mark, 15, TIMEOUT)
    moved = client.since(mark, '/joint_states')[-1].position[6]
    assert 0.1 < moved < 0.2 * 15  # as +1 units: the arm lags, it never moves 4x


# ---------------------------------------------------------------- fresh processes

@pytest.mark.ros
@pytest.mark.parametrize('parameters, message', [
    ({'task': 'stak'}, "did you mean 'stack'"),
    ({'calibration': '/nonexistent/calibration.json'}, 'cannot build the simulator'),
])
def test_a_node_that_cannot_start_says_why_and_exits_non_zero(ros_env, tmp_path, parameters,
                                                              message):
    node = NodeProcess(ros_env, tmp_path / 'node.log', dict(SMALL, **parameters),
                       module=NODE_MODULE)
    code = node.wait(timeout=TIMEOUT)
    assert code == 1 and message in node.log() and 'cannot start' in node.log()


def _joint_states(path: Path) -> int:
    with EpisodeReader(path) as reader:
        return reader.topics()['/joint_states'].message_count


def _drive(env: dict, remaps=()) -> dict:
    """Run the one client script (test/ros/robot_client.py); return its JSON summary."""
    command = [sys.executable, str(HERE / 'robot_client.py'), '--timeout', str(TIMEOUT)]
    if remaps:
        command += ['--ros-args'] + [item for rule in remaps for item in ('-r', rule)]
    result = subprocess.run(command, env=env, capture_output=True, text=True,
                            timeout=TIMEOUT + 30)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.ros
def test_one_client_drives_both_robots_switching_by_remapping_only(ros_env, tmp_path):
    summaries = {}
    robots = [('world_model_node', 'ctrl_world_ros.ros.world_model_node', FAST_NODE_PARAMETERS,
               ()),  # the client's own names
              ('sim_robot_node', NODE_MODULE, {},
               ('/world_model_node/reset:=/sim_robot_node/reset',))]
    for name, module, parameters, remaps in robots:
        record = tmp_path / name
        node = NodeProcess(ros_env, tmp_path / f'{name}.log',
                           dict(parameters, record_folder=str(record), **SMALL),
                           module=module)
        try:
            summaries[name] = _drive(ros_env, remaps)
        finally:
            code = node.stop(signal.SIGTERM)
        assert code == 0, node.log()
        (path,) = [p for p in record.glob('*.mcap') if _joint_states(p) == 31]
        assert is_complete(path)
    world, sim = summaries['world_model_node'], summaries['sim_robot_node']
    for summary in (world, sim):
        assert summary['states'] == 31 and summary['clock_span_ns'] == 2_000_000_000
        assert abs(summary['step_ns'][0] - STEP_NS) <= 1 >= abs(summary['step_ns'][1] - STEP_NS)
        assert set(summary['counts'].values()) == {31}
    for key in ('states', 'joint_names', 'clock_span_ns', 'images', 'counts'):
        assert world[key] == sim[key], key
    assert np.allclose(world['first_joints'], sim['first_joints'])  # the DROID reset pose
    # Both moved joint 1 then joint 2 and closed the gripper; each robot in its own way.
    for summary in (world, sim):
        moved = np.subtract(summary['last_joints'], summary['first_joints'])
        assert moved[0] > 0.05 and moved[1] < -0.05 and moved[7] < 0
    assert '(task pick_place, seed 1)' in sim['reset_message']  # its episode 2
