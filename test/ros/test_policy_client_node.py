"""The policy client node as a real process, driving the package's robots as real processes.

One simulator node (48x64 views) serves the tests that drive the simulator; the
world-model test, the start-up failures and the no-robot case start fresh processes. The
client process is always started with the same parameters for either robot; only a
remapping rule switches it (the simulator's reset service). A listener in the test
process records what the client publishes and what the robot answers.
"""

from dataclasses import dataclass
import json
from pathlib import Path
import re
import signal
import subprocess
import sys
import threading
import time
from typing import Callable, Dict, List

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
import yaml

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.policies.base import CameraCalibration
from ctrl_world_ros.robot.description import DROID_RESET_POSE
from ctrl_world_ros.ros.conversions import stamp_to_ns
from ctrl_world_ros.ros.policy_client_config import (
    load_calibration_file, PolicyClientConfig, save_calibration_file)

from .world_model_harness import (
    ARM_JOINTS, FAST_NODE_PARAMETERS, init_context, loopback_env, NodeProcess,
    parameter_arguments, STEP_NS)

HERE = Path(__file__).resolve().parent
REPO_ROOT = HERE.parents[1]
NODE_YAML = REPO_ROOT / 'config' / 'policy_client_node.yaml'
NODE_DOC = REPO_ROOT / 'msg_docs' / 'policy_client_node.md'
CLIENT_MODULE = 'ctrl_world_ros.ros.policy_client_node'
SIM_MODULE = 'ctrl_world_ros.ros.sim_robot_node'
WORLD_MODULE = 'ctrl_world_ros.ros.world_model_node'
STATUS_TOPIC = '/policy_client_node/status'
TO_SIM = {'/world_model_node/reset': '/sim_robot_node/reset'}
"""The one remapping rule that points the client at the simulator node."""
SIZE = (48, 64)
TIMEOUT = 60.0
TARGET = np.array([0.3, -0.4, 0.2, -2.2, 0.1, 2.0, 0.3])
"""Target joints of the joint-space policy, rad (0.2 to 0.35 rad from the DROID reset pose)."""
CLIENT = {'policy': 'joints:' + ','.join(f'{q:g}' for q in TARGET) + '@30',
          'max_steps': 60, 'use_sim_time': True, 'instruction_wait_s': 1.0,
          'timeout_s': TIMEOUT}
"""The client driving either robot: chunk mode, 60 steps = 4 chunks, sim time."""


# ---------------------------------------------------------------- plain checks (no graph)

def test_the_yaml_and_the_doc_match_the_config():
    names = set(PolicyClientConfig.parameter_names())
    assert NODE_YAML.read_text() == PolicyClientConfig.parameters_yaml(), (
        'config/policy_client_node.yaml is out of date: write parameters_yaml() to it')
    loaded = yaml.safe_load(NODE_YAML.read_text())['policy_client_node']['ros__parameters']
    assert loaded == PolicyClientConfig.parameter_defaults()
    doc = NODE_DOC.read_text()
    assert PolicyClientConfig.parameters_markdown() in doc, 'the parameter table is out of date'
    section = doc.split('\n## Parameters', 1)[1].split('\n## ', 1)[0]
    documented = set(re.findall(r'^\| `([a-z0-9_]+)` \|', section, flags=re.MULTILINE))
    assert documented == names, (sorted(names - documented), sorted(documented - names))


@pytest.mark.parametrize('changes, quoted', [
    ({'mode': 'chunks'}, "did you mean 'chunk'"),
    ({'views': ['exterior_1', 'top']}, "('exterior_1', 'top')"),
    ({'views': ['wrist', 'wrist']}, "('wrist', 'wrist')"),
    ({'max_steps': -1}, '-1'),
    ({'chunk_points': 0}, '0'),
    ({'sync_tolerance_s': 0}, '0.0'),
    ({'timeout_s': -2}, '-2.0'),
    ({'policy': ' '}, "' '"),
    ({'publish_instruction': True}, "''"),
    ({'reset_service': ''}, "''"),
    ({'action_chunk_topic': '/a b'}, "'/a b'"),
    ({'image_reliability': 'best-effort'}, "did you mean 'best_effort'"),
    ({'exit_when_done': 1}, '1'),
])
def test_bad_settings_are_refused_quoting_the_value(changes, quoted):
    with pytest.raises(ValueError, match=re.escape(quoted)):
        PolicyClientConfig(**changes)


