"""Build an imagination session from its settings (plain Python, no rclpy).

The world model (a registered config with random weights, or a checkpoint folder), the
imagination engine (sampler, history, adapter, forward kinematics) of
:class:`~ctrl_world_ros.rollout.settings.ImaginationSettings`, and initial observations
(the first frame of an MCAP episode, or a neutral grey scene). Every failure is a
:class:`~ctrl_world_ros.rollout.settings.SetupError` whose message says what was asked for
and what exists, so a node or a tool can print it and exit with a non-zero status. The
world-model node's own set-up (its initial-observation parameters) is
``ctrl_world_ros.ros.world_model_setup``.
"""

from dataclasses import replace
from pathlib import Path
from typing import Sequence, Tuple

import numpy as np
import torch

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.topics import IMAGE_TOPICS, JOINT_STATES, TopicNames
from ctrl_world_ros.model import loading
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.loading import LoadedModel, ModelLoadError, WorldModel
from ctrl_world_ros.model.sampler import get_sampler_preset, with_overrides
from ctrl_world_ros.robot.adapters import load_adapter
from ctrl_world_ros.robot.description import DROID_RESET_POSE, RobotDescription
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.rollout.engine import ImaginationConfig, ImaginationEngine
from ctrl_world_ros.rollout.history import HistoryConfig
from ctrl_world_ros.rollout.initial_observation import from_episode_bag, InitialObservation
from ctrl_world_ros.rollout.settings import ImaginationSettings, SetupError

NEUTRAL = 'neutral'
"""``initial_observation`` value of the neutral grey scene."""
NEUTRAL_GREY = 128
"""Pixel value of the neutral initial scene."""


def resolve_device(name: str) -> torch.device:
    """Return the torch device ``name`` (:func:`model.loading.resolve_device`), or SetupError."""
    try:
        return loading.resolve_device(name)
    except ModelLoadError as error:
        raise SetupError(str(error)) from None


def load_world_model(spec: str, device: str = 'cpu', seed: int = 0) -> LoadedModel:
    """Load ``spec`` (:func:`ctrl_world_ros.model.loading.load_world_model`), or SetupError."""
    try:
        return loading.load_world_model(spec, device, seed)
    except ModelLoadError as error:
        raise SetupError(str(error)) from None


def default_history_indices(num_history: int) -> Tuple[int, ...]:
    """Return the stride-mode history indices for k frames.

    The first frame, frames every 4 memory entries back, and the latest:
    k = 6 gives the reference code's (0, -16, -12, -8, -4, -1); k = 2 gives (0, -1).
    """
    if num_history < 1:
        raise ValueError(f'num_history must be >= 1, got {num_history!r}')
    if num_history == 1:
        return (-1,)
    return (0,) + tuple(-4 * j for j in range(num_history - 2, 0, -1)) + (-1,)


def build_engine(config: ImaginationSettings, model: WorldModel) -> ImaginationEngine:
    """Return the imagination engine of the settings around ``model``."""
    try:
        if isinstance(model, CompositeWorldModel):
            adapter = load_adapter(config.adapter)
            kinematics = ForwardKinematics(config.robot_description(), device='cpu')
            return ImaginationEngine(model, adapter, kinematics, ImaginationConfig(
                chunk_steps=config.chunk_steps, frame_fill=config.frame_fill,
                composite_steps=config.steps or ImaginationConfig.composite_steps))
        sampler = get_sampler_preset(config.sampler_preset)
        changes = {}
        if config.steps:
            changes['steps'] = config.steps
        if config.guidance:
            changes['max_guidance'] = config.guidance
            changes['min_guidance'] = min(sampler.min_guidance, config.guidance)
        sampler = with_overrides(sampler, **changes) if changes else sampler
        history = HistoryConfig(mode=config.history_mode,
                                indices=default_history_indices(model.config.num_history))
        adapter = load_adapter(config.adapter)
        kinematics = ForwardKinematics(config.robot_description(), device='cpu')
        return ImaginationEngine(model, adapter, kinematics, ImaginationConfig(
            sampler=sampler, history=history, chunk_steps=config.chunk_steps,
            frame_fill=config.frame_fill))
    except (OSError, ValueError, KeyError) as error:
        raise SetupError(f'cannot build the imagination engine: {error}') from None


def neutral_observation(height: int, width: int, joints: Sequence[float] = (),
                        gripper: float = 0.0, instruction: str = '') -> InitialObservation:
    """Return mid-grey views at ``joints`` (default: the DROID reset pose)."""
    images = np.full((3, height, width, 3), NEUTRAL_GREY, np.uint8)
    position = np.asarray(joints, np.float64) if len(joints) else DROID_RESET_POSE.copy()
    return InitialObservation(images, position, gripper, instruction, source='neutral')


def observation_from_episode(path: Path, topics: TopicNames,
                             description: RobotDescription) -> InitialObservation:
    """Return the first images and joint state of an MCAP episode (this node's or rosbag2).

    The image topics are the configured ones, or the default DROID names when the file
    has not got those.
    """
    with EpisodeReader(path, require_episode=False) as reader:
        known = reader.topics()
    candidates = (tuple(topics.images), IMAGE_TOPICS)
    names = next((c for c in candidates if all(t in known for t in c)), None)
    if names is None:
        images = sorted(t for t, info in known.items() if info.msg_type.endswith('Image'))
        raise SetupError(f'{path}: no image topics {list(topics.images)} or '
                         f'{list(IMAGE_TOPICS)}; it has {images}')
    joint_topic = topics.joint_states if topics.joint_states in known else JOINT_STATES
    if joint_topic not in known:
        raise SetupError(f'{path}: no joint states on {topics.joint_states}')
    joints = [*description.joint_names, description.gripper_joint_name]
    observation = from_episode_bag(path, names, joint_topic, joint_names=joints)
    return replace(observation, source=f'mcap:{path}')
