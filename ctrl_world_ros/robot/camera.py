"""Pinhole intrinsics and calibration of a view; projection, pixel rays, triangulation.

A calibrated DROID rig knows, per camera, its intrinsics and where its optical frame sits
in the robot base frame (exterior cameras: fixed extrinsics; the wrist camera: the flange
pose times the hand-eye transform). Plain numpy; no simulator, no ROS.
"""

from dataclasses import dataclass, field
import math
from typing import Mapping, Sequence, Tuple

import numpy as np

VIEWS = ('exterior_1', 'exterior_2', 'wrist')
"""Camera views of a DROID rig, in the order of the world model's views."""

HORIZONTAL_FOV_DEG = 100.0
"""Horizontal field of view of the stand-in pinhole model: about a ZED 2 at HD720.

A world model has no camera calibration; this is a plausible stand-in so that tools that
need a ``CameraInfo`` work. Do not use it for metric reconstruction.
"""


def pinhole_intrinsics(height: int, width: int,
                       horizontal_fov_deg: float = HORIZONTAL_FOV_DEG) -> np.ndarray:
    """Return the 3x3 camera matrix K of a square-pixel pinhole with its centre mid-image."""
    focal = (width / 2.0) / math.tan(math.radians(horizontal_fov_deg) / 2.0)
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of one view (pixels; pixel (0, 0) = centre of the top-left pixel).

    Attributes:
        width: image width, pixels.
        height: image height, pixels.
        fx: focal length along x, pixels.
        fy: focal length along y, pixels.
        cx: principal point x, pixels.
        cy: principal point y, pixels.

    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fovy(cls, fovy_deg: float, width: int, height: int) -> 'CameraIntrinsics':
        """Intrinsics of a MuJoCo camera with vertical field of view ``fovy_deg`` degrees."""
        focal = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
        return cls(width=width, height=height, fx=focal, fy=focal, cx=(width - 1) / 2,
                   cy=(height - 1) / 2)

    @property
    def matrix(self) -> np.ndarray:
        """Return the camera matrix K [3, 3]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def camera_info(self) -> dict:
        """Fields of a ``sensor_msgs/CameraInfo`` (K, D, R, P row-major lists, no ROS)."""
        k = self.matrix
        p = np.concatenate([k, np.zeros((3, 1))], axis=1)
        return {'width': self.width, 'height': self.height, 'distortion_model': 'plumb_bob',
                'd': [0.0] * 5, 'k': k.ravel().tolist(), 'r': np.eye(3).ravel().tolist(),
                'p': p.ravel().tolist()}


@dataclass(frozen=True)
class CameraCalibration(CameraIntrinsics):
    """Pinhole calibration of one view (no distortion), as a calibrated DROID rig has.

    The intrinsics (width, height, fx, fy, cx, cy: :class:`CameraIntrinsics`, validated
    here) and where the camera is.

    Attributes:
        pose: [4, 4] optical frame (x right, y down, z forward) in the robot base frame, m.

    """

    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        """Validate the sizes, focal lengths and the pose matrix."""
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f'image size must be positive, got {self.width}x{self.height}')
        for name in ('fx', 'fy', 'cx', 'cy'):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f'{name} must be finite, got {getattr(self, name)!r}')
        if float(self.fx) <= 0 or float(self.fy) <= 0:
            raise ValueError(f'focal lengths must be positive, got {self.fx}, {self.fy}')
        pose = np.asarray(self.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f'pose must be a finite 4x4 matrix, got shape {pose.shape}')
        object.__setattr__(self, 'pose', pose)

    def resized(self, width: int, height: int) -> 'CameraCalibration':
        """Return the calibration of the same camera for images resized to width x height."""
        sx, sy = width / self.width, height / self.height
        return CameraCalibration(width=int(width), height=int(height), fx=self.fx * sx,
                                 fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                                 cy=(self.cy + 0.5) * sy - 0.5, pose=self.pose)

    def to_dict(self) -> dict:
        """Return a JSON-ready dict (inverse of :meth:`from_dict`)."""
        return {'width': int(self.width), 'height': int(self.height), 'fx': float(self.fx),
                'fy': float(self.fy), 'cx': float(self.cx), 'cy': float(self.cy),
                'pose': self.pose.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping) -> 'CameraCalibration':
        """Build a calibration from :meth:`to_dict` output."""
        try:
            return cls(width=int(data['width']), height=int(data['height']),
                       fx=float(data['fx']), fy=float(data['fy']), cx=float(data['cx']),
                       cy=float(data['cy']), pose=np.asarray(data['pose'], dtype=np.float64))
        except KeyError as error:
            raise ValueError(f'camera calibration lacks {error.args[0]!r}') from error


def project_points(calibration: CameraCalibration,
                   points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Pixels [..., 2] (u, v) and optical depths [...] (m) of base-frame points [..., 3]."""
    points = np.asarray(points, dtype=np.float64)
    local = (points - calibration.pose[:3, 3]) @ calibration.pose[:3, :3]
    depth = local[..., 2]
    safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
    uv = np.stack([calibration.fx * local[..., 0] / safe + calibration.cx,
                   calibration.fy * local[..., 1] / safe + calibration.cy], axis=-1)
    return uv, depth


