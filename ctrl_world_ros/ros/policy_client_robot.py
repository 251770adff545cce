"""The robot on the ROS graph as the policy client's episode environment.

The policy client node (``ros/policy_client_node.py``) builds one :class:`RobotLink`, the
robot as its environments use it: the command publishing (``mode: chunk``: a
``JointTrajectory`` per chunk on the action chunk topic; ``mode: stream``: a
``Float64MultiArray`` per action on the action topic), the waiting for the robot's
observations (on the node's message lock, up to ``timeout_s``), the policy's observation
built from them and the clock the stream is paced to. The environments of the episode
runner (``policies/runtime.py``) drive it:

- :class:`ChunkRobot` (``mode: chunk``) sends each chunk at once and waits for the robot's
  observation of its last step;
- :class:`StreamRobot` (``mode: stream``) sends each chunk one action per 15 Hz tick of
  the node clock.

Once the node is set up, everything here runs in its worker thread. Every wait ends with
:class:`EpisodeError` after ``timeout_s``, or :class:`Stopped` once the node stops.
"""

import math
import threading
import time
from typing import Any, Callable, Mapping, Optional, Tuple

from builtin_interfaces.msg import Duration as DurationMessage
import numpy as np
from rclpy.exceptions import NotInitializedException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ctrl_world_ros.policies.base import CameraCalibration, PolicyObservation
from ctrl_world_ros.policies.runtime import Environment
from ctrl_world_ros.robot.actions import ARM_DOF, CONTROL_HZ, NS_PER_S
from ctrl_world_ros.robot.description import RobotDescription
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.observation_sync import ObservationSync, SyncedObservation
from ctrl_world_ros.ros.policy_client_config import PolicyClientConfig

STEP_NS = NS_PER_S / CONTROL_HZ
"""One control step, ns (not an integer: step k is at start + round(k * STEP_NS))."""
POLL_S = 0.05
"""Wall-clock period of the checks while waiting for the robot's graph."""


class EpisodeError(RuntimeError):
    """The episode cannot go on: the robot did not answer, or the policy failed."""


class Stopped(Exception):
    """The node is shutting down."""


