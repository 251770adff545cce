"""What the robot nodes share: a DROID robot's ROS interface, driven one chunk at a time.

:class:`RobotNode` is the base of the world-model node and the simulator robot node, so a
client drives either the same way. It declares the node's parameters from its settings
dataclass (:class:`ctrl_world_ros.ros.node_config.RobotNodeConfig`), creates the DROID
interface (command subscriptions, observation publishers, ``/clock``, ``~/reset``), checks
every command with :class:`ctrl_world_ros.rollout.command_buffer.CommandBuffer` (wrong
lengths and NaN / Inf refused, out-of-range velocities rescaled as DROID does, each with a
warning), batches the commands into chunks, turns each chunk into the observations of its
steps in one worker thread (:class:`ctrl_world_ros.ros.job_worker.JobWorker`), publishes
every step with its sim-time stamp, advances ``/clock`` and records every episode to MCAP.

A subclass says what a chunk does to the robot: :meth:`RobotNode._prepare` (load what it
needs), :meth:`RobotNode._begin_episode` (the observation of step 0) and
:meth:`RobotNode._run_chunk` (the observations of a chunk's steps: a world model imagines
them, a simulator simulates them); it may add topics and services in
:meth:`RobotNode._create_extra_interface` and per-step messages in
:meth:`RobotNode._step_messages`. Everything the worker runs (episode starts and chunks)
runs in that one thread, one job at a time: a simulator's OpenGL context lives in the
thread that made it.

Shutdown (SIGINT / SIGTERM, through rclpy): the worker stops between two steps of the job
in progress (a world model between two sampler steps, a simulator between two control
steps; :class:`ctrl_world_ros.rollout.cancellation.PredictionCancelled`), so the chunk
being made is dropped, never published in part; the node waits at most
:data:`~ctrl_world_ros.ros.node_startup.SHUTDOWN_WAIT_S` for it, stops publishing, closes
the episode file (which then holds every message published) and exits with status 0.
Recording is on by default (``record_folder``); at start-up the unclosed files a killed node
left in the record folder are recovered (``recover_episodes``).

The node process around it (start-up, spin, exit status) is
:mod:`ctrl_world_ros.ros.node_startup`; the topics' QoS :mod:`ctrl_world_ros.ros.topic_qos`;
the observation publishers and a step's messages
:mod:`ctrl_world_ros.ros.observation_outputs`; the recording set-up (the start-up recovery,
the recorder) :func:`ctrl_world_ros.ros.episode_recorder.open_node_recorder`.
"""

from dataclasses import dataclass
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Type

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.bag.qos import output_queue_depth, QosProfile
from ctrl_world_ros.robot.actions import CONTROL_HZ, NS_PER_S, step_time_ns
from ctrl_world_ros.robot.description import gripper_to_finger, RobotDescription
from ctrl_world_ros.rollout.cancellation import PredictionCancelled
from ctrl_world_ros.rollout.command_buffer import (
    CommandBuffer, CommandBufferConfig, CommandChunk, CommandResult)
from ctrl_world_ros.rollout.episode_budget import EpisodeBudget
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.episode_recorder import (
    EpisodeRecorder, open_node_recorder, RecordedTopic)
from ctrl_world_ros.ros.job_worker import JobWorker
from ctrl_world_ros.ros.node_config import RobotNodeConfig
from ctrl_world_ros.ros.node_startup import declare_config, print_to_stderr, SHUTDOWN_WAIT_S
from ctrl_world_ros.ros.observation_outputs import Message, ObservationOutputs
from ctrl_world_ros.ros.topic_qos import command_qos, message_type_name
from ctrl_world_ros.ros.warning_throttle import WarningThrottle

POLL_PERIOD_S = 0.02
"""Wall-clock period of the timer that hands closed chunks to the worker."""
STOP_POLL_S = 0.02
"""Period at which a debug delay (``sampler_step_delay_s``...) checks for shutdown."""


@dataclass(frozen=True)
class RobotSetup:
    """What the base node needs to know of the robot a subclass prepared.

    Attributes:
        description: the arm (joint and link names).
        image_size: (height, width) of the published images, px.
        initial_gripper: gripper command used until the first gripper command of an episode.

    """

    description: RobotDescription
    image_size: Tuple[int, int]
    initial_gripper: float = 0.0


