"""Choice of the k history frames that condition the next chunk's prediction.

Two modes:

- ``stride``: fixed indices into the memory, as the reference code does. Index 0 is the
  episode's first frame, negative indices count back from the most recent frame (-1).
  Indices reaching before the first frame resolve to the first frame (the reference
  pre-fills its buffer with copies of the first frame).
- ``pose``: memory retrieval by pose, as the paper describes: the most recent frame is
  always kept; the other k - 1 are the remembered frames whose poses are nearest to any of
  the chunk's future poses. The result is returned in time order.
"""

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

from ctrl_world_ros.rollout.memory import FrameMemory, MemoryEntry

HISTORY_MODES = ('stride', 'pose')


@dataclass(frozen=True)
class HistoryConfig:
    """How history frames are chosen.

    Attributes:
        mode: 'stride' or 'pose'.
        indices: stride-mode indices into the memory (length k, see module docstring).
        rotation_weight: pose mode, metres of distance per radian of rotation difference.
        gripper_weight: pose mode, metres of distance per unit of gripper difference.

    """

    mode: str = 'stride'
    indices: Tuple[int, ...] = (0, -16, -12, -8, -4, -1)
    rotation_weight: float = 0.1
    gripper_weight: float = 0.1

    def __post_init__(self):
        if self.mode not in HISTORY_MODES:
            raise ValueError(f'history mode must be one of {HISTORY_MODES}, got {self.mode!r}')
        if len(self.indices) < 1:
            raise ValueError(f'history needs at least one index, got {self.indices!r}')
        if any(not isinstance(index, int) or index > 0 for index in self.indices):
            raise ValueError(
                f'history indices must be 0 (first frame) or negative, got {self.indices!r}')
        if self.rotation_weight < 0 or self.gripper_weight < 0:
            raise ValueError('pose distance weights must be >= 0, got '
                             f'{self.rotation_weight!r}, {self.gripper_weight!r}')

    @property
    def num_frames(self) -> int:
        """Return k, the number of history frames chosen."""
        return len(self.indices)


def pose_distance(poses: np.ndarray, queries: np.ndarray, rotation_weight: float,
                  gripper_weight: float) -> np.ndarray:
    """Return the [M] distance of each of ``poses`` [M, 7] to its nearest of ``queries`` [Q, 7].

    Distance = position distance (m) + rotation_weight * wrapped euler difference norm (rad)
    + gripper_weight * |gripper difference|.
    """
    difference = poses[:, None, :] - queries[None, :, :]
    position = np.linalg.norm(difference[..., :3], axis=-1)
    rotation = np.linalg.norm((difference[..., 3:6] + np.pi) % (2 * np.pi) - np.pi, axis=-1)
    gripper = np.abs(difference[..., 6])
    distance = position + rotation_weight * rotation + gripper_weight * gripper
    return distance.min(axis=1)


def select_history(memory: FrameMemory, config: HistoryConfig,
                   future_poses: np.ndarray) -> List[MemoryEntry]:
    """Return the k history entries (time order) for a chunk whose poses are [H, 7]."""
    entries = memory.entries()
    if not entries:
        raise LookupError('the frame memory is empty: reset the episode first')
    k = config.num_frames
    if config.mode == 'stride':
        return [entries[_resolve(index, len(entries))] for index in config.indices]
    future_poses = np.asarray(future_poses, dtype=np.float64).reshape(-1, 7)
    candidates = np.arange(len(entries) - 1)
    distance = pose_distance(memory.poses()[:-1], future_poses, config.rotation_weight,
                             config.gripper_weight) if len(candidates) else np.zeros(0)
    nearest = candidates[np.argsort(distance, kind='stable')[:k - 1]]
    chosen = sorted(nearest.tolist()) + [len(entries) - 1]
    padding = [0] * (k - len(chosen))
    return [entries[index] for index in padding + chosen]


def _resolve(index: int, length: int) -> int:
    if index == 0:
        return 0
    return max(length + index, 0)
