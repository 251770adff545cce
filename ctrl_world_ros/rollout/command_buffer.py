"""Batching of streamed robot commands into chunks for the world model (no rclpy).

Commands arrive one control step at a time (joint velocities, a gripper position, or a
combined 8-D DROID action) or as whole chunks. A chunk closes when it is full, when a
whole-chunk command arrives (the partial chunk before it closes first), or when no
command arrived for ``timeout_s`` while the buffer is not empty. Closed chunks wait in a
FIFO queue, so commands that arrive while a chunk is being predicted go to the next
chunk. The queue is bounded; a command that would overflow it is refused with a reason,
never silently dropped. Every refusal or correction is returned as a message for the
caller to log.
"""

from collections import deque
from dataclasses import dataclass, field
import time
from typing import Callable, List, Optional

import numpy as np

from ctrl_world_ros.robot.actions import normalize_joint_velocity, rad_per_s_to_droid
from ctrl_world_ros.robot.validation import check_range

VELOCITY_UNITS = ('droid', 'rad_s')


@dataclass(frozen=True)
class CommandBufferConfig:
    """How commands are batched.

    Attributes:
        chunk_steps: control steps per chunk (15 = 1 s at 15 Hz).
        timeout_s: a non-empty partial chunk closes after this long without commands.
        max_queued_steps: bound on the steps buffered and queued together.
        velocity_units: 'droid' (normalised, [-1, 1]) or 'rad_s'.
        initial_gripper: gripper command used until the first gripper command arrives.

    """

    chunk_steps: int = 15
    timeout_s: float = 0.5
    max_queued_steps: int = 150
    velocity_units: str = 'droid'
    initial_gripper: float = 0.0

    def __post_init__(self):
        if self.chunk_steps < 1:
            raise ValueError(f'chunk_steps must be >= 1, got {self.chunk_steps!r}')
        if not self.timeout_s > 0:
            raise ValueError(f'timeout_s must be > 0, got {self.timeout_s!r}')
        if self.max_queued_steps < self.chunk_steps:
            raise ValueError(f'max_queued_steps ({self.max_queued_steps}) must hold at least '
                             f'one chunk ({self.chunk_steps})')
        if self.velocity_units not in VELOCITY_UNITS:
            raise ValueError(f'velocity_units must be one of {VELOCITY_UNITS}, got '
                             f'{self.velocity_units!r}')
        check_range('initial_gripper', self.initial_gripper, 0.0, 1.0)


@dataclass(frozen=True)
class CommandChunk:
    """A closed chunk of commands.

    Attributes:
        velocities: [N, 7] DROID-normalised joint velocities (N <= chunk_steps).
        gripper: [N] gripper position commands, 0 open .. 1 closed.
        reason: why it closed: 'full', 'chunk_message', 'timeout' or 'flush'.

    """

    velocities: np.ndarray
    gripper: np.ndarray
    reason: str

    @property
    def num_steps(self) -> int:
        """Return the number of commanded steps N."""
        return int(self.velocities.shape[0])


@dataclass
class CommandResult:
    """What happened to one incoming command: accepted steps and messages to log."""

    accepted_steps: int = 0
    warnings: List[str] = field(default_factory=list)