def test_settings_coerce_ros_types_and_resolve_topics():
    config = PolicyClientConfig.from_parameters({'timeout_s': 5, 'views': b'',
                                                'reset_robot': False, 'reset_service': ''})
    assert config.timeout_s == 5.0 and config.views == () and config.topics().images == {}
    zed = PolicyClientConfig(topic_preset='zed', views=['wrist'], action_topic='/robot/act')
    topics = zed.topics()
    assert topics.images == {'wrist': '/wrist/zed_node/left/image_rect_color'}
    assert (topics.action, topics.joint_states) == ('/robot/act', '/joint_states')
    assert PolicyClientConfig(robot_model='panda').resolved_joint_prefix == 'panda_'
    with pytest.raises(ValueError, match=r"unknown policy client node parameters \['polcy'\]"):
        PolicyClientConfig.from_parameters({'polcy': 'hold'})


def _calibration(width: int = 320, height: int = 192) -> CameraCalibration:
    pose = np.eye(4)
    pose[:3, 3] = [0.1, -0.5, 0.6]
    return CameraCalibration(width=width, height=height, fx=200.0, fy=210.0,
                             cx=(width - 1) / 2, cy=(height - 1) / 2, pose=pose)


def test_calibration_files_round_trip_and_bad_ones_say_why(tmp_path):
    path = save_calibration_file(tmp_path / 'rig.json', {'exterior_1': _calibration(),
                                                         'exterior_2': _calibration(640, 360)})
    loaded = load_calibration_file(path)
    assert sorted(loaded) == ['exterior_1', 'exterior_2']
    assert loaded['exterior_2'].width == 640 and np.array_equal(loaded['exterior_1'].pose,
                                                                _calibration().pose)
    cases = {'missing.json': (None, 'cannot read the calibration file'),
             'text.json': ('not json', 'is not JSON'),
             'list.json': ([1, 2], 'must hold a JSON object'),
             'view.json': ({'exterior1': _calibration().to_dict()},
                           "unknown view 'exterior1'; did you mean 'exterior_1'?"),
             'field.json': ({'wrist': {'width': 10}}, "view 'wrist': camera calibration lacks"),
             'focal.json': ({'wrist': dict(_calibration().to_dict(), fx=-1.0)},
                            "view 'wrist': focal lengths must be positive")}
    for name, (content, message) in cases.items():
        if content is not None:
            (tmp_path / name).write_text(content if isinstance(content, str)
                                         else json.dumps(content))
        with pytest.raises(ValueError, match=re.escape(message)):
            load_calibration_file(tmp_path / name)


# ---------------------------------------------------------------- the graph

def _reliable(depth: int = 100, latched: bool = False) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


