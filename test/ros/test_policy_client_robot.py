"""The policy client's link to the robot and its two environments, in process.

A plain node in a context of its own carries the link; its command publisher is replaced
by a recorder and the robot's observations are put straight into its ObservationSync, so
no robot runs. The node process itself is tested in ``test_policy_client_node.py``.
"""

import math
import threading
import time
from typing import Dict, List

import numpy as np
import pytest
import rclpy
from rclpy.node import Node

from ctrl_world_ros.robot.description import RobotDescription
from ctrl_world_ros.ros.conversions import GRIPPER_PSEUDO_JOINT, stamp_to_ns
from ctrl_world_ros.ros.observation_sync import ObservationSync, RobotState, SyncedObservation
from ctrl_world_ros.ros.policy_client_config import PolicyClientConfig
from ctrl_world_ros.ros.policy_client_robot import (
    ChunkRobot, EpisodeError, RobotLink, STEP_NS, Stopped, StreamRobot)

from .world_model_harness import ARM_JOINTS, init_context

START_NS = 1_000_000_000
JOINTS = np.linspace(-0.3, 0.3, 7)


class Recorder:
    """Stands in for the command publisher."""

    def __init__(self):
        self.messages: List[object] = []

    def publish(self, message) -> None:
        self.messages.append(message)


class Robot:
    """A link on a node of its own, with what it reported and sent."""

    def __init__(self, node: Node, **settings):
        self.reports: List[Dict[str, object]] = []
        self.stop = threading.Event()
        self.sync = ObservationSync((), 0)
        self.link = RobotLink(
            node, PolicyClientConfig(**settings), threading.Condition(), self.sync,
            self.stop, lambda **changes: self.reports.append(changes), self._start,
            RobotDescription(), {})
        self.sent = Recorder()
        self.link.publisher = self.sent

    def _start(self):
        return SyncedObservation(START_NS, RobotState(JOINTS, None), {}), 'pick'

    def observe_step(self, step: int) -> None:
        with self.link.condition:
            self.sync.add_state(START_NS + int(round(step * STEP_NS)),
                                RobotState(JOINTS, 0.5))


@pytest.fixture
def node(ros_env):
    context = init_context(ros_env)
    node = Node('policy_client_robot_test', context=context)
    yield node
    node.destroy_node()
    rclpy.shutdown(context=context)


def test_the_link_publishes_on_the_mode_s_topic(node):
    chunk = RobotLink(node, PolicyClientConfig(), threading.Condition(),
                      ObservationSync((), 0), threading.Event(), print, print,
                      RobotDescription(), {})
    stream = RobotLink(node, PolicyClientConfig(mode='stream'), threading.Condition(),
                       ObservationSync((), 0), threading.Event(), print, print,
                       RobotDescription(), {})
    topics = PolicyClientConfig().topics()
    assert chunk.publisher.topic_name == topics.action_chunk
    assert stream.publisher.topic_name == topics.action


def test_a_chunk_goes_out_in_messages_of_chunk_points_and_ends_at_its_last_step(node):
    robot = Robot(node, chunk_points=2, timeout_s=5.0)
    environment = ChunkRobot(robot.link)
    assert environment.reset() == 'pick' and environment.steps == 0
    first = environment.observe()
    assert first.step == 0 and first.instruction == 'pick'
    assert first.gripper_position == 0.0  # no finger joint: the last command (none yet)
    actions = np.arange(5 * 8, dtype=np.float64).reshape(5, 8) / 100
    robot.observe_step(5)
    environment.apply(actions)
    assert [len(message.points) for message in robot.sent.messages] == [2, 2, 1]
    message = robot.sent.messages[1]
    assert list(message.joint_names) == list(ARM_JOINTS) + [GRIPPER_PSEUDO_JOINT]
    for k, point in enumerate(message.points, start=1):
        assert stamp_to_ns(point.time_from_start) == round(k * STEP_NS)
        assert all(math.isnan(q) for q in point.positions[:7])
        row = actions[2 + k - 1]
        assert point.positions[7] == row[7] and list(point.velocities) == [*row[:7], 0.0]
    assert environment.steps == 5 and environment.observe().step == 5
    assert environment.observed_ns == START_NS + round(5 * STEP_NS)
    assert robot.reports[-1] == {'steps': 5, 'detail': 'running',
                                 'sim_time_s': environment.observed_ns / 1e9}


def test_a_chunk_without_its_observation_times_out_and_a_stop_ends_the_wait(node):
    robot = Robot(node, timeout_s=0.2)
    environment = ChunkRobot(robot.link)
    environment.reset()
    with pytest.raises(EpisodeError, match=r'timed out after 0\.2 s waiting for the '
                       r'observation of step 3 .*chunk_points must not exceed'):
        environment.apply(np.zeros((3, 8)))
    assert robot.reports[-1] == {'detail': 'waiting for the observation of step 3'}
    robot.stop.set()
    with pytest.raises(Stopped):
        environment.steps


def test_a_stream_sends_one_action_per_tick(node):
    robot = Robot(node, mode='stream')
    environment = StreamRobot(robot.link)
    environment.reset()
    with pytest.raises(EpisodeError, match='no complete observation'):
        environment.observe()
    robot.observe_step(0)
    assert environment.steps == 0
    observation = environment.observe()
    assert observation.step == 0 and observation.gripper_position == 0.5
    actions = np.tile(np.linspace(0.0, 0.7, 8), (3, 1))
    started = time.monotonic()
    environment.apply(actions)
    assert time.monotonic() - started >= 2 * STEP_NS / 1e9 - 0.01
    assert [list(message.data) for message in robot.sent.messages] == actions.tolist()
    assert environment.steps == 3
    assert [report['steps'] for report in robot.reports] == [1, 2, 3]
