"""The simulator and the world model as environments of the episode runner.

:class:`SimEnvironment` runs episodes in the MuJoCo simulator (``DroidSimEnv``) from one
scene, :class:`ImaginedEnvironment` in an ``ImaginationEngine`` from one first
observation; both record every step to an MCAP episode in the node's format when given
a way to open the file (``open_writer(instruction) -> EpisodeWriter``, called at reset).
The loop is ``policies/runtime.py``'s. No rclpy, and no MuJoCo until a simulator episode
is reset.
"""

from typing import Callable, Dict, Mapping, Optional, TYPE_CHECKING

import numpy as np

from ctrl_world_ros.bag import message_dicts as msg
from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.episode_writer import EpisodeWriter
from ctrl_world_ros.policies.base import CameraCalibration, PolicyObservation
from ctrl_world_ros.policies.runtime import Environment
from ctrl_world_ros.robot.actions import ARM_DOF, step_time_ns
from ctrl_world_ros.robot.camera import RigCalibration, VIEWS
from ctrl_world_ros.robot.description import gripper_to_finger
from ctrl_world_ros.rollout.engine import ImaginationEngine
from ctrl_world_ros.rollout.initial_observation import InitialObservation
from ctrl_world_ros.rollout.replay import ImaginedStepWriter
from ctrl_world_ros.rollout.settings import ImaginationSettings

if TYPE_CHECKING:
    from ctrl_world_ros.sim.env import DroidSimEnv

OpenWriter = Callable[[str], EpisodeWriter]
"""open_writer(instruction) -> the episode's writer (its metadata names the instruction)."""


def scene_start(observation, task: str, seed: int,
                calibration: Optional[RigCalibration] = None) -> InitialObservation:
    """Return a simulator scene's first observation (``DroidSimEnv.reset``'s) as a start.

    ``calibration`` is the rig's (``DroidSimEnv.rig_calibration()``), for the world model's
    arm masks; without it the imagined episode runs uncalibrated.
    """
    return InitialObservation(
        images=np.stack([np.asarray(observation.images[view]) for view in VIEWS]),
        joint_position=np.array(observation.joint_position),
        gripper_position=float(np.clip(observation.gripper_position, 0.0, 1.0)),
        instruction=observation.instruction, source=f'sim:{task}:{seed}',
        calibration=calibration)


def policy_observation(images: Mapping[str, np.ndarray], joints: np.ndarray, gripper: float,
                       instruction: str, step: int,
                       calibration: Mapping[str, CameraCalibration]) -> PolicyObservation:
    """Return a policy's observation: images by view, joints [7] rad, gripper clipped to [0, 1]."""
    return PolicyObservation(images=dict(images), joint_position=np.array(joints),
                             gripper_position=float(np.clip(gripper, 0.0, 1.0)),
                             instruction=instruction, step=step, calibration=calibration)