class Listener:
    """Records the robot's joint states, the client's actions and status, the instruction.

    A client process is discovered some time after it starts (seconds on a loaded
    machine), so the listener may miss its first volatile messages: the tests read the
    client's latched status while the client still runs, and count what the robot did.
    """

    TOPICS = {'/joint_states': JointState, '/droid/action': Float64MultiArray,
              STATUS_TOPIC: String, '/droid/instruction': String}

    def __init__(self, context: Context):
        """Subscribe every topic of TOPICS and spin in a thread."""
        self.node = Node('policy_client_test_listener', context=context)
        self._condition = threading.Condition()
        self.messages: Dict[str, List] = {topic: [] for topic in self.TOPICS}
        self.wall_times: Dict[str, List[float]] = {topic: [] for topic in self.TOPICS}
        for topic, msg_type in self.TOPICS.items():
            latched = topic in (STATUS_TOPIC, '/droid/instruction')
            self.node.create_subscription(
                msg_type, topic, lambda message, topic=topic: self._store(topic, message),
                _reliable(1000, latched))
        self._subscriptions = {sub.topic_name: sub for sub in self.node.subscriptions}
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def _store(self, topic: str, message) -> None:
        with self._condition:
            self.messages[topic].append(message)
            self.wall_times[topic].append(time.monotonic())
            self._condition.notify_all()

    def close(self) -> None:
        """Stop spinning and destroy the node."""
        self._executor.shutdown()
        self._thread.join(timeout=10)
        self.node.destroy_node()

    def mark(self) -> Dict[str, int]:
        """Return the message counts now (to read the messages after this point)."""
        with self._condition:
            return {topic: len(messages) for topic, messages in self.messages.items()}

    def since(self, mark: Dict[str, int], topic: str) -> List:
        """Return the messages of ``topic`` received after ``mark``."""
        with self._condition:
            return list(self.messages[topic][mark[topic]:])

    def wait_until(self, predicate: Callable[[], bool], what: Callable[[], str],
                   timeout: float = TIMEOUT) -> None:
        """Wait until ``predicate()`` holds (checked on every message) or fail."""
        deadline = time.monotonic() + timeout
        with self._condition:
            while not predicate():
                left = deadline - time.monotonic()
                assert left > 0, f'timed out waiting for {what()}'
                self._condition.wait(timeout=min(left, 0.5))

    def wait_for_robot(self) -> None:
        """Wait until the robot's /joint_states publisher is matched."""
        subscription = self._subscriptions['/joint_states']
        self.wait_until(lambda: subscription.get_publisher_count() > 0,
                        lambda: 'the robot to publish /joint_states')

    def reset(self, service: str) -> str:
        """Call a robot's reset service (which closes its episode file); return the message."""
        client = self.node.create_client(Trigger, service)
        assert client.wait_for_service(timeout_sec=TIMEOUT), service
        future = client.call_async(Trigger.Request())
        self.wait_until(future.done, lambda: f'the response of {service}')
        assert future.result().success, future.result().message
        return future.result().message

    def statuses(self, mark: Dict[str, int]) -> List[dict]:
        """Return the client statuses received after ``mark``, decoded."""
        return [json.loads(message.data) for message in self.since(mark, STATUS_TOPIC)]

    def wait_for_status(self, mark: Dict[str, int], state: str) -> dict:
        """Wait for a client status in ``state`` after ``mark``; return it."""
        def found() -> List[dict]:
            return [status for status in self.statuses(mark) if status['state'] == state]

        self.wait_until(lambda: bool(found()),
                        lambda: f'a status {state!r}; got {self.statuses(mark)[-3:]}')
        return found()[-1]


def _client(env: dict, log: Path, parameters: dict, remaps: Dict[str, str] = None
            ) -> NodeProcess:
    return NodeProcess(env, log, parameters, remaps=remaps, module=CLIENT_MODULE)


def _finish(process: NodeProcess, timeout: float = TIMEOUT) -> int:
    """Wait for a client to exit on its own; return its exit status."""
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.stop(signal.SIGKILL)
        raise AssertionError(f'the client did not exit within {timeout} s:\n{process.log()}')


def _stop(process: NodeProcess) -> None:
    """Stop a client that is still running (it must be) with SIGINT; check it exits 0."""
    assert process.process.poll() is None, process.log()
    assert process.stop(signal.SIGINT) == 0, process.log()


def _episode_states(listener: Listener, mark: Dict[str, int]) -> List[JointState]:
    """Return the joint states of the episode the client started after ``mark``.

    Every status of a started episode holds the stamp of its step 0.
    """
    listener.wait_until(lambda: any(status['episode_start_s'] is not None
                                    for status in listener.statuses(mark)),
                        lambda: 'a status of a started episode')
    start = round(listener.statuses(mark)[-1]['episode_start_s'] * 1e9) - 1000
    return [state for state in listener.since(mark, '/joint_states')
            if stamp_to_ns(state.header.stamp) >= start]


def _wait_for_episode_states(listener: Listener, mark: Dict[str, int],
                             count: int) -> List[JointState]:
    """Wait until the listener holds ``count`` states of the episode; return them all.

    The client's status can overtake the robot's last states on their way to the listener
    (two topics, two deliveries), so a count is read only once it is reached.
    """
    listener.wait_until(lambda: len(_episode_states(listener, mark)) >= count,
                        lambda: f'{count} joint states of the episode; '
                                f'got {len(_episode_states(listener, mark))}')
    return _episode_states(listener, mark)


