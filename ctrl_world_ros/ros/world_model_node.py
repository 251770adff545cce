"""The world-model node: a virtual DROID robot whose observations a video world model imagines.

Commands come in as on the real robot (joint velocities, gripper positions, DROID actions,
whole action chunks). The node batches them into chunks of ``chunk_steps`` control steps
(1 s at 15 Hz), predicts each chunk in a worker thread while the subscriptions keep
queueing commands, then publishes the chunk's camera images, joint states, flange pose and
``/clock`` with simulated timestamps (the node owns sim time: +1/15 s per step). Every
episode is recorded to MCAP. ``~/reset`` starts a new episode. See
``msg_docs/world_model_node.md`` for the interface and its timing model.
"""

from dataclasses import dataclass, replace
import queue
import sys
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import cv2
from geometry_msgs.msg import PoseStamped
import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMessage
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
import torch
from trajectory_msgs.msg import JointTrajectory
import yaml

from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.bag.qos import QosProfile
from ctrl_world_ros.robot.actions import CONTROL_HZ
from ctrl_world_ros.robot.description import gripper_to_finger
from ctrl_world_ros.rollout.command_buffer import (
    CommandBuffer, CommandBufferConfig, CommandChunk, CommandResult)
from ctrl_world_ros.rollout.engine import ChunkPrediction
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.episode_recorder import EpisodeRecorder, RecordedTopic
from ctrl_world_ros.ros.node_config import (
    parameter_choices, parameter_defaults, parameter_descriptions, VIEWS,
    WorldModelNodeConfig)
from ctrl_world_ros.ros.world_model_setup import (
    build_engine, load_initial_observation, load_world_model, robot_description, SetupError)

NODE_NAME = 'world_model_node'
POLL_PERIOD_S = 0.02
"""Wall-clock period of the timer that hands closed chunks to the prediction worker."""
WARNING_INTERVAL_S = 1.0
"""Repeats of one kind of warning within this wall-clock interval are counted, not logged."""
OUTPUT_QUEUE_MIN_DEPTH = 30
NS_PER_S = 1_000_000_000


def output_queue_depth(chunk_steps: int) -> int:
    """Return the depth of every output publisher: two chunks' worth of steps, at least 30."""
    return max(2 * chunk_steps, OUTPUT_QUEUE_MIN_DEPTH)


def step_time_ns(start_ns: int, step: int) -> int:
    """Return the sim time of control step ``step`` of an episode starting at ``start_ns``."""
    return int(start_ns) + int(round(step * NS_PER_S / CONTROL_HZ))


class WarningThrottle:
    """Logs each kind of warning at most once per interval, counting the repeats.

    Nothing is lost: a repeat within the interval is counted and the count is logged with
    the next message of that kind, or by :meth:`flush` once the interval has passed.
    """

    def __init__(self, log: Callable[[str], None], interval_s: float = WARNING_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic):
        """Log through ``log``; measure intervals with ``clock`` (seconds)."""
        self._log = log
        self._interval = interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self._kinds: Dict[str, List] = {}  # kind -> [last log time, repeats, last text]

    def warn(self, kind: str, text: str) -> None:
        """Log ``text`` now, or count it if ``kind`` was logged less than an interval ago."""
        now = self._clock()
        with self._lock:
            entry = self._kinds.get(kind)
            if entry is not None and now - entry[0] < self._interval:
                entry[1] += 1
                entry[2] = text
                return
            repeats = entry[1] if entry is not None else 0
            self._kinds[kind] = [now, 0, text]
        self._log(text + (f' ({repeats} more like this in the last '
                          f'{self._interval:g} s)' if repeats else ''))

    def flush(self, force: bool = False) -> None:
        """Log the counts of repeats whose interval has passed (all of them with ``force``)."""
        now = self._clock()
        pending = []
        with self._lock:
            for entry in self._kinds.values():
                if entry[1] and (force or now - entry[0] >= self._interval):
                    pending.append((entry[1], entry[2]))
                    entry[0], entry[1] = now, 0
        for repeats, text in pending:
            self._log(f'{repeats} more like this in the last {self._interval:g} s, the latest: '
                      f'{text}')


@dataclass(frozen=True)
class _Job:
    """A chunk handed to the prediction worker."""

    chunk: CommandChunk
    episode: int


