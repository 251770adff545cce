"""Training windows: which frames of an episode form one training sample.

A sample is what the imagination engine feeds the model for one chunk, so training sees
exactly the inference layout: with the current frame ``m`` (frames at 5 Hz), the k
history frames are the stride-mode picks from the memory of frames ``0..m``
(``HistoryConfig.indices``, e.g. the first frame and 16, 12, 8, 4 and 1 frames back) and
the H future frames follow ``m`` (starting at ``m`` itself when the future includes the
current frame, the official layout).
"""

from typing import Sequence

import numpy as np


def history_frames(current: int, indices: Sequence[int]) -> np.ndarray:
    """Return the [k] history frame numbers for current frame ``current``.

    ``indices`` are memory indices: 0 is the first frame, -1 the current one, -j the
    frame j - 1 before it (clamped to 0), as ``rollout.history`` resolves them.
    """
    length = current + 1
    return np.array([0 if index == 0 else max(length + index, 0) for index in indices],
                    dtype=np.int64)


def window_frames(current: int, indices: Sequence[int], num_future: int,
                  future_includes_current: bool) -> np.ndarray:
    """Return the [k + H] frame numbers of the sample whose current frame is ``current``."""
    first = current if future_includes_current else current + 1
    future = first + np.arange(num_future, dtype=np.int64)
    return np.concatenate([history_frames(current, indices), future])


def valid_currents(num_frames: int, num_future: int,
                   future_includes_current: bool) -> np.ndarray:
    """Return every current frame of an episode of ``num_frames`` with a full future."""
    last_future = num_future - 1 if future_includes_current else num_future
    return np.arange(max(num_frames - last_future, 0), dtype=np.int64)
