"""The imagination engine: joint-velocity chunks in, predicted frames and joint states out.

One ``step`` turns up to 15 commands (1 s at 15 Hz) into 15 control steps of imagined
observations: adapter (joint velocities -> joint positions) -> forward kinematics ->
poses at the model's frame times -> world-model prediction -> images for every control
step (hold or interpolate between predicted frames). Two model families run here: the
compositing model (the default; pixel space, background memory and arm masks from the
episode's calibration, :mod:`ctrl_world_ros.rollout.composite_predictor`) and the latent
Ctrl-World models (``svd``, ``latent_default``: history selected from the latent frame
memory, then decoded). ``step_joints`` imagines a given joint trajectory instead of
commands (open-loop evaluation on recorded joints). Plain torch/numpy: no ROS.

An adapter that uses what came before a chunk (``history_steps`` P > 0, e.g.
``impedance_history``) is given it (:class:`~ctrl_world_ros.robot.adapters.base.AdapterHistory`):
the engine keeps the last P commands it executed and the joint positions it reported
(after the joint-limit clip), across chunks. ``reset`` clears them (a new episode or
initial observation), and so does ``step_joints`` (its joints come with no commands);
until P steps have run since then the adapter gets the fewer there are (none in the
first chunk: it predicts as without a history).

On CPU the engine keeps freed heap memory in the process (``keep_freed_memory``), so a
chunk reuses the previous chunk's large buffers instead of page-faulting them anew.
"""

from dataclasses import dataclass, field
from typing import Optional, Union

import numpy as np
import torch

from ctrl_world_ros.model.cancellation import PredictionCancelled, StopCheck
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.sampler import get_sampler_preset, SamplerConfig
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.robot.actions import CONTROL_HZ
from ctrl_world_ros.robot.adapters.base import (AdapterHistory, HistoryBuffer,
                                                JointVelocityAdapter)
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.rollout.chunking import ChunkConfig, frame_schedule, pad_chunk
from ctrl_world_ros.rollout.composite_predictor import CompositePredictor
from ctrl_world_ros.rollout.cpu_allocator import keep_freed_memory
from ctrl_world_ros.rollout.history import HistoryConfig, select_history
from ctrl_world_ros.rollout.initial_observation import InitialObservation
from ctrl_world_ros.rollout.memory import FrameMemory, MemoryEntry
from ctrl_world_ros.rollout.predictor import predict_future_latents


@dataclass(frozen=True)
class ImaginationConfig:
    """Settings of the imagination engine.

    Attributes:
        sampler: diffusion sampler settings (steps, guidance).
        history: how the k history frames are chosen (k must equal the model's).
        chunk_steps: control steps per chunk (15 = 1 s at 15 Hz).
        steps_per_frame: control steps between model frames (3 = 5 Hz).
        frame_fill: 'hold' or 'interpolate' for the steps between predicted frames.
        memory_capacity: frames kept for history selection (the first is pinned).
        composite_steps: Euler steps per chunk of a compositing model (its sampler; the
            latent models use ``sampler``).
        keep_freed_memory: on CPU, keep freed heap memory in the process so each chunk
            reuses the last one's buffers (:mod:`ctrl_world_ros.rollout.cpu_allocator`;
            process-wide, faster, a higher resident size between chunks).

    """

    sampler: SamplerConfig = field(default_factory=lambda: get_sampler_preset('fast'))
    history: HistoryConfig = field(default_factory=HistoryConfig)
    chunk_steps: int = 15
    steps_per_frame: int = 3
    frame_fill: str = 'hold'
    memory_capacity: int = 512
    composite_steps: int = 1
    keep_freed_memory: bool = True

    def __post_init__(self):
        if self.memory_capacity < 2:
            raise ValueError(f'memory_capacity must be >= 2, got {self.memory_capacity!r}')
        if isinstance(self.composite_steps, bool) or not isinstance(
                self.composite_steps, int) or not 1 <= self.composite_steps <= 50:
            raise ValueError(f'composite_steps must be an int in [1, 50], got '
                             f'{self.composite_steps!r}')