class WorldModelNode(Node):
    """Imagines a DROID robot's observations from its commands (see the module docstring)."""

    def __init__(self, **node_options):
        """Declare the parameters, load the model, open the first episode, start the worker.

        Raises:
            SetupError: a parameter value is invalid, or the model, adapter or initial
                observation cannot be loaded (the message says which and why).

        """
        super().__init__(NODE_NAME, **node_options)
        self._worker: Optional[threading.Thread] = None
        self._recorder: Optional[EpisodeRecorder] = None
        try:
            self._setup()
        except BaseException:
            self._stop_worker()
            if self._recorder is not None:
                self._recorder.close_episode()
            super().destroy_node()
            raise

    # set-up

    def _setup(self) -> None:
        config = self._read_parameters()
        self._config = config
        self._throttle = WarningThrottle(lambda text: self._log('warning', text))
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        started = time.monotonic()
        self._loaded = load_world_model(config.model, config.device, config.seed)
        self._engine = build_engine(config, self._loaded.model)
        self._description = robot_description(config)
        model_config = self._loaded.model.config
        self._view_size = (model_config.view_height, model_config.view_width)
        self._output_size = ((config.output_height, config.output_width)
                             if config.output_height else self._view_size)
        self._observation, warning = load_initial_observation(config, self._view_size,
                                                              self._description)
        if warning:
            self.get_logger().warning(warning)
        self._instruction = config.instruction or self._observation.instruction
        self.get_logger().info(
            f'world model {self._loaded.source!r} ({self._loaded.model.parameter_count():,} '
            f'parameters) on {config.device}, adapter {config.adapter!r}, views '
            f'{self._view_size[0]}x{self._view_size[1]} published at '
            f'{self._output_size[0]}x{self._output_size[1]} {config.image_encoding}; loaded in '
            f'{time.monotonic() - started:.1f} s')

        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._clock_lock = threading.Lock()
        self._stop = threading.Event()
        self._buffer = CommandBuffer(CommandBufferConfig(
            chunk_steps=config.chunk_steps, timeout_s=config.chunk_timeout_s,
            max_queued_steps=config.max_queued_steps, velocity_units=config.velocity_units,
            initial_gripper=self._observation.gripper_position))
        self._busy = False
        self._resetting = False
        self._refused_in_reset = 0
        self._episode = 0
        self._episode_start_ns = 0
        self._planned_steps = 0
        self._episode_full = False
        self._sim_time_ns: Optional[int] = None
        self._last_finger = 0.0
        self._jobs: 'queue.Queue[Optional[_Job]]' = queue.Queue()

        self._create_interface()
        self._worker = threading.Thread(target=self._work, name='world_model_predict',
                                        daemon=False)
        self._worker.start()
        self._start_episode()

    def _read_parameters(self) -> WorldModelNodeConfig:
        descriptions = parameter_descriptions()
        values = {}
        for name, default in parameter_defaults().items():
            choices = parameter_choices(name)
            descriptor = ParameterDescriptor(
                description=descriptions[name], read_only=True, dynamic_typing=True,
                additional_constraints=f'one of {list(choices)}' if choices else '')
            values[name] = self.declare_parameter(name, default, descriptor).value
        # rclpy has no public accessor for the overrides given to the node; a typo in a
        # parameter name would otherwise be ignored without a word.
        overrides = getattr(self, '_parameter_overrides', {}) or {}
        unknown = sorted(set(overrides) - set(values) - {'use_sim_time'})
        if unknown:
            self.get_logger().warning(f'ignoring unknown parameters {unknown} (see '
                                      'msg_docs/world_model_node.md for the known ones)')
        try:
            return WorldModelNodeConfig.from_parameters(values)
        except ValueError as error:
            raise SetupError(str(error)) from None

    def _create_interface(self) -> None:
        config = self._config
        topics = config.topics()
        self._topics = topics
        depth = output_queue_depth(config.chunk_steps)
        output_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)
        # Keep all: the middleware never drops a command the node has not read yet (a
        # reliable publisher of keep-last depth N can still overwrite its own unsent ones).
        command_qos = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.VOLATILE)
        latched_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._image_pubs = [self.create_publisher(Image, name, output_qos)
                            for name in topics.images]
        self._info_pubs = [self.create_publisher(CameraInfo, name, output_qos)
                           for name in topics.camera_infos]
        self._joint_pub = self.create_publisher(JointState, topics.joint_states, output_qos)
        self._pose_pub = self.create_publisher(PoseStamped, topics.cartesian_pose, output_qos)
        self._clock_pub = self.create_publisher(ClockMessage, topics.clock, output_qos)

        commands = MutuallyExclusiveCallbackGroup()
        self._command_group = commands
        # The gripper subscription comes first: when a gripper command and a velocity are
        # both waiting, the executor takes them in this order.
        subscriptions = [
            (Float64MultiArray, topics.gripper, self._on_gripper, command_qos),
            (Float64MultiArray, topics.joint_velocity, self._on_velocity, command_qos),
            (Float64MultiArray, topics.action, self._on_action, command_qos),
            (JointTrajectory, topics.action_chunk, self._on_chunk, command_qos),
            (String, topics.instruction, self._on_instruction, latched_qos),
        ]
        self._subscriptions_by_topic = {}
        self._inputs: Dict[str, str] = {}  # configured name -> resolved (remapped) name
        for msg_type, name, callback, qos in subscriptions:
            subscription = self.create_subscription(msg_type, name, callback, qos,
                                                    callback_group=commands)
            self._subscriptions_by_topic[subscription.topic_name] = subscription
            self._inputs[name] = subscription.topic_name
        self._reset_service = self.create_service(
            Trigger, '~/reset', self._on_reset, callback_group=MutuallyExclusiveCallbackGroup())
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(POLL_PERIOD_S, self._poll, callback_group=commands, clock=steady)
        if config.idle_clock_period_s > 0:
            self.create_timer(config.idle_clock_period_s, self._repeat_clock,
                              callback_group=MutuallyExclusiveCallbackGroup(), clock=steady)
        if config.record_folder:
            self._recorder = EpisodeRecorder(
                config.record_folder, self._recorded_topics(output_qos_depth=depth),
                attachments={f'{NODE_NAME}.yaml': yaml.safe_dump(
                    {NODE_NAME: {'ros__parameters': config.to_parameters()}},
                    sort_keys=False).encode()})

    def _recorded_topics(self, output_qos_depth: int) -> Tuple[RecordedTopic, ...]:
        offered = QosProfile(depth=output_qos_depth, reliability='reliable')
        outputs = [(pub.topic_name, 'sensor_msgs/msg/Image') for pub in self._image_pubs]
        outputs += [(pub.topic_name, 'sensor_msgs/msg/CameraInfo') for pub in self._info_pubs]
        outputs += [(self._joint_pub.topic_name, 'sensor_msgs/msg/JointState'),
                    (self._pose_pub.topic_name, 'geometry_msgs/msg/PoseStamped'),
                    (self._clock_pub.topic_name, 'rosgraph_msgs/msg/Clock')]
        recorded = [RecordedTopic(name, msg_type, offered) for name, msg_type in outputs]
        types = {JointTrajectory: 'trajectory_msgs/msg/JointTrajectory',
                 String: 'std_msgs/msg/String',
                 Float64MultiArray: 'std_msgs/msg/Float64MultiArray'}
        for name, subscription in self._subscriptions_by_topic.items():
            qos = 'transient_local' if subscription.msg_type is String else 'reliable'
            recorded.append(RecordedTopic(name, types[subscription.msg_type], qos))
        return tuple(recorded)

    def _log_random_weights(self) -> None:
        if self._loaded.random_weights:
            self.get_logger().error(
                f'UNTRAINED WORLD MODEL: {self._loaded.source!r} is a config name, so its '
                'weights are RANDOM and the imagined images are noise. Pass a checkpoint '
                'folder as the model parameter for real predictions.')

    # episodes

    def _start_episode(self) -> None:
        """Close the open episode and start the next one (the worker must be idle)."""
        config = self._config
        if self._recorder is not None:
            summary = self._recorder.close_episode()
            if summary is not None:
                self.get_logger().info(f'episode {self._episode} closed: {summary.path} '
                                       f'({summary.message_count} messages)')
        self._episode += 1
        seed = config.seed + self._episode - 1
        observation = replace(self._observation, instruction=self._instruction)
        state = self._engine.reset(observation, seed=seed)
        if self._sim_time_ns is None:
            start = int(round(config.sim_epoch_s * NS_PER_S))
        else:
            start = step_time_ns(self._sim_time_ns, 1)
        self._episode_start_ns = start
        self._planned_steps = 0
        self._episode_full = False
        self._last_finger = float(gripper_to_finger(state.gripper_position))
        if self._recorder is not None:
            metadata = EpisodeMetadata(
                model_name=self._loaded.name, checkpoint_hash=self._loaded.checkpoint_hash,
                seed=seed, instruction=self._instruction,
                initial_observation=observation.source,
                extra={'episode_index': str(self._episode),
                       'node': self.get_fully_qualified_name(),
                       'model_source': self._loaded.source,
                       'random_weights': str(self._loaded.random_weights).lower(),
                       'adapter': config.adapter, 'sampler_preset': config.sampler_preset,
                       'sim_start_ns': str(start)})
            path = self._recorder.start_episode(self._episode, metadata)
            self.get_logger().info(f'episode {self._episode} recording to {path}')
        self._publish_step(self._engine.image, state.joint_position, np.zeros(7),
                           self._last_finger, 0.0, state.pose, start)
        if self._recorder is not None:
            self._recorder.end_chunk()
        self._log_random_weights()

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response):
        with self._lock:
            if self._resetting:
                response.success = False
                response.message = 'a reset is already in progress'
                return response
            self._resetting = True
            self._refused_in_reset = 0
            discarded = self._buffer.clear()
            while self._busy:  # the chunk in flight finishes in the old episode
                self._idle.wait()
        if discarded:
            self.get_logger().warning(f'reset: discarded {discarded} buffered command steps '
                                      f'of episode {self._episode}')
        try:
            self._start_episode()
            response.success = True
            path = self._recorder.path if self._recorder is not None else None
            response.message = (f'episode {self._episode} started at sim time '
                                f'{self._episode_start_ns / NS_PER_S:.6f} s'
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

    def _record_received(self, topic: str, message) -> None:
        if self._recorder is None or self._sim_time_ns is None:
            return
        try:
            self._recorder.record(topic, message, self._sim_time_ns)
        except Exception as error:  # a recording failure must not take the node down
            self._throttle.warn(f'record {topic}', f'cannot record a message on {topic}: '
                                f'{type(error).__name__}: {error}')

    def _command(self, name: str, message, add: Callable[..., CommandResult], *args) -> None:
        topic = self._inputs[name]
        self._record_received(topic, message)
        with self._lock:
            if self._resetting:
                refusal = 'an episode reset is in progress'
                self._refused_in_reset += 1
            elif self._episode_full:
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

    def _on_instruction(self, message: String) -> None:
        self._record_received(self._inputs[self._topics.instruction], message)
        self._instruction = str(message.data)
        self.get_logger().info(f'instruction {self._instruction!r}: used from the next reset '
                               '(the current episode keeps its own)')

    # prediction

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
        self._jobs.put(_Job(chunk, episode))

    def _limit_to_episode(self, chunk: CommandChunk) -> Optional[CommandChunk]:
        """Cut ``chunk`` to the steps left before max_episode_steps (lock held)."""
        limit = self._config.max_episode_steps
        if not limit:
            self._planned_steps += chunk.num_steps
            return chunk
        left = limit - self._planned_steps
        if chunk.num_steps > left:
            dropped = chunk.num_steps - max(left, 0) + self._buffer.clear()
            self.get_logger().warning(
                f'episode {self._episode} reached max_episode_steps={limit}: {dropped} '
                'command steps dropped; further commands are refused until ~/reset')
            self._episode_full = True
            if left <= 0:
                return None
            chunk = CommandChunk(chunk.velocities[:left], chunk.gripper[:left], chunk.reason)
        self._planned_steps += chunk.num_steps
        if self._planned_steps >= limit and not self._episode_full:
            self._episode_full = True
            self.get_logger().warning(
                f'episode {self._episode} reached max_episode_steps={limit}: further commands '
                'are refused until ~/reset')
        return chunk

    def _work(self) -> None:
        """Predict and publish chunks until the node stops (the worker thread)."""
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                self._predict_and_publish(job)
            except Exception as error:  # never let one chunk take the node down
                self._log('error', f'chunk of {job.chunk.num_steps} steps failed and was not '
                          f'published: {type(error).__name__}: {error}')
            finally:
                with self._lock:
                    self._busy = False
                    self._idle.notify_all()

    def _predict_and_publish(self, job: _Job) -> None:
        chunk = job.chunk
        started = time.monotonic()
        prediction = self._engine.step(chunk.velocities, chunk.gripper)
        elapsed = time.monotonic() - started
        if self._stop.is_set() or not self.context.ok():
            self._log('warning', f'shutting down: the chunk of {chunk.num_steps} steps '
                      'predicted last is not published')
            return
        self.get_logger().info(
            f'episode {job.episode}: chunk of {chunk.num_steps} steps ({chunk.reason}) '
            f'predicted in {elapsed:.2f} s ({chunk.num_steps / CONTROL_HZ / elapsed:.2f}x '
            'real time)')
        self._publish_chunk(prediction)

    def _publish_chunk(self, prediction: ChunkPrediction) -> None:
        fingers = np.asarray(gripper_to_finger(prediction.gripper_position), np.float64)
        finger_rates = np.diff(np.concatenate([[self._last_finger], fingers])) * CONTROL_HZ
        self._last_finger = float(fingers[-1])
        wall_start = time.monotonic()
        for index in range(prediction.num_steps):
            if self._stop.is_set() or not self.context.ok():
                return
            if self._config.realtime_pacing and index:
                delay = wall_start + index / CONTROL_HZ - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
            self._publish_step(
                prediction.images[index], prediction.joint_position[index],
                prediction.joint_velocity[index], fingers[index], finger_rates[index],
                prediction.pose[index],
                step_time_ns(self._episode_start_ns, int(prediction.steps[index])))
        if self._recorder is not None:
            self._recorder.end_chunk()

    def _publish_step(self, views: np.ndarray, joints: np.ndarray, joint_rates: np.ndarray,
                      finger: float, finger_rate: float, pose: np.ndarray,
                      time_ns: int) -> None:
        """Publish (and record) one control step's observation, then advance /clock."""
        config = self._config
        height, width = self._output_size
        messages = []
        for view_name, view, publisher, info_publisher in zip(
                VIEWS, views, self._image_pubs, self._info_pubs):
            frame = f'{view_name}_camera_optical_frame'
            image = conversions.image_message(self._resize(view), config.image_encoding,
                                              time_ns, frame)
            messages.append((publisher, image))
            messages.append((info_publisher,
                             conversions.camera_info_message(height, width, time_ns, frame)))
        names = list(self._description.joint_names) + [self._description.gripper_joint_name]
        messages.append((self._joint_pub, conversions.joint_state_message(
            names, list(joints) + [finger], list(joint_rates) + [finger_rate], time_ns)))
        messages.append((self._pose_pub, conversions.pose_message(
            pose, time_ns, self._description.base_link)))
        messages.append((self._clock_pub, conversions.clock_message(time_ns)))
        with self._clock_lock:
            for publisher, message in messages:
                publisher.publish(message)
                if self._recorder is not None:
                    self._recorder.record(publisher.topic_name, message, time_ns)
            self._sim_time_ns = time_ns

    def _resize(self, view: np.ndarray) -> np.ndarray:
        height, width = self._output_size
        if view.shape[:2] == (height, width):
            return view
        shrink = height * width < view.shape[0] * view.shape[1]
        return cv2.resize(view, (width, height),
                          interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)

    def _repeat_clock(self) -> None:
        """Repeat the current sim time on /clock (not recorded; time never goes back)."""
        with self._clock_lock:
            if self._sim_time_ns is not None and not self._stop.is_set():
                self._clock_pub.publish(conversions.clock_message(self._sim_time_ns))

    # shutdown

    def _stop_worker(self) -> None:
        stop = getattr(self, '_stop', None)
        if stop is not None:
            stop.set()
        if self._worker is not None and self._worker.is_alive():
            self._jobs.put(None)
            self._worker.join()

    def _log(self, level: str, text: str) -> None:
        """Log through rclpy, or to stderr once the context is shut down (no /rosout)."""
        if self.context.ok():
            getattr(self.get_logger(), level)(text)
        else:
            print(f'[{level.upper()}] [{NODE_NAME}]: {text}', file=sys.stderr, flush=True)

    def destroy_node(self) -> None:
        """Stop the worker (after its chunk), close the episode file, destroy the node."""
        self._stop_worker()
        if getattr(self, '_throttle', None) is not None:
            self._throttle.flush(force=True)
        if self._recorder is not None:
            summary = self._recorder.close_episode()
            if summary is not None:
                self._log('info', f'episode {self._episode} closed: {summary.path} '
                          f'({summary.message_count} messages)')
            self._recorder = None
        super().destroy_node()


def main(args: Optional[Sequence[str]] = None) -> int:
    """Run the node until SIGINT / SIGTERM; return 0, or 1 when it cannot start."""
    rclpy.init(args=args)
    try:
        node = WorldModelNode()
    except SetupError as error:
        rclpy.logging.get_logger(NODE_NAME).fatal(f'cannot start: {error}')
        rclpy.try_shutdown()
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        rclpy.try_shutdown()
        return 0
    except Exception as error:  # anything else at start-up: say what, exit non-zero
        rclpy.logging.get_logger(NODE_NAME).fatal(
            f'cannot start: {type(error).__name__}: {error}')
        rclpy.try_shutdown()
        return 1
    executor = MultiThreadedExecutor(num_threads=3)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # rclpy raises RCLError (a RuntimeError) instead of ExternalShutdownException when
        # a signal shuts the context down while the executor builds its wait set.
        if node.context.ok():
            raise
    finally:
        node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