def _recorded_chunks(client_log: str) -> List:
    """Return the /droid/action_chunk messages of the simulator episode the client reset."""
    path = re.search(r'reset: episode \d+ .*recording to (\S+\.mcap)', client_log).group(1)
    with EpisodeReader(path) as reader:
        return [item.message for item in reader.messages(['/droid/action_chunk'])]


@dataclass
class SimGraph:
    """The module's simulator node, a listener on its domain, and the domain's env."""

    node: NodeProcess
    listener: Listener
    env: dict
    folder: Path


@pytest.fixture(scope='module')
def sim(tmp_path_factory):
    """Start one simulator node (48x64 views, recording) and a listener on their domain."""
    folder = tmp_path_factory.mktemp('policy_client_sim')
    env = loopback_env(folder / 'ros_log', domain_offset=3)
    parameters = {'output_height': SIZE[0], 'output_width': SIZE[1],
                  'record_folder': str(folder / 'recordings')}
    node = NodeProcess(env, folder / 'sim.log', parameters, module=SIM_MODULE)
    context = init_context(env)
    listener = Listener(context)
    try:
        listener.wait_for_robot()
        yield SimGraph(node, listener, env, folder)
    finally:
        listener.close()
        rclpy.try_shutdown(context=context)
        code = node.stop(signal.SIGINT)
        assert code == 0, node.log()


@pytest.mark.ros
def test_chunk_mode_drives_the_simulator_to_the_target_then_stops(sim):
    mark = sim.listener.mark()
    client = _client(sim.env, sim.folder / 'chunk.log', CLIENT, remaps=TO_SIM)
    try:
        status = sim.listener.wait_for_status(mark, 'done')
        assert status['error'] is None and status['mode'] == 'chunk', status
        assert (status['steps'], status['inferences'], status['max_steps']) == (60, 4, 60)
        assert status['last_inference_ms'] >= 0 and status['mean_inference_ms'] >= 0
        instruction = sim.listener.since(mark, '/droid/instruction')[-1].data
        assert status['instruction'] == instruction and instruction  # the sim's, of the reset
        states = _wait_for_episode_states(sim.listener, mark, 61)
        time.sleep(1.0)  # the budget is spent: nothing more is sent, the robot stays still
        assert len(_episode_states(sim.listener, mark)) == len(states) == 61
        stamps = np.array([stamp_to_ns(state.header.stamp) for state in states])
        assert np.all(np.abs(np.diff(stamps) - STEP_NS) <= 1)
        first, last = (np.array(states[i].position[:7]) for i in (0, -1))
        assert np.allclose(first, DROID_RESET_POSE, atol=1e-6)
        assert np.abs(first - TARGET).max() > 0.25
        assert np.abs(last - TARGET).max() < 0.03, last - TARGET  # about 0.01 rad
    finally:
        _stop(client)  # the client stays up after the episode (exit_when_done is false)
    sim.listener.reset('/sim_robot_node/reset')  # closes the client's episode file
    chunks = _recorded_chunks(client.log())  # as the robot received them
    assert len(chunks) == 4
    for chunk in chunks:
        assert list(chunk.joint_names) == list(ARM_JOINTS) + ['gripper']
        assert len(chunk.points) == 15
        for k, point in enumerate(chunk.points, 1):
            assert stamp_to_ns(point.time_from_start) == round(k * STEP_NS)
            assert np.all(np.abs(point.velocities[:7]) <= 1.0) and point.velocities[7] == 0
            assert np.all(np.isnan(point.positions[:7]))
            assert point.positions[7] == pytest.approx(0.0, abs=1e-6)  # the gripper held open


