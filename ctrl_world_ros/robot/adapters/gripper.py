"""How the Franka gripper follows DROID's gripper position commands (0 open .. 1 closed).

Part of the physical adapter (:mod:`~ctrl_world_ros.robot.adapters.impedance`), fit on
DROID episodes by a grid search over a delay, a gain and a rate limit.
"""

from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np

from ctrl_world_ros.robot.adapters.base import CHUNK_STEPS
from ctrl_world_ros.robot.episode import RecordedEpisode

GRIPPER_DELAYS = (0, 1, 2, 3)
"""Gripper command delays tried by :meth:`GripperModel.fit`, control steps."""

GRIPPER_GAINS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.7, 1.0)
"""Fractions of the gap closed per step tried by :meth:`GripperModel.fit`."""

GRIPPER_RATES = (0.03, 0.05, 0.07, 0.1, 0.15, 1.0)
"""Largest gripper position changes per step tried by :meth:`GripperModel.fit`."""


@dataclass(frozen=True)
class GripperModel:
    """How the gripper follows its position commands (0 open .. 1 closed).

    ``g[t+1] = g[t] + clip(gain (c[t - delay] - g[t]), -rate, rate)``, the commands
    before a chunk being its first one.

    Attributes:
        delay: command delay, control steps (>= 0).
        gain: fraction of the gap to the command closed per step, in (0, 1].
        rate: largest position change per step, > 0.

    """

    delay: int = 1
    gain: float = 0.3
    rate: float = 1.0

    def __post_init__(self) -> None:
        """Validate the delay, gain and rate."""
        if not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f'gripper delay must be an int >= 0, got {self.delay!r}')
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f'gripper gain must be in (0, 1], got {self.gain!r}')
        if not self.rate > 0.0:
            raise ValueError(f'gripper rate must be > 0, got {self.rate!r}')

    def predict(self, g0: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """Gripper positions [..., N] after each of the commands [..., N] from g0 [...].

        Raises:
            ValueError: shapes that disagree, no step, or NaN or Inf.

        """
        g0 = np.asarray(g0, dtype=np.float64)
        commands = np.clip(np.asarray(commands, dtype=np.float64), 0.0, 1.0)
        if commands.ndim != g0.ndim + 1 or commands.shape[:-1] != g0.shape or \
                commands.shape[-1] == 0:
            raise ValueError(f'gripper commands of shape {list(commands.shape)} do not '
                             f'follow positions of shape {list(g0.shape)} (expected '
                             f'[..., N], N >= 1)')
        if not (np.all(np.isfinite(g0)) and np.all(np.isfinite(commands))):
            raise ValueError('gripper positions or commands hold NaN or Inf')
        first = np.repeat(commands[..., :1], self.delay, axis=-1)
        delayed = np.concatenate([first, commands], axis=-1)
        g = g0.copy()
        out = np.empty(commands.shape)
        for t in range(commands.shape[-1]):
            g = g + np.clip(self.gain * (delayed[..., t] - g), -self.rate, self.rate)
            out[..., t] = g
        return out

    @classmethod
    def fit(cls, episodes: Sequence[RecordedEpisode]) -> 'GripperModel':
        """Choose delay, gain and rate on a grid by the chunks' gripper MAE.

        Raises:
            ValueError: no 15-step chunk in the episodes.

        """
        g0, commands, targets = gripper_chunks(episodes, stride=1)
        if len(g0) == 0:
            raise ValueError('no 15-step chunk to fit the gripper model on')
        candidates = [cls(d, k, r) for d in GRIPPER_DELAYS for k in GRIPPER_GAINS
                      for r in GRIPPER_RATES]
        errors = [np.mean(np.abs(c.predict(g0, commands) - targets)) for c in candidates]
        return candidates[int(np.argmin(errors))]


def gripper_chunks(episodes: Sequence[RecordedEpisode], stride: int = 5,
                   horizon: int = CHUNK_STEPS) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gripper chunks as :func:`extract_chunks` cuts joint chunks.

    Returns:
        (g0 [M], commands [M, N], targets [M, N]): the measured position at each
        start s, the commands of steps s .. s+N-1, the positions of steps s+1 .. s+N.

    """
    g0, commands, targets = [], [], []
    for episode in episodes:
        g, c = episode.gripper_position, episode.gripper_action
        for s in range(0, len(g) - horizon, stride):
            g0.append(g[s])
            commands.append(c[s:s + horizon])
            targets.append(g[s + 1:s + horizon + 1])
    if not g0:
        return np.zeros(0), np.zeros((0, horizon)), np.zeros((0, horizon))
    return np.array(g0), np.array(commands), np.array(targets)
