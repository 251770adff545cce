"""Matches a robot's joint states with one camera image per view by stamp (no rclpy).

The policy client node (``ros/policy_client_node.py``) keeps every joint state and image
message it receives here and builds the policy's observation from the newest complete
match.
"""

from collections import deque
from dataclasses import dataclass
from typing import Any, Deque, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

STATE_DEPTH = 256
"""Joint states kept for matching (17 s at 15 Hz, 0.25 s at 1 kHz)."""
IMAGE_DEPTH = 32
"""Images kept per view for matching."""


@dataclass(frozen=True)
class RobotState:
    """One joint state: arm positions [7], rad, and the gripper (0 open .. 1 closed; None).

    ``gripper`` is None when the message has no finger joint.
    """

    joint_position: np.ndarray
    gripper: Optional[float]


@dataclass(frozen=True)
class SyncedObservation:
    """A joint state and one image message per view that belong together."""

    stamp_ns: int
    state: RobotState
    images: Mapping[str, Any]


class ObservationSync:
    """Matches joint states with one image per view by stamp (no rclpy; not thread-safe).

    An observation is complete at a joint state when every view has an image whose stamp
    is within ``tolerance_ns`` of it (the nearest one is taken). Only the latest
    ``state_depth`` states and ``image_depth`` images per view are kept.
    """

    def __init__(self, views: Sequence[str], tolerance_ns: int,
                 state_depth: int = STATE_DEPTH, image_depth: int = IMAGE_DEPTH):
        """Match the images of ``views`` within ``tolerance_ns`` of a state's stamp."""
        self._views = tuple(views)
        self._tolerance = int(tolerance_ns)
        self._states: Deque[Tuple[int, RobotState]] = deque(maxlen=state_depth)
        self._images: Dict[str, Deque[Tuple[int, Any]]] = {
            view: deque(maxlen=image_depth) for view in self._views}

    def add_state(self, stamp_ns: int, state: RobotState) -> None:
        """Keep a joint state."""
        self._states.append((int(stamp_ns), state))

    def add_image(self, view: str, stamp_ns: int, image: Any) -> None:
        """Keep an image (any payload) of ``view``."""
        self._images[view].append((int(stamp_ns), image))

    def latest_state_ns(self) -> Optional[int]:
        """Return the largest joint-state stamp kept (None if none)."""
        return max((stamp for stamp, _ in self._states), default=None)

    def latest(self, min_stamp_ns: Optional[int] = None) -> Optional[SyncedObservation]:
        """Return the newest complete observation stamped >= ``min_stamp_ns`` (or None)."""
        for stamp, state in sorted(self._states, key=lambda item: item[0], reverse=True):
            if min_stamp_ns is not None and stamp < min_stamp_ns:
                return None
            images = {}
            for view in self._views:
                nearest = min(self._images[view], key=lambda item: abs(item[0] - stamp),
                              default=None)
                if nearest is None or abs(nearest[0] - stamp) > self._tolerance:
                    break
                images[view] = nearest[1]
            else:
                return SyncedObservation(stamp, state, images)
        return None
