"""Whether the gripper's fingers close on an object or come down on it (the grasp fit).

Used by :func:`~ctrl_world_ros.model.composite.held_object.find_held_object` with the
model config's ``grasp_fit``: the object's centre is triangulated from the two fixed views'
masks (:func:`triangulated_centre`), and it is held only if it lies between the open
fingers from FK (:func:`fits_between_fingers`). Plain numpy.
"""

from typing import Optional, Sequence, Tuple

import numpy as np

from ctrl_world_ros.robot.camera import CameraCalibration, pixel_rays, triangulate
from ctrl_world_ros.robot.description import FINGER_PAD_HALF_LENGTH

FINGER_SLIP = 0.003
"""How far (m) a finger may come down on an object's edge and still push it between the
fingers (chosen on the simulator's grasps of selection seeds: from 2 mm on, none of the
67 it held is judged missed from the images)."""


def fits_between_fingers(offset: np.ndarray, closing_axis: np.ndarray, pad_axis: np.ndarray,
                         edge: float, half_opening: float) -> bool:
    """Whether an object of ``edge`` m at ``offset`` [3] m from the grasp point is grasped.

    The open fingers stand ``half_opening`` m either side of the grasp point along the
    unit ``closing_axis`` [3]; their pads reach :data:`FINGER_PAD_HALF_LENGTH` either side
    along the unit ``pad_axis`` [3]. The object is grasped when it lies between the
    fingers (a finger coming down on it stops on its top; by :data:`FINGER_SLIP` on its
    edge, it pushes it in) and some of it faces the pads.
    """
    along = abs(float(np.dot(offset, closing_axis)))
    across = abs(float(np.dot(offset, pad_axis)))
    return along + edge / 2.0 <= half_opening + FINGER_SLIP and \
        across <= edge / 2.0 + FINGER_PAD_HALF_LENGTH


def triangulated_centre(mask: np.ndarray, cameras: Sequence[CameraCalibration],
                        on_flange: Sequence[bool], axis: np.ndarray
                        ) -> Tuple[Optional[np.ndarray], float]:
    """Return the object's centre [3] (m, base frame) from the first two fixed views.

    The point nearest the rays through ``mask`` [V, H, W]'s centroids, and how precise it
    is (m): the larger of the rays' distance there and how far along the unit ``axis``
    [3] it moves when a centroid moves by half a pixel; (None, inf) unless two fixed
    views show the object.
    """
    centroids = []
    for view, camera in enumerate(cameras):
        if not on_flange[view] and mask[view].any():
            rows, cols = np.nonzero(mask[view])
            centroids.append((camera, np.array([cols.mean(), rows.mean()])))
    if len(centroids) < 2:
        return None, float('inf')
    try:
        centre, residual = _nearest_to_rays(centroids[:2])
        spread = 2.0 * residual  # the rays' distance: they miss each other unless one object
        for index in range(2):
            for step in ((0.5, 0.0), (0.0, 0.5)):
                moved = list(centroids[:2])
                moved[index] = (moved[index][0], moved[index][1] + np.array(step))
                other, _ = _nearest_to_rays(moved)
                spread = max(spread, abs(float((other - centre) @ axis)))
    except ValueError:  # (nearly) parallel rays: no depth
        return None, float('inf')
    return centre, spread


def _nearest_to_rays(pixels) -> Tuple[np.ndarray, float]:
    """Return the point [3] nearest the rays of ``pixels`` ((camera, [2] u, v) each).

    With its RMS distance to them (m; for two rays half their distance there);
    :func:`~ctrl_world_ros.robot.camera.triangulate` raises ValueError for parallel rays.
    """
    rays = [pixel_rays(camera, uv) for camera, uv in pixels]
    return triangulate([origin for origin, _ in rays], [direction for _, direction in rays])