def pixel_rays(calibration: CameraCalibration,
               pixels: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Rays of pixels [..., 2] (u, v): origin [3] and unit directions [..., 3], base frame."""
    pixels = np.asarray(pixels, dtype=np.float64)
    local = np.stack([(pixels[..., 0] - calibration.cx) / calibration.fx,
                      (pixels[..., 1] - calibration.cy) / calibration.fy,
                      np.ones(pixels.shape[:-1])], axis=-1)
    directions = local @ calibration.pose[:3, :3].T
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    return calibration.pose[:3, 3].copy(), directions


def plane_homography_pencil(target: CameraCalibration,
                            current: CameraCalibration) -> Tuple[np.ndarray, np.ndarray]:
    """Return (H0, H1) [3, 3]: target pixels -> current pixels via the plane z = h is H0 + h H1.

    A pixel's ray from the target camera meets the plane; that point is projected into the
    current camera (up to scale: normalise by the last entry). Both calibrations are in
    the base frame, the same image size.
    """
    left = current.matrix @ current.pose[:3, :3].T
    right = target.pose[:3, :3] @ np.linalg.inv(target.matrix)
    o_t, o_c = target.pose[:3, 3], current.pose[:3, 3]
    inner = np.outer(o_t - o_c, [0.0, 0.0, 1.0]) - o_t[2] * np.eye(3)
    return left @ inner @ right, left @ right


def plane_homography(target: CameraCalibration, current: CameraCalibration,
                     plane_z: float = 0.0) -> np.ndarray:
    """Return H [3, 3] mapping target-camera pixels to current-camera pixels via z = plane_z.

    :func:`plane_homography_pencil` at ``plane_z``, normalised.
    """
    base, slope = plane_homography_pencil(target, current)
    matrix = base + float(plane_z) * slope
    return matrix / matrix[2, 2] if abs(matrix[2, 2]) > 1e-12 else matrix


def triangulate(origins: Sequence[np.ndarray],
                directions: Sequence[np.ndarray]) -> Tuple[np.ndarray, float]:
    """Least-squares point [3] nearest to two or more rays, and its RMS distance to them (m).

    Raises:
        ValueError: fewer than two rays, or (nearly) parallel rays.

    """
    if len(origins) < 2 or len(origins) != len(directions):
        raise ValueError(f'need two or more rays, got {len(origins)}')
    system = np.zeros((3, 3))
    rhs = np.zeros(3)
    projectors = []
    for origin, direction in zip(origins, directions):
        direction = np.asarray(direction, dtype=np.float64)
        direction = direction / np.linalg.norm(direction)
        projector = np.eye(3) - np.outer(direction, direction)
        projectors.append((projector, np.asarray(origin, dtype=np.float64)))
        system += projector
        rhs += projector @ origin
    if np.linalg.cond(system) > 1e8:
        raise ValueError('the rays are (nearly) parallel')
    point = np.linalg.solve(system, rhs)
    residual = math.sqrt(np.mean([float(np.sum((p @ (point - o)) ** 2))
                                  for p, o in projectors]))
    return point, residual


@dataclass(frozen=True)
class RigCalibration:
    """The calibration of every view of a rig, some of them carried by the flange.

    Attributes:
        cameras: one calibration per view, in view order. For a fixed camera ``pose`` is
            its optical frame in the robot base frame; for a camera on the flange (the
            wrist camera) it is the optical frame in the flange frame (hand-eye).
        on_flange: per view, whether the camera rides on the flange.

    """

    cameras: Tuple[CameraCalibration, ...]
    on_flange: Tuple[bool, ...]

    def __post_init__(self) -> None:
        """Check that there is one flag per camera."""
        cameras = tuple(self.cameras)
        flags = tuple(bool(flag) for flag in self.on_flange)
        if not cameras or len(cameras) != len(flags):
            raise ValueError(f'need one on_flange flag per camera, got {len(cameras)} cameras '
                             f'and {len(flags)} flags')
        if not all(isinstance(camera, CameraCalibration) for camera in cameras):
            raise ValueError('cameras must be CameraCalibration instances')
        object.__setattr__(self, 'cameras', cameras)
        object.__setattr__(self, 'on_flange', flags)

    @property
    def num_views(self) -> int:
        """Return the number of views."""
        return len(self.cameras)

    def resized(self, width: int, height: int) -> 'RigCalibration':
        """Return the rig for images resized to width x height (every view)."""
        return RigCalibration(tuple(c.resized(width, height) for c in self.cameras),
                              self.on_flange)

    def at(self, flange: np.ndarray) -> Tuple[CameraCalibration, ...]:
        """Return every view's calibration in the base frame with the flange at ``flange``.

        Args:
            flange: [4, 4] flange pose in the base frame, m.

        """
        flange = np.asarray(flange, dtype=np.float64)
        return tuple(CameraCalibration(c.width, c.height, c.fx, c.fy, c.cx, c.cy,
                                       flange @ c.pose) if attached else c
                     for c, attached in zip(self.cameras, self.on_flange))

    def to_dict(self) -> dict:
        """Return a JSON-ready dict (inverse of :meth:`from_dict`)."""
        return {'cameras': [c.to_dict() for c in self.cameras],
                'on_flange': list(self.on_flange)}

    @classmethod
    def from_dict(cls, data: Mapping) -> 'RigCalibration':
        """Build a rig from :meth:`to_dict` output."""
        try:
            return cls(tuple(CameraCalibration.from_dict(c) for c in data['cameras']),
                       tuple(data['on_flange']))
        except (KeyError, TypeError) as error:
            raise ValueError(f'rig calibration is malformed: {error}') from error
