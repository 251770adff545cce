"""The policy client node: drives a DROID robot on the ROS graph with a policy.

It subscribes to the robot's joint states and camera images (the DROID interface of the
robot nodes, ``msg_docs/world_model_node.md``), builds a
:class:`ctrl_world_ros.policies.base.PolicyObservation` from one joint state and one
image per view of the same stamp, asks a :class:`ctrl_world_ros.policies.base.Policy`
(``policies.registry.make_policy(policy, seed)``) for a chunk of DROID actions and sends
them to the robot:

- ``mode: chunk`` (sim-time robots): the chunk is one ``/droid/action_chunk``
  ``JointTrajectory`` (the 7 arm velocities, the gripper as the ``gripper`` pseudo-joint's
  position, ``time_from_start`` k/15 s); the client then waits for the robot's observation
  of the chunk's last step (stamped at the expected sim time), so it runs exactly as fast
  as the robot: a world model slower than real time, a simulator faster.
- ``mode: stream`` (real robots, wall-clock drivers): one ``/droid/action``
  ``Float64MultiArray`` [8] per 15 Hz tick of the node clock (``use_sim_time`` picks sim or
  wall time), inferring a new chunk from the latest observation when the last one is used.

Both modes are the episode runner's loop (``policies/runtime.py``) over the robot on the
ROS graph as its environment (``ros/policy_client_robot.py``: ``ChunkRobot``;
``StreamRobot`` paces each chunk to the clock), the policy as its agent. The same node
drives the simulator node, the world-model node or a real robot driver, switched by topic
(and service) remapping only.
Its state is published as JSON on ``~/status`` (latched). Everything the episode does
runs in one worker thread; the executor only delivers messages. SIGINT / SIGTERM end the
node within about :data:`ctrl_world_ros.ros.node_startup.SHUTDOWN_WAIT_S` plus the
exit: the worker stops at its next check, and a worker still inside the policy after that
wait is left behind (the process ends with
:func:`ctrl_world_ros.ros.node_startup.exit_process`). See
``msg_docs/policy_client_node.md``.
"""

import json
import threading
import time
import traceback
from typing import Any, Callable, Dict, List, NoReturn, Optional, Sequence, Tuple

import numpy as np
import rclpy
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ctrl_world_ros.policies.base import check_action_chunk, Policy, PolicyObservation
from ctrl_world_ros.policies.registry import make_policy
from ctrl_world_ros.policies.runtime import Agent, run_episode, Stage
from ctrl_world_ros.robot.actions import NS_PER_S
from ctrl_world_ros.robot.description import finger_to_gripper, RobotDescription
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.node_config import SetupError
from ctrl_world_ros.ros.node_startup import (
    declare_config, exit_process, print_to_stderr, run_guarded, serving, SHUTDOWN_WAIT_S,
    spin_until_shutdown, start_node)
from ctrl_world_ros.ros.observation_sync import ObservationSync, RobotState, SyncedObservation
from ctrl_world_ros.ros.policy_client_config import load_calibration_file, PolicyClientConfig
from ctrl_world_ros.ros.policy_client_robot import (
    ChunkRobot, EpisodeError, POLL_S, RobotEnvironment, RobotLink, Stopped, StreamRobot)
from ctrl_world_ros.ros.topic_qos import latched_qos
from ctrl_world_ros.ros.warning_throttle import WarningThrottle

NODE_NAME = 'policy_client_node'
_START_PATTERN = 'started at sim time '
"""What the robot nodes' reset response says before the new episode's start time (s)."""


