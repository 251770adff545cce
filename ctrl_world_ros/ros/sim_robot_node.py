"""The simulator robot node: the reference MuJoCo DROID robot behind the world-model interface.

It takes the commands of a real DROID robot and publishes the observations of the
simulated one (:class:`ctrl_world_ros.sim.env.DroidSimEnv`: the calibrated arm lag,
three rendered views, tabletop tasks) on the topics, with the types, units, QoS, sim
clock and services of the world-model node, so that a client switches between the two by
topic remapping only. Like a real robot, the simulator takes one control step per
command step it receives and never moves on its own; like the world-model node, it
batches the commands into chunks of ``chunk_steps`` (the same
:class:`ctrl_world_ros.rollout.command_buffer.CommandBuffer`, same refusals and
corrections) and publishes the steps of a chunk once it is simulated, each with its
sim-time stamp (+1/15 s per step).

On top of that interface: ``~/reset`` starts an episode of the task and seed held by the
dynamic parameters ``task`` and ``seed`` (``ros2 param set`` them before the reset); the
ground truth of the task checks is published every step (``~/success``,
``~/evaluation``) and served by ``~/evaluate``; each episode's MCAP file gets the outcome
'success' or 'failure' of its last step when it is closed. SIGINT / SIGTERM stop a
chunk in progress between two control steps (``sim_step_delay_s`` makes each step wait, to
test that). See ``msg_docs/sim_robot_node.md``.
"""

from dataclasses import dataclass
import json
import os
import threading
import time
from typing import Any, Dict, List, NoReturn, Optional, Sequence, Tuple

import mujoco
import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.publisher import Publisher
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger

from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.rollout.cancellation import PredictionCancelled
from ctrl_world_ros.rollout.command_buffer import CommandChunk
from ctrl_world_ros.rollout.engine import ChunkPrediction
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.node_config import SetupError, VIEWS
from ctrl_world_ros.ros.node_startup import exit_process, run_guarded, run_node
from ctrl_world_ros.ros.robot_interface import EpisodeStart, RobotNode, RobotSetup
from ctrl_world_ros.ros.sim_robot_config import NEXT_SEED, SimRobotNodeConfig
from ctrl_world_ros.ros.topic_qos import latched_qos
from ctrl_world_ros.sim.env import DroidSimEnv, Observation

NODE_NAME = 'sim_robot_node'
SIM_MODEL_NAME = 'droid_sim'
"""``model_name`` of the simulator's episode metadata."""


@dataclass(frozen=True)
class _StepTruth:
    """The ground truth of one step, and the instruction to publish with it (step 0)."""

    evaluation: Dict[str, Any]
    instruction: Optional[str] = None


