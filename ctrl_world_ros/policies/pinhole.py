"""Pinhole geometry with a :class:`CameraCalibration`: the table plane, the hand-eye pose.

The rays of pixels and their triangulation live with the calibration in
:mod:`ctrl_world_ros.robot.camera` (``pixel_rays``, ``triangulate``) and are imported here
for the perception code.

A calibration's pose is the optical frame (x right, y down, z forward) in the robot base
frame; :func:`ctrl_world_ros.robot.camera.project_points` projects points into it.
:class:`HandEyeCalibration` places the wrist camera on the hand.
"""

from dataclasses import dataclass
import math
from typing import Tuple

import numpy as np

from ctrl_world_ros.policies.base import CameraCalibration
from ctrl_world_ros.robot.camera import pixel_rays, triangulate  # noqa: F401 (re-exported)
from ctrl_world_ros.robot.validation import check_range


def backproject_to_plane(calibration: CameraCalibration, pixels: np.ndarray,
                         height: float) -> np.ndarray:
    """Base-frame points [..., 3] where the rays of pixels [..., 2] meet the plane z = height.

    Rays that do not go down to the plane (parallel or pointing away) give NaN.
    """
    origin, directions = pixel_rays(calibration, pixels)
    dz = directions[..., 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        scale = (height - origin[2]) / dz
    scale = np.where((np.abs(dz) > 1e-9) & (scale > 0), scale, np.nan)
    return origin + scale[..., None] * directions


@dataclass(frozen=True)
class HandEyeCalibration:
    """Where the wrist camera sits on the hand (a rig's hand-eye calibration).

    The camera looks along the flange's +z axis, tilted by ``tilt_deg`` towards the
    fingers, with image right = flange -y; the fingers appear at the bottom.

    Attributes:
        position: (x, y, z) of the optical centre in the flange frame, m.
        tilt_deg: tilt of the optical axis towards the fingers, degrees.
        fovy_deg: vertical field of view, degrees.

    """

    position: Tuple[float, float, float] = (-0.09, 0.0, 0.08)
    tilt_deg: float = 28.0
    fovy_deg: float = 75.0

    def __post_init__(self) -> None:
        """Validate the numbers."""
        if len(self.position) != 3 or not all(abs(float(v)) < 0.5 for v in self.position):
            raise ValueError(f'position must be 3 numbers within 0.5 m, got {self.position!r}')
        check_range('tilt_deg', self.tilt_deg, -80.0, 80.0)
        check_range('fovy_deg', self.fovy_deg, 10.0, 150.0)

    def optical_in_flange(self) -> np.ndarray:
        """Pose [4, 4] of the optical frame (x right, y down, z forward) in the flange frame."""
        tilt = math.radians(self.tilt_deg)
        x_axis = np.array([0.0, -1.0, 0.0])
        up = np.array([-math.cos(tilt), 0.0, math.sin(tilt)])
        forward = np.cross(up, x_axis)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x_axis, -up, forward], axis=1)
        pose[:3, 3] = self.position
        return pose

    def calibration(self, flange: np.ndarray, width: int, height: int) -> CameraCalibration:
        """Wrist calibration of an image of width x height with the flange at ``flange`` [4, 4]."""
        focal = 0.5 * height / math.tan(math.radians(self.fovy_deg) / 2)
        return CameraCalibration(width=width, height=height, fx=focal, fy=focal,
                                 cx=(width - 1) / 2, cy=(height - 1) / 2,
                                 pose=flange @ self.optical_in_flange())