class PolicyClientNode(Node):
    """A DROID policy client on the ROS graph (see the module docstring).

    Args:
        policy: a policy object to run instead of the ``policy`` parameter's spec (for
            scripts that embed the node); the node closes it when destroyed.

    Raises:
        SetupError: a parameter value is invalid, the policy spec is malformed or its
            policy cannot be made, or the calibration file is unusable.

    """

    def __init__(self, policy: Optional[Policy] = None, **node_options):
        """Declare the parameters, make the policy, create the interface."""
        super().__init__(NODE_NAME, **node_options)
        self._policy: Optional[Policy] = None
        self._worker: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self.finished = Future()
        """Done when the episode ends: result True (done) or False (failed)."""
        try:
            self._setup(policy)
        except BaseException:
            if policy is None and self._policy is not None:
                self._policy.close()
            super().destroy_node()
            raise

    # set-up

    def _setup(self, policy: Optional[Policy]) -> None:
        config = declare_config(self, PolicyClientConfig)
        self.config: PolicyClientConfig = config
        self._calibration = {}
        if config.calibration_file:
            try:
                self._calibration = load_calibration_file(config.calibration_file)
            except ValueError as error:
                raise SetupError(str(error)) from None
            unused = sorted(set(self._calibration) - set(config.views))
            if unused:
                self.get_logger().warning(f'calibration of views {unused} is not used: they '
                                          f'are not in views {list(config.views)}')
        if policy is not None:
            self._policy = policy
            self._policy_label = f'{type(policy).__name__} (given in Python)'
        else:
            try:
                self._policy = make_policy(config.policy, config.seed)
            except ValueError as error:
                raise SetupError(f'bad policy {config.policy!r}: {error}') from None
            except Exception as error:  # e.g. a policy server that cannot be reached
                raise SetupError(f'cannot make the policy {config.policy!r}: '
                                 f'{type(error).__name__}: {error}') from None
            self._policy_label = config.policy
        description = RobotDescription(config.robot_model, config.resolved_joint_prefix)
        self._arm_joints = description.joint_names
        self._finger_joint = description.gripper_joint_name
        self._throttle = WarningThrottle(self._warn)
        self._condition = threading.Condition()
        self._sync = ObservationSync(config.views,
                                     int(round(config.sync_tolerance_s * NS_PER_S)))
        self._instructions: List[str] = []
        self._status_lock = threading.Lock()
        self._status: Dict[str, Any] = {
            'state': 'waiting', 'detail': 'starting', 'mode': config.mode,
            'policy': self._policy_label, 'instruction': None, 'steps': 0,
            'max_steps': config.max_steps, 'inferences': 0, 'last_inference_ms': None,
            'mean_inference_ms': None, 'episode_start_s': None, 'sim_time_s': None,
            'late_ticks': 0, 'error': None}
        self._create_interface(description)
        self.get_logger().info(
            f'policy {self._policy_label}, mode {config.mode}, views {list(config.views)}'
            + (f', calibrated views {sorted(self._calibration)}' if self._calibration else '')
            + f', max_steps {config.max_steps or "unlimited"}, use_sim_time '
            f'{self.get_parameter("use_sim_time").value}')
        self._publish_status()

    def _create_interface(self, description: RobotDescription) -> None:
        config = self.config
        topics = config.topics()
        self._status_pub = self.create_publisher(String, topics.status, latched_qos())
        states = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE)
        images = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=30, durability=DurabilityPolicy.VOLATILE,
            reliability=(ReliabilityPolicy.RELIABLE if config.image_reliability == 'reliable'
                         else ReliabilityPolicy.BEST_EFFORT))
        self._state_sub = self.create_subscription(
            JointState, topics.joint_states, self._on_joint_state, states)
        self._image_subs = {
            view: self.create_subscription(
                Image, name, lambda message, view=view: self._on_image(view, message), images)
            for view, name in topics.images.items()}
        self._instruction_pub = None
        if not config.instruction:
            self.create_subscription(String, topics.instruction, self._on_instruction,
                                     latched_qos())
        elif config.publish_instruction:
            self._instruction_pub = self.create_publisher(String, topics.instruction,
                                                          latched_qos())
        self._link = RobotLink(self, config, self._condition, self._sync, self._stop,
                               self._update_status, self._begin_episode, description,
                               self._calibration)  # creates the command publisher
        self._reset_client = None
        if config.reset_robot:
            self._reset_client = self.create_client(Trigger, config.reset_service)
            self._reset_name = self.resolve_service_name(config.reset_service)

    def _warn(self, text: str) -> None:
        """Log a warning through rclpy, or to stderr once the context is shut down."""
        if self.context.ok():
            self.get_logger().warning(text)
        else:
            print_to_stderr(f'[WARN] [{NODE_NAME}]: {text}')

    # inputs (executor thread)

    def _on_joint_state(self, message: JointState) -> None:
        index = {name: i for i, name in enumerate(message.name)}
        try:
            joints = np.array([message.position[index[name]] for name in self._arm_joints],
                              np.float64)
        except (KeyError, IndexError):
            self._throttle.warn('joint names', f'{self._state_sub.topic_name}: a joint state '
                                f'without the arm joints {list(self._arm_joints)} (names '
                                f'{list(message.name)}) is ignored')
            return
        gripper = None
        finger = index.get(self._finger_joint)
        if finger is not None and finger < len(message.position):
            gripper = float(finger_to_gripper(float(message.position[finger])))
        with self._condition:
            self._sync.add_state(conversions.stamp_to_ns(message.header.stamp),
                                 RobotState(joints, gripper))
            self._condition.notify_all()

    def _on_image(self, view: str, message: Image) -> None:
        with self._condition:
            self._sync.add_image(view, conversions.stamp_to_ns(message.header.stamp), message)
            self._condition.notify_all()

    def _on_instruction(self, message: String) -> None:
        with self._condition:
            self._instructions.append(message.data)
            self._condition.notify_all()

    # status

    def _update_status(self, **changes) -> None:
        with self._status_lock:
            self._status.update(changes)
        self._publish_status()

    def _publish_status(self) -> None:
        with self._status_lock:
            text = json.dumps(self._status)
        if self.context.ok():
            self._status_pub.publish(String(data=text))

    def flush_status(self, timeout_s: float = 2.0) -> None:
        """Wait until every matched subscriber acknowledged the latest status."""
        self._status_pub.wait_for_all_acked(Duration(seconds=timeout_s))

    def status(self) -> Dict[str, Any]:
        """Return a copy of the status published on ~/status."""
        with self._status_lock:
            return dict(self._status)

    # the episode (worker thread)

    def start(self) -> None:
        """Start the episode in the worker thread (call once, with the node spinning)."""
        # A daemon: a worker stuck in the policy must not keep the process alive.
        self._worker = threading.Thread(target=self._run, name=f'{NODE_NAME}_worker',
                                        daemon=True)
        self._worker.start()

    def _run(self) -> None:
        ok = False
        try:
            config = self.config
            link = self._link
            robot = ChunkRobot(link) if config.mode == 'chunk' else StreamRobot(link)
            agent = _NodeAgent(self._policy, self._policy_label, self._update_status, robot)
            run_episode(robot, [Stage(agent, config.max_steps or None)],
                        horizon=config.open_loop_horizon or None, started=self._started)
            ok = True
            steps = self.status()['steps']
            self._update_status(state='done', detail=f'episode done after {steps} steps')
            self.get_logger().info(f'episode done: {steps} steps, '
                                   f'{self.status()["inferences"]} inferences')
        except Stopped:
            return
        except EpisodeError as error:
            self._fail(str(error))
        except Exception as error:  # a bug must not end the worker without a word
            self._fail(f'{type(error).__name__}: {error}\n{traceback.format_exc()}')
        finally:
            if not self.finished.done():
                self.finished.set_result(ok)

    def _fail(self, text: str) -> None:
        if self._stop.is_set():
            return
        first_line = text.splitlines()[0] if text else text
        if self.context.ok():  # logged before the status says so: a stop then loses no line
            self.get_logger().error(f'{text} (no more actions are sent)')
        self._update_status(state='error', detail='stopped: no more actions are sent',
                            error=first_line)

    def _begin_episode(self) -> Tuple[SyncedObservation, str]:
        """Wait for the robot, reset it; return its first observation and the instruction."""
        config = self.config
        command_pub = self._link.publisher
        command_topic = command_pub.topic_name
        self._update_status(detail=f'waiting for a subscriber of {command_topic} and the '
                            'publishers of the observation topics')
        observed = [self._state_sub] + list(self._image_subs.values())
        self._link.wait(lambda: command_pub.get_subscription_count() > 0 and all(
            sub.get_publisher_count() > 0 for sub in observed),
            f'the robot: a subscriber of {command_topic} and publishers of '
            f'{[sub.topic_name for sub in observed]}',
            'is the robot running, on this ROS_DOMAIN_ID, with these topic names (remap '
            'them)?')
        with self._condition:
            after_ns = self._sync.latest_state_ns()
            instructions_seen = len(self._instructions)
        if self._instruction_pub is not None:
            self._publish_instruction()
        start_ns = self._reset_robot() if self._reset_client is not None else None
        minimum = None if after_ns is None else after_ns + 1
        if start_ns is not None:
            margin = int(round(config.sync_tolerance_s * NS_PER_S))
            minimum = max(minimum or 0, start_ns - margin)
        self._update_status(detail='waiting for the first observation')
        observation = self._link.wait(
            lambda: self._sync.latest(minimum), 'the first observation (a joint state and '
            f'an image of each of {list(config.views)} with the same stamp)',
            'the robot nodes of this package publish only when reset or commanded: keep '
            "reset_robot true (and reset_service the robot's)" if self._reset_client is None
            else 'do the robot and the cameras stamp their messages alike (sync_tolerance_s)?')
        return observation, self._episode_instruction(instructions_seen)

    def _started(self, instruction: str) -> None:
        """Report the episode running (the robot and the policy are reset)."""
        start_s = self._link.start_ns / NS_PER_S
        self._update_status(state='running', detail='running', instruction=instruction,
                            episode_start_s=start_s, sim_time_s=start_s)
        self.get_logger().info(
            f'episode started at {start_s:.6f} s'
            + (f' (instruction {instruction!r})' if instruction else ' (no instruction)'))

    def _publish_instruction(self) -> None:
        publisher = self._instruction_pub
        self._link.wait(lambda: publisher.get_subscription_count() > 0,
                        f'a subscriber of {publisher.topic_name} (publish_instruction is true)')
        publisher.publish(String(data=self.config.instruction))
        if not publisher.wait_for_all_acked(Duration(seconds=self.config.timeout_s or 3600)):
            raise EpisodeError(f'the instruction on {publisher.topic_name} was not '
                               'acknowledged')

    def _reset_robot(self) -> Optional[int]:
        """Call the reset service; return the new episode's start (ns) if it says so."""
        client, name = self._reset_client, self._reset_name  # name: remapped
        self._update_status(detail=f'waiting for {name}')
        self._link.wait(client.service_is_ready, f'the reset service {name}',
                        'set reset_service (or remap it), or reset_robot false for a robot '
                        'without one')
        self._update_status(detail=f'calling {name}')
        future = client.call_async(Trigger.Request())
        self._link.wait(future.done, f'the response of {name}')
        response = future.result()
        if response is None or not response.success:
            raise EpisodeError(f'{name} failed: '
                               f'{response.message if response else "no response"}')
        self.get_logger().info(f'{name}: {response.message}')
        text = response.message.partition(_START_PATTERN)[2].split(' ', 1)[0]
        try:
            return int(round(float(text) * NS_PER_S))
        except ValueError:
            return None

    def _episode_instruction(self, seen_before_reset: int) -> str:
        config = self.config
        if config.instruction:
            return config.instruction
        deadline = time.monotonic() + config.instruction_wait_s
        with self._condition:
            while len(self._instructions) <= seen_before_reset:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._condition.wait(timeout=min(left, POLL_S))
            fresh = len(self._instructions) > seen_before_reset
            latest = self._instructions[-1] if self._instructions else ''
        if not fresh:
            self.get_logger().warning(
                f'no instruction arrived within instruction_wait_s={config.instruction_wait_s:g}'
                ' s' + (f'; using the latest one received: {latest!r}' if latest else
                        "; the policy gets '' (set the instruction parameter)"))
        return latest

    # shutdown

    @property
    def worker_abandoned(self) -> bool:
        """Return True when destroy_node gave up waiting for the worker (still in the policy)."""
        return self._worker is not None and self._worker.is_alive()

    def destroy_node(self) -> None:
        """Stop the worker (waiting up to SHUTDOWN_WAIT_S for it), close the policy."""
        self._stop.set()
        with self._condition:
            self._condition.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=SHUTDOWN_WAIT_S)
            if self._worker.is_alive():
                print_to_stderr(f'[WARN] [{NODE_NAME}]: the worker is still in the policy after '
                                f'{SHUTDOWN_WAIT_S:g} s; exiting without it')
        if self._policy is not None:
            try:
                self._policy.close()
            except Exception as error:
                print_to_stderr(f'[WARN] [{NODE_NAME}]: closing the policy: '
                                f'{type(error).__name__}: {error}')
        self._throttle.flush(force=True)
        super().destroy_node()