@dataclass(frozen=True)
class RobotState:
    """The imagined robot at one control step.

    Attributes:
        joint_position: [7] rad.
        joint_velocity: [7] rad/s.
        gripper_position: 0 open .. 1 closed.
        pose: [7] flange xyz (m), euler xyz (rad), gripper.
        step: control steps since the episode started.

    """

    joint_position: np.ndarray
    joint_velocity: np.ndarray
    gripper_position: float
    pose: np.ndarray
    step: int


@dataclass(frozen=True)
class ChunkPrediction:
    """The observations of N control steps: an imagined chunk, simulated steps, a start frame.

    The robot nodes publish all three in this form.

    Attributes:
        images: [N, V, H, W, 3] uint8 RGB.
        joint_position: [N, 7] rad.
        joint_velocity: [N, 7] rad/s.
        gripper_position: [N], 0 open .. 1 closed.
        pose: [N, 7] flange xyz (m), euler xyz (rad), gripper.
        steps: [N] control step of each row since the episode started (0 = the start).

    """

    images: np.ndarray
    joint_position: np.ndarray
    joint_velocity: np.ndarray
    gripper_position: np.ndarray
    pose: np.ndarray
    steps: np.ndarray

    @property
    def num_steps(self) -> int:
        """Return N, the number of valid control steps."""
        return int(self.steps.shape[0])


