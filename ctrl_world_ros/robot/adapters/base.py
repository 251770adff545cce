"""The interface of joint-velocity -> joint-position adapters, and its input checks.

An adapter predicts how the real DROID arm moves under a sequence of DROID-normalised
joint-velocity commands: from the measured joints ``q0`` and velocities ``v[0..N-1]``
it returns the measured joints one control step after each command (steps 1..N).
A caller that knows what came before the chunk (the commands it sent and the joints
measured or reported then) may pass it as an :class:`AdapterHistory`; adapters that
cannot use it ignore it (their prediction is the same with or without it).
:class:`HistoryBuffer` keeps such a history for a caller that runs chunk after chunk
(the imagination engine, the closed-loop check of ``adapter eval --closed-loop``).
"""

import abc
from dataclasses import dataclass
from typing import Optional, Tuple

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


HISTORY_TOLERANCE_RAD = 1e-6
"""Largest difference, rad, between a history's last position and the chunk's q0."""


@dataclass(frozen=True)
class AdapterHistory:
    """What came before a chunk: the last P commands and the P + 1 joint positions.

    Attributes:
        velocities: DROID-normalised joint velocities [P, 7] or [B, P, 7] of the P
            control steps before the chunk, oldest first (the most recent last).
        positions: joint positions [P + 1, 7] or [B, P + 1, 7], rad, measured (or
            reported) at the start of each of those steps and at the chunk start:
            ``positions[i + 1]`` is the position one step after ``velocities[i]``, and
            the last row is the chunk's ``q0``.

    """

    velocities: np.ndarray
    positions: np.ndarray

    def __post_init__(self) -> None:
        """Validate the shapes (P >= 1) and values; store float64 copies."""
        velocities = np.array(self.velocities, dtype=np.float64)
        positions = np.array(self.positions, dtype=np.float64)
        if velocities.ndim not in (2, 3) or velocities.shape[-1] != ARM_DOF or \
                velocities.shape[-2] < 1:
            raise ValueError(f'history velocities must have shape [P, {ARM_DOF}] or '
                             f'[B, P, {ARM_DOF}] with P >= 1, got '
                             f'{list(velocities.shape)}')
        expected = velocities.shape[:-2] + (velocities.shape[-2] + 1, ARM_DOF)
        if positions.shape != expected:
            raise ValueError(f'history positions must have shape {list(expected)} (one more '
                             f'step than the velocities {list(velocities.shape)}), got '
                             f'{list(positions.shape)}')
        for name, array in (('velocities', velocities), ('positions', positions)):
            if not np.all(np.isfinite(array)):
                raise ValueError(f'history {name} hold NaN or Inf')
        object.__setattr__(self, 'velocities', velocities)
        object.__setattr__(self, 'positions', positions)

    @property
    def steps(self) -> int:
        """Return the number of previous steps P."""
        return int(self.velocities.shape[-2])

    def last(self, steps: int) -> 'AdapterHistory':
        """Return the history of the last ``min(steps, P)`` steps (``steps`` >= 1)."""
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f'steps must be an int >= 1, got {steps!r}')
        keep = min(steps, self.steps)
        return AdapterHistory(self.velocities[..., -keep:, :],
                              self.positions[..., -keep - 1:, :])


class HistoryBuffer:
    """The last P commands a caller executed and the P + 1 joint positions around them.

    A caller that runs an adapter chunk after chunk (one robot, unbatched) starts it at
    the episode's first joints (:meth:`reset`), records each executed chunk's commands
    and the positions it reported after them (:meth:`record`), and passes
    :meth:`history` to the next prediction. Until P steps have been recorded the
    history holds the fewer steps there are (none right after :meth:`reset`: the
    adapter then predicts as without a history); with P = 0 it is always None.
    """

    def __init__(self, steps: int) -> None:
        """Keep at most ``steps`` (P >= 0) commands; starts empty (no position)."""
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
            raise ValueError(f'history steps must be an int >= 0, got {steps!r}')
        self._steps = steps
        self._velocities = np.zeros((0, ARM_DOF))
        self._positions = np.zeros((0, ARM_DOF))

    @property
    def steps(self) -> int:
        """Return P, the most commands kept."""
        return self._steps

    def reset(self, q0: np.ndarray) -> None:
        """Forget everything; the next chunk starts at ``q0`` [7] (rad)."""
        q0 = np.array(q0, dtype=np.float64).reshape(-1)
        if q0.shape != (ARM_DOF,) or not np.all(np.isfinite(q0)):
            raise ValueError(f'q0 must be {ARM_DOF} finite joint positions, got {q0!r}')
        self._velocities = np.zeros((0, ARM_DOF))
        self._positions = q0[None]

    def record(self, velocities: np.ndarray, positions: np.ndarray) -> None:
        """Append executed commands [n, 7] and the positions [n, 7] reported after each.

        Raises:
            ValueError: no :meth:`reset` before, or shapes that differ or are not [n, 7].

        """
        velocities = np.array(velocities, dtype=np.float64)
        positions = np.array(positions, dtype=np.float64)
        if len(self._positions) == 0:
            raise ValueError('reset the history buffer with the first joints before recording')
        if velocities.ndim != 2 or velocities.shape[1] != ARM_DOF or \
                positions.shape != velocities.shape:
            raise ValueError(f'record needs velocities and positions of one shape [n, '
                             f'{ARM_DOF}], got {list(velocities.shape)} and '
                             f'{list(positions.shape)}')
        velocities = np.concatenate([self._velocities, velocities])
        positions = np.concatenate([self._positions, positions])
        self._velocities = velocities[max(0, len(velocities) - self._steps):]
        self._positions = positions[max(0, len(positions) - self._steps - 1):]

    def history(self) -> Optional['AdapterHistory']:
        """Return what was recorded (up to P steps), or None when it holds no step."""
        if self._steps == 0 or len(self._velocities) == 0:
            return None
        return AdapterHistory(self._velocities, self._positions)