class _NodeAgent(Agent):
    """The node's policy as the runner's agent, its timing reported on ~/status.

    A failure of the policy stops the episode (EpisodeError); its actions are checked and
    passed on as it gives them.
    """

    def __init__(self, policy: Policy, label: str, report: Callable[..., None],
                 robot: RobotEnvironment):
        """Run ``policy`` (named ``label``) on ``robot`` (its ``observed_ns``)."""
        self._policy = policy
        self._label = label
        self._report = report
        self._robot = robot
        self._inferences = 0
        self._inference_s = 0.0

    def reset(self, instruction: str) -> None:
        """Reset the policy (EpisodeError if it fails)."""
        try:
            self._policy.reset(instruction)
        except Exception as error:
            raise EpisodeError(f'the policy failed to reset: {type(error).__name__}: '
                               f'{error}') from None

    def act(self, observation: PolicyObservation) -> np.ndarray:
        """Return the policy's actions [N, 8] (EpisodeError if it fails)."""
        stamp_ns = self._robot.observed_ns
        started = time.monotonic()
        try:
            actions = check_action_chunk(self._policy.infer(observation),
                                         f'policy {self._label}')
        except Exception as error:
            raise EpisodeError(f'the policy {self._label} failed at step '
                               f'{observation.step}: {type(error).__name__}: {error}\n'
                               f'{traceback.format_exc()}') from None
        elapsed = time.monotonic() - started
        self._inference_s += elapsed
        self._inferences += 1
        count = self._inferences
        self._report(inferences=count, last_inference_ms=round(elapsed * 1e3, 3),
                     mean_inference_ms=round(self._inference_s / count * 1e3, 3),
                     sim_time_s=stamp_ns / NS_PER_S)
        return actions


