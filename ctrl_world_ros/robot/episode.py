"""A recorded 15 Hz robot episode: the fields the adapters are fitted and scored on."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class RecordedEpisode:
    """A recorded 15 Hz episode (T control steps), as the adapters are fitted and scored on.

    ``ctrl_world_ros.data.droid_annotation.DroidEpisode`` (a DROID annotation file)
    is one; the adapters read only these fields.

    Attributes:
        path: the file it was read from.
        episode_id: the episode's id.
        joint_position: [T, 7] measured joint positions, rad.
        cartesian_position: [T, 6] measured flange pose, xyz m + scipy euler 'xyz' rad.
        gripper_position: [T] measured gripper position, 0 open .. 1 closed.
        joint_velocity: [T, 7] commanded DROID-normalised joint velocities (in [-1, 1]).
        gripper_action: [T] commanded gripper position, 0 open .. 1 closed.

    """

    path: Path
    episode_id: int
    joint_position: np.ndarray
    cartesian_position: np.ndarray
    gripper_position: np.ndarray
    joint_velocity: np.ndarray
    gripper_action: np.ndarray

    @property
    def num_steps(self) -> int:
        """Return the number of 15 Hz control steps T."""
        return int(self.joint_position.shape[0])