class ImaginationEngine:
    """Runs imagined episodes with a world model (one episode at a time)."""

    def __init__(self, model: Union[CtrlWorldModel, CompositeWorldModel],
                 adapter: JointVelocityAdapter, kinematics: ForwardKinematics,
                 config: ImaginationConfig = None):
        config = config or ImaginationConfig()
        model_config = model.config
        if config.keep_freed_memory and next(model.parameters()).device.type == 'cpu':
            keep_freed_memory()
        self._composite = (CompositePredictor(model, config.composite_steps,
                                              kinematics.description)
                           if isinstance(model, CompositeWorldModel) else None)
        if self._composite is None and config.history.num_frames != model_config.num_history:
            raise ValueError(f'history selects {config.history.num_frames} frames, the model '
                             f'takes {model_config.num_history}')
        self._model = model.eval()
        self._adapter = adapter
        self._commands = HistoryBuffer(adapter.history_steps)
        self._kinematics = kinematics
        self._config = config
        self._chunk = ChunkConfig(
            chunk_steps=config.chunk_steps, steps_per_frame=config.steps_per_frame,
            num_future=model_config.num_future,
            future_includes_current=getattr(model_config, 'future_includes_current', False),
            frame_fill=config.frame_fill)
        self._memory = FrameMemory(config.memory_capacity)
        self._generator = torch.Generator(device='cpu')
        self._state: Optional[RobotState] = None
        self._image: Optional[np.ndarray] = None
        self._text: Optional[torch.Tensor] = None
        self._lower = kinematics.description.position_lower
        self._upper = kinematics.description.position_upper

    @property
    def adapter_history(self) -> Optional[AdapterHistory]:
        """Return the history the next ``step`` gives the adapter (None: none)."""
        return self._commands.history()

    @property
    def model(self) -> Union[CtrlWorldModel, CompositeWorldModel]:
        """Return the world model."""
        return self._model

    @property
    def calibrated(self) -> bool:
        """Return whether the episode runs with a camera calibration (composite models)."""
        return self._composite is not None and self._composite.calibrated

    @property
    def config(self) -> ImaginationConfig:
        """Return the engine settings."""
        return self._config

    @property
    def chunk_config(self) -> ChunkConfig:
        """Return the chunk timing (derived from the settings and the model)."""
        return self._chunk

    @property
    def state(self) -> RobotState:
        """Return the imagined robot state after the last step."""
        self._require_episode()
        return self._state

    @property
    def image(self) -> np.ndarray:
        """Return the latest imagined views, uint8 [V, H, W, 3]."""
        self._require_episode()
        return self._image

    def reset(self, observation: InitialObservation, seed: int = 0) -> RobotState:
        """Start a new episode from ``observation``; ``seed`` fixes all its randomness."""
        model_config = self._model.config
        if observation.num_views != model_config.num_views:
            raise ValueError(f'the observation has {observation.num_views} views, the model '
                             f'takes {model_config.num_views}')
        observation = observation.resized(model_config.view_height, model_config.view_width)
        self._generator.manual_seed(int(seed))
        pose = self._pose(observation.joint_position[None],
                          np.array([observation.gripper_position]))[0]
        self._memory.clear()
        self._text = None
        if self._composite is not None:
            self._composite.reset(observation.images, observation.joint_position,
                                  observation.calibration)
        else:
            images = torch.from_numpy(observation.images).permute(0, 3, 1, 2)[None]
            with torch.no_grad():
                latent = self._model.encode_views(images.to(self._model.device))[0].float()
            self._memory.append(MemoryEntry(latent=latent.cpu(), pose=pose, step=0))
            if model_config.text.enabled and observation.instruction:
                self._text = self._model.encode_text([observation.instruction])
        self._image = observation.images
        self._state = RobotState(observation.joint_position, np.zeros(7),
                                 observation.gripper_position, pose, 0)
        self._commands.reset(observation.joint_position)
        return self._state

    def step(self, velocities: np.ndarray, gripper: np.ndarray,
             should_stop: StopCheck = None) -> ChunkPrediction:
        """Imagine one chunk of N <= chunk_steps commands; return its N valid steps.

        Args:
            velocities: [N, 7] DROID-normalised joint velocities (see robot/actions.py).
            gripper: [N] gripper position commands, 0 open .. 1 closed.
            should_stop: polled between denoising steps; when it returns True the step
                raises ``PredictionCancelled`` and the engine state is unchanged.

        """
        self._require_episode()
        chunk = pad_chunk(velocities, gripper, self._chunk)
        joints = self._adapter.predict(self._state.joint_position, chunk.velocities,
                                       self._commands.history())
        prediction = self._imagine(joints, chunk.gripper, chunk.num_valid, should_stop)
        self._commands.record(chunk.velocities[:chunk.num_valid], prediction.joint_position)
        return prediction

    def step_joints(self, joints: np.ndarray, gripper: np.ndarray,
                    should_stop: StopCheck = None) -> ChunkPrediction:
        """Imagine one chunk along given joints [N, 7] (rad) and gripper [N]; N <= chunk_steps.

        The adapter is bypassed (open-loop evaluation on a recorded trajectory); a short
        chunk holds its last joints, as a short command chunk holds still. The adapter's
        command history restarts at the chunk's last joints (no commands are known).
        """
        self._require_episode()
        joints = np.asarray(joints, dtype=np.float64)
        gripper = np.asarray(gripper, dtype=np.float64).reshape(-1)
        steps = self._chunk.chunk_steps
        if joints.ndim != 2 or joints.shape[1] != 7 or not 1 <= joints.shape[0] <= steps \
                or gripper.shape[0] != joints.shape[0]:
            raise ValueError(f'joints must be [N, 7] with 1 <= N <= {steps} and gripper [N], '
                             f'got {joints.shape} and {gripper.shape}')
        count = joints.shape[0]
        padded = np.concatenate([joints, np.repeat(joints[-1:], steps - count, axis=0)])
        grippers = np.concatenate([gripper, np.repeat(gripper[-1:], steps - count)])
        prediction = self._imagine(padded, grippers, count, should_stop)
        self._commands.reset(self._state.joint_position)
        return prediction

    def _imagine(self, joints: np.ndarray, gripper: np.ndarray, count: int,
                 should_stop: StopCheck) -> ChunkPrediction:
        """Predict the chunk along joints [S, 7] / gripper [S]; keep its first ``count`` steps."""
        state = self._state
        joints = np.clip(joints, self._lower, self._upper)
        grippers = np.clip(gripper, 0.0, 1.0)
        poses = self._pose(joints, grippers)  # steps 1..chunk_steps

        frame_steps = self._chunk.future_frame_steps()
        all_poses = np.concatenate([state.pose[None], poses])  # index = step in chunk
        noise_state = self._generator.get_state()
        try:
            if self._composite is not None:
                all_joints = np.concatenate([state.joint_position[None], joints])
                all_grippers = np.concatenate([[state.gripper_position], grippers])
                chosen = np.concatenate([[0], frame_steps])
                predicted = self._composite.predict(
                    self._image, all_joints[chosen], all_grippers[chosen], all_poses[chosen],
                    self._generator, int(np.sum(frame_steps <= count)), should_stop)
                latents = None
            else:
                latents, predicted = self._predict_latent(all_poses, frame_steps, should_stop)
        except PredictionCancelled:
            self._generator.set_state(noise_state)
            raise

        after_start = frame_steps > 0
        keyframes = np.concatenate([self._image[None], predicted[after_start]])
        images = _fill_steps(keyframes, *frame_schedule(self._chunk, count))

        base = state.step
        if latents is not None:
            latents = latents[0].float().cpu()
            for index in np.flatnonzero(after_start):
                if frame_steps[index] <= count:
                    self._memory.append(MemoryEntry(latent=latents[index],
                                                    pose=all_poses[frame_steps[index]],
                                                    step=base + int(frame_steps[index])))

        positions = joints[:count]
        previous = np.concatenate([state.joint_position[None], positions[:-1]])
        velocities_rad = (positions - previous) * CONTROL_HZ
        self._image = images[-1]
        self._state = RobotState(positions[-1], velocities_rad[-1], float(grippers[count - 1]),
                                 poses[count - 1], base + count)
        return ChunkPrediction(images=images, joint_position=positions,
                               joint_velocity=velocities_rad,
                               gripper_position=grippers[:count], pose=poses[:count],
                               steps=base + np.arange(1, count + 1))

    def _predict_latent(self, all_poses: np.ndarray, frame_steps: np.ndarray,
                        should_stop: StopCheck):
        """Return the latents [1, H, ...] and decoded frames [H, V, h, w, 3] of a latent model."""
        future_poses = all_poses[frame_steps]
        history = select_history(self._memory, self._config.history, future_poses)
        model_poses = np.concatenate([np.stack([entry.pose for entry in history]),
                                      future_poses])
        latents = predict_future_latents(
            self._model, self._config.sampler,
            history=torch.stack([entry.latent for entry in history])[None].to(
                self._model.device),
            condition=self._memory.latest.latent[None].to(self._model.device),
            poses=torch.from_numpy(model_poses)[None].float(),
            generator=self._generator, text_embedding=self._text, should_stop=should_stop)
        with torch.no_grad():
            decoded = self._model.decode_views(latents)[0]  # [H, V, 3, h, w] in [0, 1]
        predicted = (decoded.permute(0, 1, 3, 4, 2).cpu().numpy() * 255.0).round().astype(
            np.uint8)
        return latents, predicted

    def _pose(self, joints: np.ndarray, gripper: np.ndarray) -> np.ndarray:
        flange = self._kinematics.flange_pose_numpy(joints)
        return np.concatenate([flange, np.asarray(gripper, dtype=np.float64)[:, None]], axis=1)

    def _require_episode(self) -> None:
        if self._state is None:
            raise RuntimeError('no episode: call reset() with an initial observation first')


def _fill_steps(keyframes: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                weight: np.ndarray) -> np.ndarray:
    """Return the images [N, V, H, W, 3] uint8 of N control steps from keyframes [K, ...].

    Step i is ``(1 - weight[i]) * keyframes[lower[i]] + weight[i] * keyframes[upper[i]]``
    rounded (:func:`frame_schedule`); a step of weight 0 is its keyframe, copied.
    """
    images = np.empty((len(lower),) + keyframes.shape[1:], np.uint8)
    for index, (low, high, share) in enumerate(zip(lower, upper, weight)):
        if share == 0.0:
            images[index] = keyframes[low]
        else:
            images[index] = ((1.0 - share) * keyframes[low] + share * keyframes[high]).round()
    return images
