"""Build what the world-model node runs from its settings (plain Python, no rclpy).

The imagination session (world model, engine) is built by ``ctrl_world_ros.rollout.session``
from the node's :meth:`~ctrl_world_ros.ros.node_config.WorldModelNodeConfig.imagination`
settings; here is the node's own part: the initial observation of every episode (a DROID
annotation, an MCAP episode, image files, or a neutral grey scene) from its parameters.
Every failure is a :class:`SetupError` whose message says what was asked for and what
exists, so the node can print it and exit with a non-zero status. The session helpers are
importable from here too.
"""

from pathlib import Path
from typing import Optional, Tuple

from ctrl_world_ros.bag.errors import BagError
from ctrl_world_ros.model.loading import (  # noqa: F401 (re-exported for the ROS layer)
    LoadedModel, ModelLoadError, RANDOM_PREFIX, weights_hash, WorldModel)
from ctrl_world_ros.model.shipped import SIM_START
from ctrl_world_ros.robot.description import DROID_RESET_POSE, RobotDescription
from ctrl_world_ros.rollout import session
from ctrl_world_ros.rollout.engine import ImaginationEngine
from ctrl_world_ros.rollout.initial_observation import (
    from_droid_episode, from_episode_bag, from_image_files, InitialObservation)
from ctrl_world_ros.rollout.session import (  # noqa: F401 (re-exported for the ROS layer)
    default_history_indices, load_world_model, NEUTRAL, NEUTRAL_GREY, neutral_observation,
    observation_from_episode, resolve_device)
from ctrl_world_ros.rollout.settings import SetupError
from ctrl_world_ros.ros.node_config import WorldModelNodeConfig


def robot_description(config: WorldModelNodeConfig) -> RobotDescription:
    """Return the arm description of the settings."""
    return config.imagination().robot_description()


def build_engine(config: WorldModelNodeConfig, model: WorldModel) -> ImaginationEngine:
    """Return the imagination engine of the node's settings around ``model``."""
    return session.build_engine(config.imagination(), model)


def load_initial_observation(config: WorldModelNodeConfig, view_size: Tuple[int, int],
                             description: RobotDescription
                             ) -> Tuple[InitialObservation, Optional[str]]:
    """Return the initial observation of the settings and a warning to log (or None)."""
    source = config.initial_observation
    try:
        if source.lower().endswith('.json'):
            observation = from_droid_episode(Path(source).expanduser(), config.initial_frame)
        elif source.lower().endswith('.mcap'):
            observation = observation_from_episode(Path(source).expanduser(), config.topics(),
                                                   description)
        elif config.initial_images:
            joints = config.initial_joints or tuple(DROID_RESET_POSE)
            observation = from_image_files(config.initial_images, joints,
                                           config.initial_gripper)
        elif source == NEUTRAL or not SIM_START.is_file():
            observation = neutral_observation(*view_size, config.initial_joints,
                                              config.initial_gripper)
            return observation, (
                'episodes start from a neutral grey scene at the given or DROID reset joints; '
                'the world model has nothing real to imagine from')
        else:
            observation = from_episode_bag(SIM_START)
    except (OSError, ValueError, BagError) as error:
        raise SetupError(f'cannot read the initial observation: {error}') from None
    if observation.num_views != 3:
        raise SetupError(f'the initial observation has {observation.num_views} views, the '
                         'node needs 3 (exterior_1, exterior_2, wrist)')
    return observation, None