class CommandBuffer:
    """Turns streamed commands into :class:`CommandChunk` objects (see module docstring)."""

    def __init__(self, config: CommandBufferConfig,
                 clock: Callable[[], float] = time.monotonic):
        self._config = config
        self._clock = clock
        self._gripper = config.initial_gripper
        self._steps: List[np.ndarray] = []
        self._grippers: List[float] = []
        self._last_command_time = None
        self._queue = deque()
        self._refused = 0

    @property
    def config(self) -> CommandBufferConfig:
        """Return the configuration."""
        return self._config

    @property
    def refused_commands(self) -> int:
        """Return how many commands were refused since construction."""
        return self._refused

    @property
    def pending_steps(self) -> int:
        """Return the steps buffered in the open chunk plus those in queued chunks."""
        return len(self._steps) + sum(chunk.num_steps for chunk in self._queue)

    def add_velocity(self, velocity) -> CommandResult:
        """Add one control step of 7 joint velocities (with the latest gripper command)."""
        result = CommandResult()
        velocity = self._velocity(velocity, result)
        if velocity is not None and self._room(1, result):
            self._append(velocity, self._gripper)
            result.accepted_steps = 1
        return result

    def add_gripper(self, gripper) -> CommandResult:
        """Set the gripper command applied to the following velocity steps ([1] or scalar)."""
        result = CommandResult()
        value = self._gripper_value(gripper, result)
        if value is not None:
            self._gripper = value
        return result

    def add_action(self, action) -> CommandResult:
        """Add one combined DROID action: 7 joint velocities then the gripper position."""
        result = CommandResult()
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (8,):
            self._refuse(result, f'action must have 8 values, got {action.shape[0]}')
            return result
        velocity = self._velocity(action[:7], result)
        gripper = self._gripper_value(action[7:], result)
        if velocity is not None and gripper is not None and self._room(1, result):
            self._gripper = gripper
            self._append(velocity, gripper)
            result.accepted_steps = 1
        return result

    def add_chunk(self, velocities, gripper=None) -> CommandResult:
        """Add a whole chunk: [N, 7] velocities and optional [N] gripper commands.

        The open partial chunk closes first, then this chunk is queued as its own chunk.
        """
        result = CommandResult()
        velocities = np.asarray(velocities, dtype=np.float64)
        count = velocities.shape[0] if velocities.ndim == 2 else 0
        if velocities.ndim != 2 or velocities.shape[1] != 7 or count < 1:
            self._refuse(result, f'chunk velocities must be [N, 7] with N >= 1, got shape '
                         f'{velocities.shape}')
            return result
        if count > self._config.chunk_steps:
            self._refuse(result, f'chunk of {count} steps is longer than '
                         f'{self._config.chunk_steps}: refused')
            return result
        grippers = (np.full(count, self._gripper) if gripper is None
                    else np.asarray(gripper, dtype=np.float64).reshape(-1))
        if grippers.shape != (count,):
            self._refuse(result, f'{count} chunk steps but {grippers.shape[0]} gripper values')
            return result
        rows = [self._velocity(row, result) for row in velocities]
        values = [self._gripper_value(value, result) for value in grippers]
        if any(row is None for row in rows) or any(value is None for value in values):
            return result
        if not self._room(count, result):
            return result
        self._close('chunk_message')
        self._queue.append(CommandChunk(np.stack(rows), np.asarray(values), 'chunk_message'))
        self._gripper = values[-1]
        self._last_command_time = self._clock()
        result.accepted_steps = count
        return result

    def pop_chunk(self) -> Optional[CommandChunk]:
        """Return the next closed chunk, closing a timed-out partial one; None if none."""
        if (self._steps and self._last_command_time is not None
                and self._clock() - self._last_command_time >= self._config.timeout_s):
            self._close('timeout')
        return self._queue.popleft() if self._queue else None

    def flush(self) -> Optional[CommandChunk]:
        """Close the open partial chunk now and return the next queued chunk."""
        self._close('flush')
        return self._queue.popleft() if self._queue else None

    def clear(self) -> int:
        """Discard everything buffered and queued (episode reset); return the steps lost."""
        lost = self.pending_steps
        self._steps.clear()
        self._grippers.clear()
        self._queue.clear()
        self._gripper = self._config.initial_gripper
        self._last_command_time = None
        return lost

    def _append(self, velocity: np.ndarray, gripper: float) -> None:
        self._steps.append(velocity)
        self._grippers.append(gripper)
        self._last_command_time = self._clock()
        if len(self._steps) == self._config.chunk_steps:
            self._close('full')

    def _close(self, reason: str) -> None:
        if not self._steps:
            return
        self._queue.append(CommandChunk(np.stack(self._steps), np.asarray(self._grippers),
                                        reason))
        self._steps.clear()
        self._grippers.clear()

    def _room(self, steps: int, result: CommandResult) -> bool:
        if self.pending_steps + steps <= self._config.max_queued_steps:
            return True
        self._refuse(result, f'command queue full ({self.pending_steps} steps waiting, '
                     f'limit {self._config.max_queued_steps}): command refused')
        return False

    def _velocity(self, velocity, result: CommandResult) -> Optional[np.ndarray]:
        velocity = np.asarray(velocity, dtype=np.float64).reshape(-1)
        if velocity.shape != (7,):
            return self._refuse(result, f'joint velocity must have 7 values, got '
                                f'{velocity.shape[0]}')
        if not np.all(np.isfinite(velocity)):
            return self._refuse(result, f'joint velocity holds NaN or Inf: {velocity.tolist()}')
        if self._config.velocity_units == 'rad_s':
            velocity = rad_per_s_to_droid(velocity)
        largest = float(np.max(np.abs(velocity)))
        if largest > 1.0:
            result.warnings.append(f'joint velocity out of [-1, 1] (max |v| = {largest:.3f}): '
                                   'rescaled as DROID does')
            velocity = normalize_joint_velocity(velocity)
        return velocity

    def _gripper_value(self, gripper, result: CommandResult) -> Optional[float]:
        values = np.asarray(gripper, dtype=np.float64).reshape(-1)
        if values.shape != (1,):
            return self._refuse(result, f'gripper command must have 1 value, got '
                                f'{values.shape[0]}')
        value = float(values[0])
        if not np.isfinite(value):
            return self._refuse(result, f'gripper command is {value}')
        if not 0.0 <= value <= 1.0:
            result.warnings.append(f'gripper command {value:.3f} clipped to [0, 1]')
            value = min(max(value, 0.0), 1.0)
        return value

    def _refuse(self, result: CommandResult, reason: str) -> None:
        self._refused += 1
        result.warnings.append(reason)
        return None