def copy_views(images: Mapping[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """Return a copy of images by view."""
    return {view: np.array(image) for view, image in images.items()}


class _NullWriter:
    """Stands in for an EpisodeWriter when recording is off."""

    def write(self, *args, **kwargs) -> None:
        """Drop the message."""

    def flush_chunk(self) -> None:
        """Nothing to flush."""


class _RecordedEnvironment(Environment):
    """What both environments hold: what the agents are told, the episode file, the steps.

    Args:
        instruction: what the agents are told (None: the episode's own instruction).
        open_writer: opens the episode file at reset (None: not recorded).

    """

    def __init__(self, instruction: Optional[str], open_writer: Optional[OpenWriter]):
        """Hold the instruction override and the writer opener; no episode yet."""
        self._told = instruction
        self._open_writer = open_writer
        self._steps = 0
        self.writer: Optional[EpisodeWriter] = None

    def _told_or(self, own: str) -> str:
        """Return the instruction the agents are told, ``own`` (the episode's) by default."""
        return own if self._told is None else self._told

    @property
    def steps(self) -> int:
        """Return the steps run (simulated or imagined) since the reset."""
        return self._steps


class SimEnvironment(_RecordedEnvironment):
    """The simulator reset to one (task, seed) scene; one ``env.step`` per action.

    Args:
        env: the simulator.
        task: the scene's task.
        seed: the scene's seed.
        instruction: what the agents are told (None: the task's instruction).
        open_writer: opens the episode file at reset (None: not recorded).

    After :meth:`reset`: ``observation`` (the latest), ``first_images`` (by view),
    ``calibration`` (by view), ``task_instruction``, ``start`` (the scene's first
    observation, :func:`scene_start`) and ``writer`` (or None).
    """

    def __init__(self, env: 'DroidSimEnv', task: str, seed: int,
                 instruction: Optional[str] = None,
                 open_writer: Optional[OpenWriter] = None):
        """Drive ``env`` in the scene of (task, seed)."""
        super().__init__(instruction, open_writer)
        self._env = env
        self._task = task
        self._seed = seed

    def reset(self) -> str:
        """Reset the simulator to the scene; record the instruction and first observation."""
        # The simulator (MuJoCo, the 'sim' extra) is imported where an episode runs in it,
        # so that importing this module needs no MuJoCo.
        from ctrl_world_ros.sim.dataset import SimObservationWriter

        env = self._env
        self.observation = env.reset(task=self._task, seed=self._seed)
        self.calibration = env.calibration()
        self.task_instruction = self.observation.instruction
        self.instruction = self._told_or(self.task_instruction)
        self.start = scene_start(self.observation, self._task, self._seed,
                                 env.rig_calibration())
        self.first_images = copy_views(self.observation.images)
        self._steps = 0
        self._recorder = None
        self._sink = _NullWriter()
        if self._open_writer is not None:
            self.writer = self._open_writer(self.instruction)
            self.writer.register_default_topics()
            self._sink = self.writer
            self._recorder = SimObservationWriter(self.writer, env)
        self._sink.write(T.INSTRUCTION, msg.string(self.instruction), 0)
        if self._recorder is not None:
            self._recorder.write(self.observation, 0)
        return self.instruction

    def observe(self) -> PolicyObservation:
        """Return the latest simulator observation as the policy sees it."""
        observation = self.observation
        return policy_observation(observation.images, observation.joint_position,
                                  observation.gripper_position, self.instruction, self._steps,
                                  self.calibration)

    def apply(self, actions: np.ndarray) -> None:
        """Step the simulator once per action, recording each action and observation."""
        for action in actions:
            self._sink.write(T.ACTION, msg.float_array(action), step_time_ns(0, self._steps))
            self.observation = self._env.step(action)
            self._steps += 1
            if self._recorder is not None:
                self._recorder.write(self.observation, step_time_ns(0, self._steps))
        self._sink.flush_chunk()


class ImaginedEnvironment(_RecordedEnvironment):
    """The world model from one first observation; one ``engine.step`` per chunk.

    Args:
        engine: the imagination engine.
        imagination: its settings (the recording's robot description and chunk size).
        start: the first observation.
        seed: the episode's seed (all the engine's randomness).
        calibration: the cameras' calibration the agents see, by view.
        instruction: what the agents are told (None: ``start.instruction``).
        open_writer: opens the episode file at reset (None: not recorded).

    After :meth:`reset`: ``images`` (the latest, by view), ``first_images``, ``instruction``
    and ``writer`` (or None).
    """

    def __init__(self, engine: ImaginationEngine, imagination: ImaginationSettings,
                 start: InitialObservation, seed: int,
                 calibration: Mapping[str, CameraCalibration],
                 instruction: Optional[str] = None,
                 open_writer: Optional[OpenWriter] = None):
        """Imagine episodes of ``engine`` from ``start``."""
        super().__init__(instruction, open_writer)
        self._engine = engine
        self._imagination = imagination
        self._start = start
        self._seed = seed
        self._calibration = calibration

    def reset(self) -> str:
        """Reset the engine to the start; record the instruction and first observation."""
        engine = self._engine
        state = engine.reset(self._start, seed=self._seed)
        self.instruction = self._told_or(self._start.instruction)
        self.images = {view: engine.image[index] for index, view in enumerate(VIEWS)}
        self._joints, self._gripper = state.joint_position, state.gripper_position
        self._steps = 0
        self._twin = None
        if self._open_writer is not None:
            writer = self.writer = self._open_writer(self.instruction)
            topics = T.resolve_topics('droid', {})
            self._twin = ImaginedStepWriter(writer, topics,
                                            self._imagination.robot_description(),
                                            self._imagination.chunk_steps)
            writer.register_default_topics([T.ACTION, T.INSTRUCTION])
            writer.write(T.INSTRUCTION, msg.string(self.instruction), 0)
            self._twin.last_finger = float(gripper_to_finger(state.gripper_position))
            self._twin.step(engine.image, state.joint_position, np.zeros(ARM_DOF),
                            self._twin.last_finger, 0.0, state.pose, 0)
        self.first_images = copy_views(self.images)
        return self.instruction

    def observe(self) -> PolicyObservation:
        """Return the latest imagined frames and state as the policy sees them."""
        return policy_observation(self.images, self._joints, self._gripper, self.instruction,
                                  self._steps, self._calibration)

    def apply(self, actions: np.ndarray) -> None:
        """Imagine the actions, one engine chunk at a time, recording each step."""
        engine = self._engine
        chunk_steps = engine.chunk_config.chunk_steps
        for begin in range(0, len(actions), chunk_steps):
            piece = actions[begin:begin + chunk_steps]
            if self.writer is not None:
                for offset, action in enumerate(piece):
                    self.writer.write(T.ACTION, msg.float_array(action),
                                      step_time_ns(0, self._steps + offset))
            prediction = engine.step(piece[:, :ARM_DOF], piece[:, ARM_DOF])
            if self._twin is not None:
                self._twin.chunk(prediction, 0)
            self._steps += prediction.num_steps
            self.images = {view: prediction.images[-1, index]
                           for index, view in enumerate(VIEWS)}
            self._joints = prediction.joint_position[-1]
            self._gripper = float(prediction.gripper_position[-1])