class RobotLink:
    """The robot on the ROS graph as the policy client's environments see it.

    Args:
        node: the policy client node (its clock, context and logger).
        config: its settings (the command topic and ``mode``, ``timeout_s``,
            ``chunk_points``, ``sync_tolerance_s``).
        condition: the message lock, notified on every message and on shutdown.
        sync: the robot's joint states and images (read with ``condition`` held).
        stop: set when the node stops.
        report: updates the node's ``~/status`` (keyword arguments: its fields).
        start: starts the episode on the robot (waits for it, resets it); returns its
            first observation and the episode's instruction.
        description: the robot (its arm joints and finger joint).
        calibration: the camera calibration per view, given with every observation.

    """

    def __init__(self, node: Node, config: PolicyClientConfig, condition: threading.Condition,
                 sync: ObservationSync, stop: threading.Event, report: Callable[..., None],
                 start: Callable[[], Tuple[SyncedObservation, str]],
                 description: RobotDescription,
                 calibration: Mapping[str, CameraCalibration]):
        """Create the command publisher on ``node`` (see the class docstring)."""
        self.config = config
        topics = config.topics()
        commands = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        if config.mode == 'chunk':
            self.publisher = node.create_publisher(JointTrajectory, topics.action_chunk,
                                                   commands)
        else:
            self.publisher = node.create_publisher(Float64MultiArray, topics.action,
                                                   commands)
        """The command publisher."""
        self.condition = condition
        self.sync = sync
        self.report = report
        self.clock = node.get_clock()
        self.context = node.context
        self._logger = node.get_logger()
        self._stop = stop
        self._start = start
        self._arm_joints = description.joint_names
        self._finger_joint = description.gripper_joint_name
        self._calibration = calibration
        self.start_ns = 0
        """Stamp of the episode's first observation, ns (step 0)."""
        self.instruction = ''
        """The episode's instruction."""
        self._gripper_command = 0.0
        self._gripper_warned = False

    # the episode

    def begin(self) -> SyncedObservation:
        """Start the episode on the robot; return its first observation (step 0)."""
        observation, self.instruction = self._start()
        self.start_ns = observation.stamp_ns
        return observation

    def step_of(self, stamp_ns: int) -> int:
        """Return the step of a stamp (its offset from the episode's start)."""
        return int(round((stamp_ns - self.start_ns) / STEP_NS))

    def step_time_ns(self, step: int) -> int:
        """Return the stamp of a step, ns."""
        return self.start_ns + int(round(step * STEP_NS))

    # waiting

    def check_stop(self) -> None:
        """Raise Stopped once the node stops (or its context is shut down)."""
        if self._stop.is_set() or not self.context.ok():
            raise Stopped()

    def wait(self, predicate: Callable[[], Any], what: str, hint: str = '') -> Any:
        """Wait (wall clock, up to timeout_s) until ``predicate()`` is truthy; return it.

        The predicate runs with the message lock held, on every message and every
        ``POLL_S`` (graph changes have no event here).
        """
        timeout = self.config.timeout_s
        deadline = time.monotonic() + timeout if timeout else math.inf
        with self.condition:
            while True:
                self.check_stop()
                result = predicate()
                if result:
                    return result
                left = deadline - time.monotonic()
                if left <= 0:
                    raise EpisodeError(f'timed out after {timeout:g} s waiting for {what}'
                                       + (f'; {hint}' if hint else ''))
                self.condition.wait(timeout=min(left, POLL_S))

    def latest(self) -> Optional[SyncedObservation]:
        """Return the latest complete observation (None: none yet)."""
        with self.condition:
            return self.sync.latest()

    def sleep_until(self, target: Time) -> None:
        """Sleep until ``target`` on the node clock (Stopped once the node stops)."""
        try:
            self.clock.sleep_until(target, self.context)
        except NotInitializedException:
            raise Stopped() from None
        self.check_stop()

    def observation(self, synced: SyncedObservation, step: int) -> PolicyObservation:
        """Return the policy's observation of ``synced`` at ``step``.

        Without a finger joint in the joint states, the gripper position is the last
        gripper command (with one warning).
        """
        images = {view: conversions.image_to_rgb(message)
                  for view, message in synced.images.items()}
        gripper = synced.state.gripper
        if gripper is None:
            gripper = self._gripper_command
            if not self._gripper_warned:
                self._gripper_warned = True
                self._logger.warning(
                    f'the joint states have no {self._finger_joint!r}: the policy sees the '
                    f'last gripper command as the gripper position')
        return PolicyObservation(images=images, joint_position=synced.state.joint_position,
                                 gripper_position=gripper, instruction=self.instruction,
                                 step=step, calibration=self._calibration)

    # commands

    def send_chunk(self, actions: np.ndarray) -> None:
        """Publish actions [N, 8] as JointTrajectory messages of chunk_points points."""
        size = self.config.chunk_points
        names = list(self._arm_joints) + [conversions.GRIPPER_PSEUDO_JOINT]
        for first in range(0, len(actions), size):
            message = JointTrajectory(joint_names=names)
            message.header.stamp = self.clock.now().to_msg()
            for index, row in enumerate(actions[first:first + size]):
                nanoseconds = int(round((index + 1) * STEP_NS))
                message.points.append(JointTrajectoryPoint(
                    # Arm positions are not given (NaN): the velocities are the command.
                    positions=[math.nan] * ARM_DOF + [float(row[ARM_DOF])],
                    velocities=[float(v) for v in row[:ARM_DOF]] + [0.0],
                    time_from_start=DurationMessage(sec=nanoseconds // NS_PER_S,
                                                    nanosec=nanoseconds % NS_PER_S)))
            self.publisher.publish(message)
        self._gripper_command = float(actions[-1, ARM_DOF])

    def send_action(self, action: np.ndarray) -> None:
        """Publish one action [8] as a Float64MultiArray."""
        self.publisher.publish(Float64MultiArray(data=[float(v) for v in action]))
        self._gripper_command = float(action[ARM_DOF])