def main(args: Optional[Sequence[str]] = None, policy: Optional[Policy] = None) -> NoReturn:
    """Run the node (see :func:`run`), then end the process with its exit status.

    The process ends here (:func:`ctrl_world_ros.ros.node_startup.exit_process`: no
    interpreter teardown, which took seconds with torch loaded, and no wait for a worker
    still inside the policy).
    """
    exit_process(run_guarded(run, args, policy))


def run(args: Optional[Sequence[str]] = None, policy: Optional[Policy] = None) -> int:
    """Run the node until the episode ends (exit_when_done) or SIGINT / SIGTERM.

    Returns 0, or 1 when it cannot start or (with exit_when_done) the episode failed.
    ``policy`` runs a policy object instead of the ``policy`` parameter's spec.
    """
    rclpy.init(args=args)
    node, executor, code = start_node(lambda: PolicyClientNode(policy), NODE_NAME,
                                      SingleThreadedExecutor)
    if node is None:
        return code
    with serving(node, executor):
        node.start()  # inside: a signal while it starts is a clean shutdown too
        if node.config.exit_when_done:
            spin_until_shutdown(executor, node.context, node.finished.done)
            if node.context.ok():  # the episode ended (not a signal)
                code = 0 if node.finished.result() else 1
                node.flush_status()  # the last status reaches its subscribers before the exit
        else:
            spin_until_shutdown(executor, node.context)
    return code


if __name__ == '__main__':
    main()
