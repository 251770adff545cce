"""From a chunk of control steps (15 Hz) to model frames (5 Hz) and back.

A chunk holds up to ``chunk_steps`` commands u_0 .. u_{N-1}; applying u_i yields the
robot state of control step i + 1. The model predicts ``num_future`` frames at control
steps ``steps_per_frame, 2 * steps_per_frame, ...`` after the chunk start (with
``future_includes_current`` the first predicted frame is the current one, step 0, as in
the official Ctrl-World layout). Short chunks are padded with hold commands and only
their valid steps are returned. Images for the control steps between predicted frames
are filled by ``hold`` (the latest frame at or before the step) or ``interpolate``
(linear blend of the two neighbouring frames).
"""

from dataclasses import dataclass
from typing import Tuple

import numpy as np

FRAME_FILL_MODES = ('hold', 'interpolate')


@dataclass(frozen=True)
class ChunkConfig:
    """Timing of one chunk.

    Attributes:
        chunk_steps: control steps per chunk (15 = 1 s at 15 Hz).
        steps_per_frame: control steps between model frames (3 = 5 Hz frames).
        num_future: frames the model predicts per chunk.
        future_includes_current: the first predicted frame is the current frame.
        frame_fill: 'hold' or 'interpolate' (images of steps between predicted frames).

    """

    chunk_steps: int = 15
    steps_per_frame: int = 3
    num_future: int = 5
    future_includes_current: bool = False
    frame_fill: str = 'hold'

    def __post_init__(self):
        for name in ('chunk_steps', 'steps_per_frame', 'num_future'):
            if getattr(self, name) < 1:
                raise ValueError(f'{name} must be >= 1, got {getattr(self, name)!r}')
        if self.frame_fill not in FRAME_FILL_MODES:
            raise ValueError(
                f'frame_fill must be one of {FRAME_FILL_MODES}, got {self.frame_fill!r}')
        new_frames = self.num_future - int(self.future_includes_current)
        if new_frames < 1 or new_frames * self.steps_per_frame > self.chunk_steps:
            raise ValueError(
                f'{self.num_future} future frames every {self.steps_per_frame} steps '
                f'(current included: {self.future_includes_current}) do not fit a chunk of '
                f'{self.chunk_steps} steps')

    def future_frame_steps(self) -> np.ndarray:
        """Return the [num_future] control steps (from the chunk start) of predicted frames."""
        first = 0 if self.future_includes_current else 1
        return (np.arange(self.num_future) + first) * self.steps_per_frame


@dataclass(frozen=True)
class PaddedChunk:
    """A chunk padded to full length.

    Attributes:
        velocities: [chunk_steps, 7] DROID-normalised joint velocities.
        gripper: [chunk_steps] gripper position commands, 0 open .. 1 closed.
        num_valid: how many leading steps were commanded (the rest hold still).

    """

    velocities: np.ndarray
    gripper: np.ndarray
    num_valid: int


def pad_chunk(velocities: np.ndarray, gripper: np.ndarray, config: ChunkConfig) -> PaddedChunk:
    """Pad N <= chunk_steps commands ([N, 7] velocities, [N] gripper) with hold commands.

    Hold = zero joint velocity and the last gripper command.
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    gripper = np.asarray(gripper, dtype=np.float64).reshape(-1)
    if velocities.ndim != 2 or velocities.shape[1] != 7:
        raise ValueError(f'chunk velocities must be [N, 7], got shape {velocities.shape}')
    count = velocities.shape[0]
    if not 1 <= count <= config.chunk_steps:
        raise ValueError(
            f'a chunk holds 1 to {config.chunk_steps} steps, got {count}')
    if gripper.shape[0] != count:
        raise ValueError(f'{count} velocity steps but {gripper.shape[0]} gripper commands')
    if not (np.all(np.isfinite(velocities)) and np.all(np.isfinite(gripper))):
        raise ValueError('chunk commands hold NaN or Inf')
    missing = config.chunk_steps - count
    return PaddedChunk(
        velocities=np.concatenate([velocities, np.zeros((missing, 7))]),
        gripper=np.concatenate([gripper, np.full(missing, gripper[-1])]),
        num_valid=count)


def frame_schedule(config: ChunkConfig, num_steps: int) -> Tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """Return how control steps 1..num_steps take their images from the chunk's keyframes.

    Keyframe 0 is the current frame (step 0); keyframes 1..K are the predicted frames that
    lie after step 0 (K = num_future, or num_future - 1 when the first prediction is the
    current frame). Returns ``(lower [N], upper [N], weight [N])``: the image of step s is
    ``(1 - weight) * key[lower] + weight * key[upper]`` (weight is 0 for ``hold``).
    """
    if not 1 <= num_steps <= config.chunk_steps:
        raise ValueError(f'num_steps must be in 1..{config.chunk_steps}, got {num_steps}')
    predicted = config.future_frame_steps()
    key_steps = np.concatenate([[0], predicted[predicted > 0]])
    steps = np.arange(1, num_steps + 1)
    lower = np.searchsorted(key_steps, steps, side='right') - 1
    upper = np.minimum(lower + 1, len(key_steps) - 1)
    if config.frame_fill == 'hold':
        return lower, lower.copy(), np.zeros(num_steps)
    span = key_steps[upper] - key_steps[lower]
    weight = np.where(span > 0, (steps - key_steps[lower]) / np.maximum(span, 1), 0.0)
    return lower, upper, weight