@dataclass(frozen=True)
class EpisodeStart:
    """A new episode, as a subclass began it.

    Attributes:
        first: the observation of step 0 (one row, step 0).
        metadata: the episode metadata of its recording (the base adds the episode index,
            the node name and the sim start time to ``extra``).
        summary: text inserted after 'episode N' in the reset response (e.g. the task).
        extra: what :meth:`RobotNode._step_messages` gets for step 0.

    """

    first: Any
    metadata: EpisodeMetadata
    summary: str = ''
    extra: Any = None


class RobotNode(Node):
    """Base of the robot nodes: the DROID interface around chunks of commands.

    See the module docstring. Subclasses implement :meth:`_prepare`,
    :meth:`_begin_episode` and :meth:`_run_chunk`.
    """

    CHUNK_VERB = 'run'
    """How a chunk's duration is logged: 'chunk of N steps (reason) <verb> in T s'."""

    def __init__(self, node_name: str, config_class: Type[RobotNodeConfig], **node_options):
        """Declare the parameters, prepare the robot, open the first episode.

        Raises:
            SetupError: a parameter value is invalid, or what the robot needs cannot be
                loaded (the message says which and why).

        """
        super().__init__(node_name, **node_options)
        self._worker = JobWorker(f'{self.get_name()}_worker', self._job_done,
                                 self._release_worker)
        self._recorder: Optional[EpisodeRecorder] = None
        self._stop = threading.Event()
        self._abandoned = False
        self._outputs_closed = False
        try:
            self._setup(config_class)
        except BaseException:
            self._stop_worker()
            if self._recorder is not None:
                self._recorder.close_episode()
            super().destroy_node()
            raise

    # hooks of the subclasses

    def _prepare(self, config: RobotNodeConfig) -> RobotSetup:
        """Load what the robot needs (called once, before the interface is created)."""
        raise NotImplementedError

    def _create_extra_interface(self) -> None:
        """Create the subclass's own topics and services (recorded ones with _add_output)."""

    def _begin_episode(self, episode: int) -> EpisodeStart:
        """Start episode ``episode`` (1, 2, ...) of the robot; return its step 0 (worker)."""
        raise NotImplementedError

    def _episode_started(self) -> None:
        """Act once an episode's step 0 is published (worker thread)."""

    def _run_chunk(self, chunk: CommandChunk) -> Tuple[Any, Optional[Sequence[Any]]]:
        """Return the observations of a chunk's steps and one extra per step, or None (worker).

        The observations are a ``rollout.engine.ChunkPrediction`` (steps numbered on
        from the last step published).
        """
        raise NotImplementedError

    def _step_messages(self, extra: Any, time_ns: int) -> List[Tuple[Publisher, Message]]:
        """Return the subclass's messages of one step (published before its /clock)."""
        return []

    def _camera_info(self, view: int, time_ns: int, frame_id: str) -> CameraInfo:
        """Return the camera info of view ``view`` (default: the stand-in pinhole)."""
        height, width = self._output_size
        return conversions.camera_info_message(height, width, time_ns, frame_id)

    def _episode_outcome(self) -> Optional[str]:
        """Return the outcome of the open episode for its file ('success' / 'failure'; None)."""
        return None

    def _worker_stopped(self) -> None:
        """Release what lives in the worker thread (called in it, as its last act)."""

    # shutdown, as the subclasses see it

    def _should_stop(self) -> bool:
        """Return True once the node is shutting down (a job in progress should stop)."""
        return self._stop.is_set() or not self.context.ok()

    def _hold(self, delay_s: float) -> bool:
        """Wait ``delay_s`` (a debug delay) unless shutdown comes first; return True if it came."""
        deadline = time.monotonic() + delay_s
        while not self._should_stop():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._stop.wait(min(left, STOP_POLL_S))
        return True

    @property
    def worker_abandoned(self) -> bool:
        """Return True when destroy_node gave up waiting for the worker (it is still busy)."""
        return self._abandoned

    # set-up

    def _setup(self, config_class: Type[RobotNodeConfig]) -> None:
        config = declare_config(self, config_class)
        self._config = config
        self._throttle = WarningThrottle(lambda text: self._log('warning', text))
        setup = self._prepare(config)
        self._description = setup.description
        self._output_size = tuple(setup.image_size)

        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._clock_lock = threading.Lock()
        self._buffer = CommandBuffer(CommandBufferConfig(
            chunk_steps=config.chunk_steps, timeout_s=config.chunk_timeout_s,
            max_queued_steps=config.max_queued_steps, velocity_units=config.velocity_units,
            initial_gripper=setup.initial_gripper))
        self._busy = False
        self._resetting = False
        self._refused_in_reset = 0
        self._episode = 0
        self._episode_summary = ''
        self._episode_start_ns = 0
        self._budget = EpisodeBudget(config.max_episode_steps)
        self._sim_time_ns: Optional[int] = None
        self._last_finger = 0.0

        self._create_interface()
        if config.DYNAMIC:
            self.add_on_set_parameters_callback(self._check_dynamic_parameters)
        self._worker.start()
        with self._lock:
            self._busy = True
        self._call_in_worker(self._start_episode)

    def _create_interface(self) -> None:
        config = self._config
        topics = config.topics()
        self._topics = topics
        self._outputs = ObservationOutputs(
            self, topics, output_queue_depth(config.chunk_steps), self._output_size,
            self._description, config.image_encoding, self._camera_info)
        self._extra_outputs: List[RecordedTopic] = []

        self._command_group = MutuallyExclusiveCallbackGroup()
        self._subscriptions_by_topic: Dict[str, Tuple[Any, str]] = {}
        self._inputs: Dict[str, str] = {}  # configured name -> resolved (remapped) name
        # The gripper subscription comes first: when a gripper command and a velocity are
        # both waiting, the executor takes them in this order.
        commands = command_qos()
        self._subscribe_input(Float64MultiArray, topics.gripper, self._on_gripper, commands)
        self._subscribe_input(Float64MultiArray, topics.joint_velocity, self._on_velocity,
                              commands)
        self._subscribe_input(Float64MultiArray, topics.action, self._on_action, commands)
        self._subscribe_input(JointTrajectory, topics.action_chunk, self._on_chunk, commands)
        self._create_extra_interface()
        self._reset_service = self.create_service(
            Trigger, '~/reset', self._on_reset, callback_group=MutuallyExclusiveCallbackGroup())
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(POLL_PERIOD_S, self._poll, callback_group=self._command_group,
                          clock=steady)
        if config.idle_clock_period_s > 0:
            self.create_timer(config.idle_clock_period_s, self._repeat_clock,
                              callback_group=MutuallyExclusiveCallbackGroup(), clock=steady)
        self._recorder = open_node_recorder(config, self._recorded_topics(), self.get_name(),
                                            self.get_logger())

    def _subscribe_input(self, msg_type: type, name: str, callback: Callable[[Message], None],
                         qos: QoSProfile) -> None:
        """Subscribe an input (recorded as received) in the command callback group."""
        subscription = self.create_subscription(msg_type, name, callback, qos,
                                                callback_group=self._command_group)
        recorded = ('transient_local' if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
                    else 'reliable')
        self._subscriptions_by_topic[subscription.topic_name] = (subscription, recorded)
        self._inputs[name] = subscription.topic_name

    def _add_output(self, msg_type: type, name: str, qos: QoSProfile) -> Publisher:
        """Create a publisher whose messages are recorded (call in _create_extra_interface)."""
        publisher = self.create_publisher(msg_type, name, qos)
        recorded = ('transient_local' if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
                    else QosProfile(depth=qos.depth, reliability='reliable'))
        self._extra_outputs.append(RecordedTopic(publisher.topic_name,
                                                 message_type_name(msg_type), recorded))
        return publisher

    def _recorded_topics(self) -> Tuple[RecordedTopic, ...]:
        """Return every topic of the episode files: outputs, extra outputs, then inputs."""
        recorded = self._outputs.recorded_topics() + self._extra_outputs
        for name, (subscription, qos) in self._subscriptions_by_topic.items():
            recorded.append(RecordedTopic(name, message_type_name(subscription.msg_type), qos))
        return tuple(recorded)

    def _check_dynamic_parameters(self, parameters) -> SetParametersResult:
        """Refuse a new value of a dynamic parameter that the settings would refuse."""
        changes = {p.name: p.value for p in parameters if p.name in self._config.DYNAMIC}
        try:
            if changes:
                self._live_config().with_parameters(changes)
        except ValueError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _live_config(self) -> RobotNodeConfig:
        """Return the settings with the dynamic parameters' current values."""
        return self._config.with_parameters(
            {name: self.get_parameter(name).value for name in self._config.DYNAMIC})

    # episodes

    def _close_episode_file(self) -> None:
        if self._recorder is None:
            return
        outcome = self._episode_outcome()
        summary = self._recorder.close_episode(outcome)
        if summary is not None:
            self._log('info', f'episode {self._episode} closed: {summary.path} '
                      f'({summary.message_count} messages'
                      + (f', outcome {outcome}' if outcome else '') + ')')

    def _start_episode(self) -> None:
        """Close the open episode and start the next one (in the worker thread)."""
        self._close_episode_file()
        self._episode += 1
        start = self._begin_episode(self._episode)
        if self._sim_time_ns is None:
            start_ns = int(round(self._config.sim_epoch_s * NS_PER_S))
        else:
            start_ns = step_time_ns(self._sim_time_ns, 1)
        self._episode_start_ns = start_ns
        self._episode_summary = start.summary
        self._budget.start_episode()
        first = start.first
        self._last_finger = float(gripper_to_finger(float(first.gripper_position[0])))
        if self._recorder is not None:
            extra = {'episode_index': str(self._episode),
                     'node': self.get_fully_qualified_name(), **start.metadata.extra,
                     'sim_start_ns': str(start_ns)}
            path = self._recorder.start_episode(self._episode,
                                                start.metadata.with_changes(extra=extra))
            self.get_logger().info(f'episode {self._episode} recording to {path}')
        self._publish_step(first.images[0], first.joint_position[0], first.joint_velocity[0],
                           self._last_finger, 0.0, first.pose[0], start_ns, start.extra)
        if self._recorder is not None:
            self._recorder.end_chunk()
        self._episode_started()

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response):
        with self._lock:
            if self._resetting:
                response.success = False
                response.message = 'a reset is already in progress'
                return response
            self._resetting = True
            self._refused_in_reset = 0
            discarded = self._buffer.clear()
            while self._busy and not self._stop.is_set():  # the chunk in flight finishes
                self._idle.wait(timeout=0.1)               # in the old episode
            if self._stop.is_set():
                self._resetting = False
                response.success = False
                response.message = 'the node is shutting down'
                return response
            self._busy = True
        if discarded:
            self.get_logger().warning(f'reset: discarded {discarded} buffered command steps '
                                      f'of episode {self._episode}')
        try:
            self._call_in_worker(self._start_episode)
            response.success = True
            path = self._recorder.path if self._recorder is not None else None
            response.message = (f'episode {self._episode}{self._episode_summary} started at '
                                f'sim time {self._episode_start_ns / NS_PER_S:.6f} s'
                                + (f'; recording to {path}' if path else '')
                                + f'; discarded {discarded} buffered command steps')
        except Exception as error:  # a failed reset must leave the node serving
            self.get_logger().error(f'reset failed: {error}')
            response.success = False
            response.message = f'reset failed: {error}'
        finally:
            with self._lock:
                self._resetting = False
                refused = self._refused_in_reset
        response.message += f'; refused {refused} commands that arrived during the reset'
        self.get_logger().info(response.message)
        return response

    # commands

    def _record_received(self, topic: str, message: Message) -> None:
        if self._recorder is None or self._sim_time_ns is None:
            return
        try:
            self._recorder.record(topic, message, self._sim_time_ns)
        except Exception as error:  # a recording failure must not take the node down
            self._throttle.warn(f'record {topic}', f'cannot record a message on {topic}: '
                                f'{type(error).__name__}: {error}')

    def _command(self, name: str, message: Message, add: Callable[..., CommandResult],
                 *args) -> None:
        topic = self._inputs[name]
        self._record_received(topic, message)
        with self._lock:
            if self._resetting:
                refusal = 'an episode reset is in progress'
                self._refused_in_reset += 1
            elif self._budget.full:
                refusal = (f'episode {self._episode} reached max_episode_steps='
                           f'{self._config.max_episode_steps}; call ~/reset')
            else:
                refusal = None
                result = add(*args)
        if refusal:
            self._throttle.warn(f'refused {topic} {refusal}',
                                f'command on {topic} refused: {refusal}')
            return
        for warning in result.warnings:
            self._throttle.warn(f'{topic} ' + ''.join(c for c in warning if not c.isdigit()),
                                f'{topic}: {warning}')

    def _on_velocity(self, message: Float64MultiArray) -> None:
        self._command(self._topics.joint_velocity, message, self._buffer.add_velocity,
                      conversions.float_array(message))

    def _on_gripper(self, message: Float64MultiArray) -> None:
        self._command(self._topics.gripper, message, self._buffer.add_gripper,
                      conversions.float_array(message))

    def _on_action(self, message: Float64MultiArray) -> None:
        self._command(self._topics.action, message, self._buffer.add_action,
                      conversions.float_array(message))

    def _on_chunk(self, message: JointTrajectory) -> None:
        name = self._topics.action_chunk
        try:
            velocities, gripper = conversions.trajectory_chunk(
                message, self._description.joint_names, self._description.gripper_joint_name)
        except ValueError as error:
            topic = self._inputs[name]
            self._record_received(topic, message)
            self._throttle.warn(f'{topic} bad trajectory', f'{topic}: chunk refused: {error}')
            return
        self._command(name, message, self._buffer.add_chunk, velocities, gripper)

    # the worker

    def _poll(self) -> None:
        """Hand the next closed chunk to the worker when it is idle (wall-clock timer)."""
        self._throttle.flush()
        with self._lock:
            if self._busy or self._resetting or self._stop.is_set():
                return
            chunk = self._buffer.pop_chunk()
            if chunk is None:
                return
            chunk = self._limit_to_episode(chunk)
            if chunk is None:
                return
            self._busy = True
            episode = self._episode
        self._worker.submit(lambda: self._run_and_publish(chunk, episode))

    def _limit_to_episode(self, chunk: CommandChunk) -> Optional[CommandChunk]:
        """Cut ``chunk`` to the steps left before max_episode_steps (lock held)."""
        chunk, warnings = self._budget.take(chunk, self._buffer.clear)
        for warning in warnings:
            self.get_logger().warning(f'episode {self._episode} {warning}')
        return chunk

    def _call_in_worker(self, function: Callable[[], Any]) -> Any:
        """Run ``function`` in the worker thread and return its result (busy already set)."""
        if self._stop.is_set() or not self._worker.alive:
            self._job_done()
            raise RuntimeError('the node is shutting down')
        return self._worker.call(function)

    def _job_done(self) -> None:
        """Mark the node idle once a job is over (in the worker thread, or for a refused one)."""
        with self._lock:
            self._busy = False
            self._idle.notify_all()

    def _release_worker(self) -> None:
        """Run :meth:`_worker_stopped` as the worker's last act, logging what it raises."""
        try:
            self._worker_stopped()
        except Exception as error:
            self._log('warning', f'releasing the worker: {type(error).__name__}: {error}')

    def _run_and_publish(self, chunk: CommandChunk, episode: int) -> None:
        try:
            self.get_logger().debug(f'episode {episode}: chunk of {chunk.num_steps} steps '
                                    f'({chunk.reason}) started')
            started = time.monotonic()
            try:
                steps, extras = self._run_chunk(chunk)
            except PredictionCancelled:
                self._log('warning', f'shutting down: the chunk of {chunk.num_steps} steps in '
                          'progress was stopped and is not published')
                return
            elapsed = max(time.monotonic() - started, 1e-9)
            if self._should_stop():
                self._log('warning', f'shutting down: the chunk of {chunk.num_steps} steps '
                          f'{self.CHUNK_VERB} last is not published')
                return
            self.get_logger().info(
                f'episode {episode}: chunk of {chunk.num_steps} steps ({chunk.reason}) '
                f'{self.CHUNK_VERB} in {elapsed:.2f} s '
                f'({chunk.num_steps / CONTROL_HZ / elapsed:.2f}x real time)')
            self._publish_chunk(steps, extras)
        except Exception as error:  # never let one chunk take the node down
            if self._should_stop():  # e.g. a publisher of the context a signal shut down
                self._log('warning', f'shutting down: the chunk of {chunk.num_steps} steps '
                          f'was cut short ({type(error).__name__}: {error})')
                return
            self._log('error', f'chunk of {chunk.num_steps} steps failed and was not '
                      f'published: {type(error).__name__}: {error}')

    # publication

    def _publish_chunk(self, steps: Any, extras: Optional[Sequence[Any]]) -> None:
        fingers = np.asarray(gripper_to_finger(np.asarray(steps.gripper_position)), np.float64)
        finger_rates = np.diff(np.concatenate([[self._last_finger], fingers])) * CONTROL_HZ
        self._last_finger = float(fingers[-1])
        wall_start = time.monotonic()
        for index in range(steps.num_steps):
            if self._stop.is_set() or not self.context.ok():
                return
            if self._config.realtime_pacing and index:
                delay = wall_start + index / CONTROL_HZ - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
            self._publish_step(
                steps.images[index], steps.joint_position[index], steps.joint_velocity[index],
                fingers[index], finger_rates[index], steps.pose[index],
                step_time_ns(self._episode_start_ns, int(steps.steps[index])),
                extras[index] if extras is not None else None)
        if self._recorder is not None:
            self._recorder.end_chunk()

    def _publish_step(self, views: np.ndarray, joints: np.ndarray, joint_rates: np.ndarray,
                      finger: float, finger_rate: float, pose: np.ndarray, time_ns: int,
                      extra: Any = None) -> None:
        """Publish (and record) one control step's observation, then advance /clock."""
        messages = self._outputs.step_messages(views, joints, joint_rates, finger, finger_rate,
                                               pose, time_ns)
        messages += self._step_messages(extra, time_ns)
        messages.append(self._outputs.clock_message(time_ns))
        with self._clock_lock:
            if self._outputs_closed:  # shutting down: the episode file is being closed
                return
            for publisher, message in messages:
                publisher.publish(message)
                if self._recorder is not None:
                    self._recorder.record(publisher.topic_name, message, time_ns)
            self._sim_time_ns = time_ns

    def _repeat_clock(self) -> None:
        """Repeat the current sim time on /clock (not recorded; time never goes back)."""
        with self._clock_lock:
            if self._sim_time_ns is not None and not self._stop.is_set():
                publisher, message = self._outputs.clock_message(self._sim_time_ns)
                publisher.publish(message)

    # shutdown

    def _stop_worker(self) -> None:
        """Stop the worker: its job stops at the next step; wait up to SHUTDOWN_WAIT_S."""
        self._stop.set()
        if not self._worker.stop(SHUTDOWN_WAIT_S):
            self._abandoned = True
            self._log('warning', f'the job in progress did not stop within '
                      f'{SHUTDOWN_WAIT_S:g} s; closing the episode and exiting without it')
        clock_lock = getattr(self, '_clock_lock', None)  # None when the set-up failed early
        if clock_lock is not None:
            with clock_lock:
                self._outputs_closed = True  # nothing more is published, so all is recorded

    def _log(self, level: str, text: str) -> None:
        """Log through rclpy, or to stderr once the context is shut down (no /rosout)."""
        if self.context.ok():
            # One call per level: rclpy keys its loggers by call site, and a call site that
            # logs at two severities raises ValueError.
            logger = self.get_logger()
            if level == 'info':
                logger.info(text)
            elif level == 'warning':
                logger.warning(text)
            else:
                logger.error(text)
        else:
            print_to_stderr(f'[{level.upper()}] [{self.get_name()}]: {text}')

    def destroy_node(self) -> None:
        """Stop the worker (its job stops early), close the episode file, destroy the node."""
        self._stop_worker()
        if getattr(self, '_throttle', None) is not None:
            self._throttle.flush(force=True)
        if self._recorder is not None:
            self._close_episode_file()
            self._recorder = None
        super().destroy_node()