class SimRobotNode(RobotNode):
    """The reference simulator as a DROID robot on the ROS graph (see the module docstring)."""

    CHUNK_VERB = 'simulated'

    def __init__(self, **node_options):
        """Declare the parameters, build the simulator, open the first episode.

        Raises:
            SetupError: a parameter value is invalid, or the simulator cannot be built or
                cannot render (the message says which and why).

        """
        super().__init__(NODE_NAME, SimRobotNodeConfig, **node_options)

    def _prepare(self, config: SimRobotNodeConfig) -> RobotSetup:
        started = time.monotonic()
        try:
            self._env = DroidSimEnv(config.sim_config())
        except (OSError, ValueError, KeyError) as error:
            raise SetupError(f'cannot build the simulator: {error}') from None
        self._intrinsics = [self._env.intrinsics(view).matrix for view in VIEWS]
        self._truth_lock = threading.Lock()
        self._truth: Optional[Dict[str, Any]] = None
        self._seed: Optional[int] = None
        self._task = config.task
        self.get_logger().info(
            f'simulator ready (MuJoCo {mujoco.__version__}, {config.physics_substeps} physics '
            f'steps per control step, arm {config.robot_model}), views '
            f'{config.output_height}x{config.output_width} {config.image_encoding}; built in '
            f'{time.monotonic() - started:.1f} s')
        return RobotSetup(self._env.description, (config.output_height, config.output_width),
                          initial_gripper=0.0)

    def _create_extra_interface(self) -> None:
        config = self._config
        self._instruction_pub = self._add_output(String, self._topics.instruction,
                                                 latched_qos())
        self._success_pub = self._add_output(Bool, config.success_topic, latched_qos())
        self._evaluation_pub = self._add_output(String, config.evaluation_topic,
                                                latched_qos())
        self._evaluate_service = self.create_service(
            Trigger, '~/evaluate', self._on_evaluate,
            callback_group=MutuallyExclusiveCallbackGroup())

    # episodes (worker thread)

    def _begin_episode(self, episode: int) -> EpisodeStart:
        config = self._live_config()
        if config.seed != NEXT_SEED:
            seed = config.seed
        else:
            seed = 0 if self._seed is None else self._seed + 1
        try:
            observation = self._env.reset(task=config.task, seed=seed)
        except ValueError:
            raise
        except Exception as error:
            if episode > 1:
                raise
            raise SetupError(
                f'cannot start the first episode (task {config.task}, seed {seed}): '
                f'{type(error).__name__}: {error}; rendering needs an offscreen OpenGL '
                f"backend (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}; try egl or "
                'osmesa)') from None
        self._seed = seed
        self._task = config.task
        with self._truth_lock:
            self._truth = None
        first = _steps([observation])
        metadata = EpisodeMetadata(
            model_name=SIM_MODEL_NAME, seed=seed, instruction=observation.instruction,
            initial_observation=f'sim:{config.task}:seed={seed}',
            extra={'task': config.task, 'simulator': f'mujoco {mujoco.__version__}',
                   'physics_substeps': str(config.physics_substeps),
                   'robot_model': config.robot_model})
        truth = _StepTruth(self._evaluation(episode, observation), observation.instruction)
        return EpisodeStart(first, metadata, f' (task {config.task}, seed {seed})', truth)

    def _evaluation(self, episode: int, observation: Observation) -> Dict[str, Any]:
        checks = self._env.evaluate()
        return {'episode': episode, 'step': observation.step, 'task': self._task,
                'seed': self._seed, 'instruction': observation.instruction,
                'success': checks.success, 'instruction_followed': checks.instruction_followed,
                'target_moved': checks.target_moved,
                'moved_distractors': list(checks.moved_distractors)}

    def _run_chunk(self, chunk: CommandChunk) -> Tuple[ChunkPrediction, List[_StepTruth]]:
        observations, truths = [], []
        episode = self._episode
        delay = self._config.sim_step_delay_s
        for velocity, gripper in zip(chunk.velocities, chunk.gripper):
            if self._hold(delay) if delay > 0 else self._should_stop():
                raise PredictionCancelled('shutting down')
            observation = self._env.step(np.concatenate([velocity, [gripper]]))
            observations.append(observation)
            truths.append(_StepTruth(self._evaluation(episode, observation)))
        return _steps(observations), truths

    def _worker_stopped(self) -> None:
        self._env.close()  # its OpenGL context belongs to the worker thread

    # ground truth

    def _step_messages(self, extra: Optional[_StepTruth],
                       time_ns: int) -> List[Tuple[Publisher, Any]]:
        if extra is None:
            return []
        evaluation = dict(extra.evaluation, stamp_ns=time_ns)
        messages = []
        if extra.instruction is not None:
            messages.append((self._instruction_pub, String(data=extra.instruction)))
        messages.append((self._success_pub, Bool(data=bool(evaluation['success']))))
        messages.append((self._evaluation_pub, String(data=json.dumps(evaluation))))
        with self._truth_lock:
            self._truth = evaluation
        return messages

    def _episode_outcome(self) -> Optional[str]:
        with self._truth_lock:
            truth = self._truth
        if truth is None:
            return None
        return 'success' if truth['success'] else 'failure'

    def _on_evaluate(self, request: Trigger.Request, response: Trigger.Response):
        with self._truth_lock:
            truth = self._truth
        if truth is None:
            response.success = False
            response.message = json.dumps({'error': 'no step published yet'})
        else:
            response.success = bool(truth['success'])
            response.message = json.dumps(truth)
        return response

    def _camera_info(self, view: int, time_ns: int, frame_id: str) -> CameraInfo:
        height, width = self._output_size
        return conversions.camera_info_message(height, width, time_ns, frame_id,
                                               k=self._intrinsics[view])


def _steps(observations: Sequence[Observation]) -> ChunkPrediction:
    """Return the observations of consecutive simulator steps as :class:`ChunkPrediction`."""
    return ChunkPrediction(
        images=np.stack([np.stack([o.images[view] for view in VIEWS]) for o in observations]),
        joint_position=np.stack([o.joint_position for o in observations]),
        joint_velocity=np.stack([o.joint_velocity for o in observations]),
        gripper_position=np.array([o.gripper_position for o in observations]),
        pose=np.stack([o.flange_pose for o in observations]),
        steps=np.array([o.step for o in observations]))


def main(args: Optional[Sequence[str]] = None) -> NoReturn:
    """Run the node until SIGINT / SIGTERM; exit with status 0, or 1 when it cannot start.

    The process ends here (:func:`ctrl_world_ros.ros.node_startup.exit_process`).
    """
    exit_process(run_guarded(run_node, SimRobotNode, NODE_NAME, args))


if __name__ == '__main__':
    main()