def check_history(q0: np.ndarray, history: Optional[AdapterHistory],
                  batched: bool) -> Optional[AdapterHistory]:
    """Validate a history against validated q0 [B, 7]; return it batched ([B, P, 7]).

    Raises:
        ValueError: not an :class:`AdapterHistory`, a batch layout or size that
            differs from q0's, or a last position farther than
            :data:`HISTORY_TOLERANCE_RAD` from q0.

    """
    if history is None:
        return None
    if not isinstance(history, AdapterHistory):
        raise ValueError(f'history must be an AdapterHistory or None, got '
                         f'{type(history).__name__}')
    if (history.velocities.ndim == 3) != batched:
        raise ValueError(f'history velocities of shape {list(history.velocities.shape)} '
                         f'do not match q0 of shape {list(q0.shape if batched else q0[0].shape)}')
    if not batched:
        history = AdapterHistory(history.velocities[None], history.positions[None])
    if history.velocities.shape[0] != q0.shape[0]:
        raise ValueError(f'batch sizes differ: q0 {list(q0.shape)}, history velocities '
                         f'{list(history.velocities.shape)}')
    gap = float(np.max(np.abs(history.positions[:, -1] - q0)))
    if gap > HISTORY_TOLERANCE_RAD:
        raise ValueError(f'the last position of the history is {gap:.3g} rad from q0 (it '
                         'must be the chunk start)')
    return history


class JointVelocityAdapter(abc.ABC):
    """Predicts measured joint positions from DROID joint-velocity commands.

    Attributes:
        name: short name of the adapter kind (``naive``, ``tracking``, ...).

    """

    name: str = 'adapter'

    @property
    def history_steps(self) -> int:
        """Return the previous steps P of history the adapter uses (0: it ignores one)."""
        return 0

    def predict(self, q0: np.ndarray, velocities: np.ndarray,
                history: Optional[AdapterHistory] = None) -> np.ndarray:
        """Joint positions [N, 7] or [B, N, 7], rad, after each command.

        Args:
            q0: measured joint positions [7] or [B, 7], rad, when velocity 0 is sent.
            velocities: DROID-normalised joint velocities [N, 7] or [B, N, 7].
            history: optional, what came before the chunk (:class:`AdapterHistory`,
                unbatched with q0 [7], batched [B, ...] with q0 [B, 7]); adapters that
                do not use it ignore it.

        Returns:
            float64 positions; row i is the measured position one control step after
            velocity i was applied (steps 1..N).

        Raises:
            ValueError: inputs of the wrong shape or holding NaN or Inf, or a history
                that does not end at q0.

        """
        q0, velocities, batched = check_inputs(q0, velocities)
        history = check_history(q0, history, batched)
        if history is None:
            positions = self._predict(q0, velocities)
        else:
            positions = self._predict_with_history(q0, velocities, history)
        positions = np.asarray(positions, dtype=np.float64)
        return positions if batched else positions[0]

    @abc.abstractmethod
    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, N, 7] from validated q0 [B, 7] and velocities [B, N, 7]."""

    def _predict_with_history(self, q0: np.ndarray, velocities: np.ndarray,
                              history: AdapterHistory) -> np.ndarray:
        """Positions [B, N, 7] given a validated batched history; ignores it by default."""
        return self._predict(q0, velocities)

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