class RobotEnvironment(Environment):
    """The robot on the ROS graph as the runner's environment (the worker thread only).

    Its reset waits for the robot, calls its reset service and waits for the first
    observation; every wait ends with EpisodeError after timeout_s, or Stopped.
    """

    def __init__(self, robot: RobotLink):
        """Drive ``robot``."""
        self._robot = robot
        self.observed_ns = 0
        """Stamp of the latest observation given to the policy, ns."""

    def reset(self) -> str:
        """Start the episode on the robot; return its instruction."""
        self._synced = self._robot.begin()
        return self._robot.instruction

    def _observe(self, synced: SyncedObservation, step: int) -> PolicyObservation:
        self.observed_ns = synced.stamp_ns
        return self._robot.observation(synced, step)


class ChunkRobot(RobotEnvironment):
    """``mode: chunk``: each chunk is sent at once, as one ``JointTrajectory``.

    The robot's observation of the chunk's last step (stamped at the expected sim time)
    ends it; a step is a stamp's offset from the episode's start.
    """

    @property
    def steps(self) -> int:
        """Return the step of the latest observation (Stopped once the node stops)."""
        self._robot.check_stop()
        return self._robot.step_of(self._synced.stamp_ns)

    def observe(self) -> PolicyObservation:
        """Return the latest observation (the one that ended the last chunk)."""
        return self._observe(self._synced, self._robot.step_of(self._synced.stamp_ns))

    def apply(self, actions: np.ndarray) -> None:
        """Send the chunk; wait for the robot's observation of its last step."""
        robot = self._robot
        step = robot.step_of(self._synced.stamp_ns)
        robot.send_chunk(actions)
        target = step + len(actions)
        expected = robot.step_time_ns(target)
        margin = int(round(robot.config.sync_tolerance_s * NS_PER_S))
        robot.report(detail=f'waiting for the observation of step {target}')
        self._synced = robot.wait(
            lambda: robot.sync.latest(expected - margin),
            f'the observation of step {target} (stamped {expected / NS_PER_S:.6f} s, '
            f'after the chunk of {len(actions)} actions sent at step {step})',
            'did the robot refuse the chunk (see its log: chunk_steps, '
            "max_episode_steps)? chunk_points must not exceed the robot's chunk_steps")
        robot.report(steps=robot.step_of(self._synced.stamp_ns), detail='running',
                     sim_time_s=self._synced.stamp_ns / NS_PER_S)


class StreamRobot(RobotEnvironment):
    """``mode: stream``: the chunk mode's loop with each chunk paced to the node clock.

    One action per 15 Hz tick of the node clock (``use_sim_time``: sim or wall time),
    the ticks counted from the first step; a step is an action sent. The next chunk is
    inferred at the tick after the last action of a chunk, from the latest observation.
    Ticks missed (the policy or the graph too slow) are skipped and counted as late.
    """

    def reset(self) -> str:
        """Start the episode; the ticks start at the first step."""
        instruction = super().reset()
        self._clock = self._robot.clock
        self._period_ns = int(round(STEP_NS))
        self._start: Optional[Time] = None
        self._tick = 0
        self._sent = 0
        self._late = 0
        return instruction

    @property
    def steps(self) -> int:
        """Return the actions sent (Stopped once the node stops)."""
        self._robot.check_stop()
        if self._start is None:
            self._start = self._clock.now()
        return self._sent

    def _wait_for_tick(self) -> None:
        """Sleep until the current tick (the first is now)."""
        if not self._tick:
            return
        self._robot.sleep_until(Time(
            nanoseconds=self._start.nanoseconds + self._tick * self._period_ns,
            clock_type=self._clock.clock_type))

    def observe(self) -> PolicyObservation:
        """Wait for the tick; return the latest complete observation."""
        self._wait_for_tick()
        synced = self._robot.latest()
        if synced is None:
            raise EpisodeError('no complete observation to infer from (the joint '
                               'states and images stopped matching)')
        return self._observe(synced, self._sent)

    def apply(self, actions: np.ndarray) -> None:
        """Send the actions one per tick."""
        robot = self._robot
        for index, action in enumerate(actions):
            if index:
                robot.check_stop()
                self._wait_for_tick()
            robot.send_action(action)
            self._sent += 1
            now = self._clock.now().nanoseconds - self._start.nanoseconds
            next_tick = max(self._tick + 1, now // self._period_ns + 1)
            self._late += next_tick - self._tick - 1
            self._tick = next_tick
            robot.report(steps=self._sent, late_ticks=self._late)
