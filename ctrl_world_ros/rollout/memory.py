"""Bounded memory of the frames an imagined episode has produced so far.

One entry per model frame (5 Hz for DROID): its latent, its 7-D pose and the control step
it belongs to. The episode's first frame stays pinned when old entries are evicted, so
history selection can always return it (the reference code conditions on it).
"""

from collections import deque
from dataclasses import dataclass
from typing import List

import numpy as np
import torch


@dataclass(frozen=True)
class MemoryEntry:
    """One remembered frame.

    Attributes:
        latent: [C, V*h, w] latent of all views stacked along height.
        pose: [7] pose of the frame: flange xyz (m), euler xyz (rad), gripper (0..1).
        step: control step (15 Hz) at which the frame was observed or predicted.

    """

    latent: torch.Tensor
    pose: np.ndarray
    step: int


class FrameMemory:
    """A bounded, time-ordered store of :class:`MemoryEntry` with the first entry pinned."""

    def __init__(self, capacity: int):
        if capacity < 2:
            raise ValueError(f'memory capacity must be >= 2 frames, got {capacity}')
        self._capacity = capacity
        self._first = None
        self._recent = deque(maxlen=capacity - 1)

    @property
    def capacity(self) -> int:
        """Return the largest number of entries kept (the pinned first one included)."""
        return self._capacity

    def __len__(self) -> int:
        return (self._first is not None) + len(self._recent)

    def clear(self) -> None:
        """Forget every entry (a new episode starts)."""
        self._first = None
        self._recent.clear()

    def append(self, entry: MemoryEntry) -> None:
        """Store a new most recent frame; its step must not go back in time."""
        if len(self) and entry.step < self.latest.step:
            raise ValueError(
                f'frame at step {entry.step} is older than the latest one ({self.latest.step})')
        if self._first is None:
            self._first = entry
        else:
            self._recent.append(entry)

    @property
    def first(self) -> MemoryEntry:
        """Return the episode's first frame."""
        self._require_entries()
        return self._first

    @property
    def latest(self) -> MemoryEntry:
        """Return the most recent frame."""
        self._require_entries()
        return self._recent[-1] if self._recent else self._first

    def entries(self) -> List[MemoryEntry]:
        """Return every kept entry, oldest first."""
        return ([self._first] if self._first is not None else []) + list(self._recent)

    def poses(self) -> np.ndarray:
        """Return the [M, 7] poses of :meth:`entries`."""
        return np.stack([entry.pose for entry in self.entries()])

    def _require_entries(self) -> None:
        if self._first is None:
            raise LookupError('the frame memory is empty: reset the episode first')