@pytest.mark.ros
def test_stream_mode_sends_one_action_per_tick_at_15_hz(sim):
    mark = sim.listener.mark()
    parameters = {'policy': CLIENT['policy'], 'mode': 'stream', 'open_loop_horizon': 8,
                  'timeout_s': TIMEOUT, 'instruction_wait_s': 1.0}  # wall clock, no budget
    client = _client(sim.env, sim.folder / 'stream.log', parameters, remaps=TO_SIM)
    try:
        sim.listener.wait_until(lambda: len(sim.listener.since(mark, '/droid/action')) >= 30,
                                lambda: '30 actions')
        actions = sim.listener.since(mark, '/droid/action')
        arrivals = np.array(sim.listener.wall_times['/droid/action'][mark['/droid/action']:])
        status = sim.listener.statuses(mark)[-1]
        # The simulator executes them 15 at a time (it batches commands as the world model):
        # the first batch's 15 states come in one burst, where a robot that moved once per
        # received action would spread them over 14 ticks (0.93 s). On a loaded machine
        # that batch can land after the 30th action.
        states = _wait_for_episode_states(sim.listener, mark, 16)  # the first batch
        first = next(i for i, state in enumerate(sim.listener.since(mark, '/joint_states'))
                     if state is states[0])  # step 0 of the episode
        state_arrivals = sim.listener.wall_times['/joint_states'][mark['/joint_states']:]
        batch = state_arrivals[first + 1:first + 16]
    finally:
        _stop(client)
    assert len(batch) == 15 and batch[-1] - batch[0] < 0.5, np.diff(batch)
    assert all(len(action.data) == 8 for action in actions)
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
    assert 12.0 < rate < 18.0, rate
    assert status['state'] == 'running' and status['mode'] == 'stream', status
    assert status['late_ticks'] <= 0.1 * status['steps'], status
    assert status['inferences'] == -(-status['steps'] // 8)  # one per 8 actions, rounded up


@pytest.mark.ros
def test_a_python_policy_sees_calibrated_views_and_its_failure_stops_the_client(sim):
    calibration = save_calibration_file(sim.folder / 'rig.json',
                                        {'exterior_1': _calibration(), 'wrist': _calibration()})
    mark = sim.listener.mark()
    arguments = parameter_arguments({'calibration_file': str(calibration),
                                     'exit_when_done': True, 'use_sim_time': True,
                                     'instruction_wait_s': 1.0, 'timeout_s': TIMEOUT})
    command = [sys.executable, str(HERE / 'failing_policy_client.py'), '--ros-args',
               *arguments, '-r', '/world_model_node/reset:=/sim_robot_node/reset']
    result = subprocess.run(command, env=sim.env, capture_output=True, text=True,
                            timeout=TIMEOUT + 30)
    output = result.stdout + result.stderr
    assert result.returncode == 1, output  # exit_when_done: the episode failed
    (line,) = [line for line in result.stdout.splitlines() if line.startswith('OBSERVATION ')]
    seen = json.loads(line.split(' ', 1)[1])
    views = ('exterior_1', 'exterior_2', 'wrist')
    assert seen['images'] == {view: [*SIZE, 3] for view in views}
    assert seen['calibrated'] == ['exterior_1', 'wrist'] and seen['step'] == 0
    assert seen['exterior_1'] == [64, 48, pytest.approx(40.0), pytest.approx(31.5)]
    assert np.allclose(seen['joints'], DROID_RESET_POSE, atol=1e-6)
    assert seen['gripper'] == pytest.approx(0.0, abs=1e-6)
    assert seen['instruction'] == sim.listener.since(mark, '/droid/instruction')[-1].data
    assert ('the policy ReportThenFailPolicy (given in Python) failed at step 15: '
            'RuntimeError: this policy fails on purpose') in output
    assert 'raise RuntimeError(FAILURE)' in output  # the policy's traceback is logged
    # Step 0 and the one chunk before the failure, nothing after it.
    start = round(float(re.search(r'episode started at ([0-9.]+) s', output).group(1)) * 1e9)

    def states() -> List[JointState]:
        return [state for state in sim.listener.since(mark, '/joint_states')
                if stamp_to_ns(state.header.stamp) >= start - 1000]

    sim.listener.wait_until(lambda: len(states()) >= 16, lambda: f'16 states; got {states()}')
    time.sleep(1.0)  # and no more come
    assert len(states()) == 16


@pytest.mark.ros
def test_the_same_client_drives_the_world_model_by_remapping_only(ros_env, tmp_path):
    record = tmp_path / 'recordings'
    world = NodeProcess(ros_env, tmp_path / 'world.log',
                        dict(FAST_NODE_PARAMETERS, adapter='tracking', record_folder=str(record)),
                        module=WORLD_MODULE)
    context = init_context(ros_env)
    listener = Listener(context)
    try:
        listener.wait_for_robot()
        mark = listener.mark()
        client = _client(ros_env, tmp_path / 'client.log', CLIENT)  # its default names
        try:
            status = listener.wait_for_status(mark, 'done')
            _wait_for_episode_states(listener, mark, 61)
            time.sleep(0.5)  # and no more come
            states = _episode_states(listener, mark)
        finally:
            _stop(client)
        assert (status['steps'], status['inferences']) == (60, 4), status
        assert status['instruction'] == ''  # nobody published one
        assert len(states) == 61
        errors = [np.abs(np.array(state.position[:7]) - TARGET).max() for state in states]
        # At the end of the policy's 30-step ramp the imagined arm is 2x closer (the
        # 'tracking' adapter's response differs per joint; test_registry.py checks that
        # the policy stays bounded near the target there).
        assert errors[0] > 0.25 and errors[30] < 0.5 * errors[0], errors[::15]

        # The client tells the world model the instruction of the episode it starts.
        mark = listener.mark()
        holder = _client(ros_env, tmp_path / 'holder.log', {
            'policy': 'hold', 'max_steps': 15, 'use_sim_time': True, 'timeout_s': TIMEOUT,
            'instruction': 'stack the cups', 'publish_instruction': True})
        try:
            status = listener.wait_for_status(mark, 'done')
            _wait_for_episode_states(listener, mark, 16)
            time.sleep(0.5)  # and no more come
            held = _episode_states(listener, mark)
        finally:
            _stop(holder)
        assert status['instruction'] == 'stack the cups' and status['steps'] == 15
        assert listener.since(mark, '/droid/instruction')[-1].data == 'stack the cups'
        assert len(held) == 16
        moved = np.ptp([state.position[:7] for state in held], axis=0).max()
        assert moved < 1e-3, moved  # 'hold' holds
    finally:
        listener.close()
        rclpy.try_shutdown(context=context)
        assert world.stop(signal.SIGINT) == 0, world.log()
    path = re.search(r'reset: episode \d+ .*recording to (\S+\.mcap)', holder.log()).group(1)
    with EpisodeReader(path) as reader:  # closed when the world model stopped
        assert reader.metadata.instruction == 'stack the cups'


@pytest.mark.ros
@pytest.mark.parametrize('parameters, message', [
    ({'policy': 'joints:1,2'}, "bad policy 'joints:1,2': target must be 7 finite joint"),
    ({'policy': 'teleop'}, "unknown policy 'teleop'"),
    ({'calibration_file': '/nonexistent/rig.json'}, 'cannot read the calibration file'),
    ({'calibration_file': 'BAD_VIEW'}, "unknown view 'top'"),
    ({'mode': 'chunks'}, "did you mean 'chunk'"),
], ids=['short_target', 'unknown_kind', 'missing_calibration', 'bad_calibration', 'mode'])
def test_a_client_that_cannot_start_says_why_and_exits_non_zero(ros_env, tmp_path,
                                                                parameters, message):
    if parameters.get('calibration_file') == 'BAD_VIEW':
        path = tmp_path / 'rig.json'
        path.write_text(json.dumps({'top': _calibration().to_dict()}))
        parameters = {'calibration_file': str(path)}
    client = _client(ros_env, tmp_path / 'client.log', parameters)
    code = _finish(client, timeout=30)
    assert code == 1 and 'cannot start' in client.log() and message in client.log(), (
        client.log())


@pytest.mark.ros
def test_without_a_robot_the_client_reports_the_timeout_and_stays_up(ros_env, tmp_path):
    context = init_context(ros_env)
    listener = Listener(context)
    try:
        mark = listener.mark()
        client = _client(ros_env, tmp_path / 'client.log', {'timeout_s': 2.0})
        try:
            status = listener.wait_for_status(mark, 'error')
            client.wait_for_output('timed out after 2 s waiting for the robot')
        finally:
            _stop(client)
        assert 'timed out after 2 s waiting for the robot' in status['error'], status
        assert (status['steps'], status['inferences']) == (0, 0)
    finally:
        listener.close()
        rclpy.try_shutdown(context=context)
