"""The interface of joint-velocity -> joint-position adapters, and its input checks.

An adapter predicts how the real DROID arm moves under a sequence of DROID-normalised
joint-velocity commands: from the measured joints ``q0`` and velocities ``v[0..N-1]``
it returns the measured joints one control step after each command (steps 1..N).
"""

import abc
from pathlib import Path
from typing import Protocol, Tuple

import numpy as np

from ctrl_world_ros.robot.actions import ARM_DOF

CHUNK_STEPS = 15
"""Horizon of the fixed-horizon learned adapters (one 1 s chunk at 15 Hz)."""


def check_inputs(q0: np.ndarray, velocities: np.ndarray) -> Tuple[np.ndarray, np.ndarray, bool]:
    """Validate and batch adapter inputs.

    Args:
        q0: joint positions [7] or [B, 7], rad.
        velocities: DROID-normalised velocities [N, 7] or [B, N, 7].

    Returns:
        (q0 [B, 7], velocities [B, N, 7], batched), float64; ``batched`` is False when
        the inputs had no batch dimension (B is then 1).

    Raises:
        ValueError: wrong shapes, mismatched batch sizes, N = 0, NaN or Inf.

    """
    q0 = np.asarray(q0, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    if q0.ndim not in (1, 2) or q0.shape[-1] != ARM_DOF:
        raise ValueError(f'q0 must have shape [{ARM_DOF}] or [B, {ARM_DOF}] (rad), got '
                         f'shape {list(q0.shape)}')
    if velocities.ndim != q0.ndim + 1 or velocities.shape[-1] != ARM_DOF:
        expected = f'[N, {ARM_DOF}]' if q0.ndim == 1 else f'[B, N, {ARM_DOF}]'
        raise ValueError(f'velocities must have shape {expected} for q0 of shape '
                         f'{list(q0.shape)}, got shape {list(velocities.shape)}')
    if q0.ndim == 2 and velocities.shape[0] != q0.shape[0]:
        raise ValueError(f'batch sizes differ: q0 has shape {list(q0.shape)}, velocities '
                         f'{list(velocities.shape)}')
    if velocities.shape[-2] == 0:
        raise ValueError(f'velocities hold no step (shape {list(velocities.shape)})')
    for name, array in (('q0', q0), ('velocities', velocities)):
        bad = ~np.isfinite(array)
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f'{name} holds NaN or Inf at index {index} (shape '
                             f'{list(array.shape)})')
    batched = q0.ndim == 2
    if not batched:
        q0, velocities = q0[None], velocities[None]
    return q0, velocities, batched


class RecordedEpisode(Protocol):
    """A recorded 15 Hz episode (T control steps), as the adapters are fitted and scored on.

    ``ctrl_world_ros.data.droid_annotation.DroidEpisode`` is one; the adapters read only
    these fields (arrays as documented there).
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


class JointVelocityAdapter(abc.ABC):
    """Predicts measured joint positions from DROID joint-velocity commands.

    Attributes:
        name: short name of the adapter kind (``naive``, ``tracking``, ...).

    """

    name: str = 'adapter'

    def predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Joint positions [N, 7] or [B, N, 7], rad, after each command.

        Args:
            q0: measured joint positions [7] or [B, 7], rad, when velocity 0 is sent.
            velocities: DROID-normalised joint velocities [N, 7] or [B, N, 7].

        Returns:
            float64 positions; row i is the measured position one control step after
            velocity i was applied (steps 1..N).

        Raises:
            ValueError: inputs of the wrong shape or holding NaN or Inf.

        """
        q0, velocities, batched = check_inputs(q0, velocities)
        positions = np.asarray(self._predict(q0, velocities), dtype=np.float64)
        return positions if batched else positions[0]

    @abc.abstractmethod
    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, N, 7] from validated q0 [B, 7] and velocities [B, N, 7]."""

    def __repr__(self) -> str:
        """Return the adapter kind."""
        return f'{type(self).__name__}(name={self.name!r})'


class ChunkedAdapter(JointVelocityAdapter):
    """An adapter whose model predicts a fixed horizon of ``CHUNK_STEPS`` steps.

    A shorter command sequence is padded with zero (hold) velocities and the result
    truncated; a longer one is rolled forward chunk by chunk, each chunk starting from
    the last predicted position of the one before.
    """

    @abc.abstractmethod
    def _predict_chunk(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, 15, 7] from q0 [B, 7] and velocities [B, 15, 7]."""

    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, N, 7]: pad, roll forward and truncate (see class doc)."""
        batch, steps, _ = velocities.shape
        chunks = -(-steps // CHUNK_STEPS)
        padded = np.zeros((batch, chunks * CHUNK_STEPS, ARM_DOF))
        padded[:, :steps] = velocities
        out = []
        start = q0
        for index in range(chunks):
            chunk = padded[:, index * CHUNK_STEPS:(index + 1) * CHUNK_STEPS]
            positions = np.asarray(self._predict_chunk(start, chunk), dtype=np.float64)
            out.append(positions)
            start = positions[:, -1]
        return np.concatenate(out, axis=1)[:, :steps]
