"""Camera placement, intrinsics / extrinsics and offscreen rendering of the DROID views.

Views: ``exterior_1`` (left of the robot, +y), ``exterior_2`` (right, -y), both placed
per episode at random within a DROID-like range and looking at the workspace, and
``wrist`` (fixed on the hand, looking past the fingers). Images are RGB uint8
[H, W, 3], 192 x 320 by default, rendered without shadows, reflections or
anti-aliasing (speed).

Frames: poses are given in the robot base frame (= the simulator's world frame) for
the *optical* frame of each camera (OpenCV / ROS ``*_optical_frame`` convention: x
right, y down, z forward), so that a base-frame point p projects to pixel
``K @ (R^T (p - t))`` (divided by depth), with pixel (0, 0) the centre of the top-left
pixel. Pinhole, no distortion.

Rendering needs an OpenGL backend; :mod:`ctrl_world_ros.sim` sets ``MUJOCO_GL=egl``
when it is unset, before mujoco is imported.
"""

from dataclasses import dataclass, field
import math
from typing import Dict, Sequence, Tuple

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ctrl_world_ros.robot.camera import CameraIntrinsics, VIEWS
from ctrl_world_ros.robot.validation import check_range

EXTERIOR_VIEWS = VIEWS[:2]
"""Names of the exterior cameras (left, right): the first two of the rig's ``VIEWS``."""

_OPTICAL_FROM_MUJOCO = np.diag([1.0, -1.0, -1.0])


def _range(name: str, value: Tuple[float, float], low: float, high: float) -> None:
    if (len(value) != 2 or not all(isinstance(v, (int, float)) for v in value)
            or not low <= value[0] <= value[1] <= high):
        raise ValueError(f'{name} must be (min, max) with {low} <= min <= max <= {high}, '
                         f'got {value!r}')


@dataclass(frozen=True)
class CameraRandomization:
    """Per-episode range of the exterior camera poses (DROID-like: left and right).

    Camera position = look-at point + distance * (cos(el) cos(az), cos(el) sin(az),
    sin(el)). ``exterior_1`` draws az from ``azimuth``; ``exterior_2`` from its mirror
    image (-azimuth), i.e. the right side of the robot.

    Attributes:
        distance: distance from the look-at point, m.
        azimuth: azimuth of exterior_1 about the look-at point from the robot's +x, deg.
        elevation: elevation above the look-at point, deg.
        look_at: nominal look-at point in the base frame, m.
        look_at_jitter: uniform jitter of the look-at point in x and y (half in z), m.
        roll: uniform roll jitter about the optical axis, +- deg.

    """

    distance: Tuple[float, float] = (0.6, 1.2)
    azimuth: Tuple[float, float] = (35.0, 110.0)
    elevation: Tuple[float, float] = (20.0, 50.0)
    look_at: Tuple[float, float, float] = (0.5, 0.0, 0.05)
    look_at_jitter: float = 0.08
    roll: float = 3.0

    def __post_init__(self) -> None:
        """Validate the ranges."""
        _range('distance', self.distance, 0.2, 5.0)
        _range('azimuth', self.azimuth, -180.0, 180.0)
        _range('elevation', self.elevation, 0.0, 89.0)
        if len(self.look_at) != 3 or not all(math.isfinite(v) for v in self.look_at):
            raise ValueError(f'look_at must be 3 finite numbers (m), got {self.look_at!r}')
        check_range('look_at_jitter', self.look_at_jitter, 0.0, 0.5, ' m')
        check_range('roll', self.roll, 0.0, 45.0, ' deg')


@dataclass(frozen=True)
class CameraPose:
    """A camera pose from a position, a look-at point and a roll.

    Attributes:
        position: [3] optical centre in the base frame, m.
        look_at: [3] point on the optical axis, m.
        roll: rotation about the optical axis, rad.

    """

    position: Tuple[float, float, float]
    look_at: Tuple[float, float, float]
    roll: float = 0.0

    def __post_init__(self) -> None:
        """Validate that the camera does not look at its own position or straight down."""
        forward = np.subtract(self.look_at, self.position)
        if np.linalg.norm(forward) < 1e-6:
            raise ValueError(f'camera at {self.position!r} looks at itself')
        if np.linalg.norm(np.cross(forward / np.linalg.norm(forward), [0, 0, 1])) < 1e-3:
            raise ValueError(f'camera at {self.position!r} looks straight up or down')

    def optical_rotation(self) -> np.ndarray:
        """Rotation [3, 3] of the optical frame (x right, y down, z forward) in the base."""
        forward = np.subtract(self.look_at, self.position)
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        rotation = np.stack([right, down, forward], axis=1)
        return rotation @ Rotation.from_rotvec([0.0, 0.0, self.roll]).as_matrix()

    def mujoco_quat(self) -> np.ndarray:
        """Return the MuJoCo camera quaternion [4] (w, x, y, z): x right, y up, view along -z."""
        x, y, z, w = Rotation.from_matrix(
            self.optical_rotation() @ _OPTICAL_FROM_MUJOCO).as_quat()
        return np.array([w, x, y, z])


def sample_exterior_poses(rng: np.random.Generator,
                          randomization: CameraRandomization = CameraRandomization()
                          ) -> Dict[str, CameraPose]:
    """Draw the poses of ``exterior_1`` (left) and ``exterior_2`` (right) for an episode."""
    poses = {}
    for name, side in zip(EXTERIOR_VIEWS, (1.0, -1.0)):
        jitter = rng.uniform(-1.0, 1.0, size=3) * randomization.look_at_jitter
        jitter[2] *= 0.5
        look_at = np.asarray(randomization.look_at) + jitter
        distance = rng.uniform(*randomization.distance)
        azimuth = side * math.radians(rng.uniform(*randomization.azimuth))
        elevation = math.radians(rng.uniform(*randomization.elevation))
        roll = math.radians(rng.uniform(-randomization.roll, randomization.roll))
        offset = distance * np.array([math.cos(elevation) * math.cos(azimuth),
                                      math.cos(elevation) * math.sin(azimuth),
                                      math.sin(elevation)])
        poses[name] = CameraPose(tuple(look_at + offset), tuple(look_at), roll)
    return poses


def project(points: np.ndarray, intrinsics: CameraIntrinsics,
            pose: np.ndarray) -> np.ndarray:
    """Project base-frame points [..., 3] (m) to pixels [..., 2] (u, v) and depth [...].

    ``pose`` is the optical frame's pose in the base frame [4, 4]. Returns [..., 3]:
    u, v (pixels) and the depth z (m; points behind the camera have z <= 0).
    """
    points = np.asarray(points, dtype=np.float64)
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    z = local[..., 2]
    safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
    u = intrinsics.fx * local[..., 0] / safe + intrinsics.cx
    v = intrinsics.fy * local[..., 1] / safe + intrinsics.cy
    return np.stack([u, v, z], axis=-1)


def backproject(pixels: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics,
                pose: np.ndarray) -> np.ndarray:
    """Base-frame points [..., 3] (m) of pixels [..., 2] (u, v) at optical depths [...] (m)."""
    pixels = np.asarray(pixels, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    x = (pixels[..., 0] - intrinsics.cx) / intrinsics.fx * depth
    y = (pixels[..., 1] - intrinsics.cy) / intrinsics.fy * depth
    local = np.stack([x, y, depth], axis=-1)
    return local @ pose[:3, :3].T + pose[:3, 3]


@dataclass(frozen=True)
class RenderConfig:
    """What and how to render.

    Attributes:
        width: image width, pixels.
        height: image height, pixels.
        views: views to render, a subset of :data:`VIEWS`.

    """

    width: int = 320
    height: int = 192
    views: Tuple[str, ...] = field(default=VIEWS)

    def __post_init__(self) -> None:
        """Validate the size and the view names."""
        for name in ('width', 'height'):
            value = getattr(self, name)
            if not isinstance(value, int) or not 8 <= value <= 4096:
                raise ValueError(f'{name} must be an int in [8, 4096] pixels, got {value!r}')
        if not self.views or any(view not in VIEWS for view in self.views):
            raise ValueError(f'views must be a non-empty subset of {VIEWS}, got {self.views!r}')
        if len(set(self.views)) != len(self.views):
            raise ValueError(f'views must not repeat, got {self.views!r}')


class CameraRig:
    """Places the exterior cameras and renders the views of one scene.

    Args:
        model: the compiled scene (its offscreen buffer must fit the image size).
        camera_ids: camera id by view name.
        config: image size and views.

    """

    def __init__(self, model, camera_ids: Dict[str, int], config: RenderConfig) -> None:
        """Create the offscreen renderer (needs an OpenGL context: see MUJOCO_GL)."""
        self._model = model
        self._ids = dict(camera_ids)
        self._config = config
        self._renderer = None
        self._intrinsics = {
            view: CameraIntrinsics.from_fovy(float(model.cam_fovy[self._ids[view]]),
                                             config.width, config.height)
            for view in VIEWS}

    def _ensure_renderer(self):
        if self._renderer is None:
            renderer = mujoco.Renderer(self._model, self._config.height, self._config.width)
            flags = renderer.scene.flags
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_FOG):
                flags[flag] = 0
            self._renderer = renderer
        return self._renderer

    @property
    def config(self) -> RenderConfig:
        """Return the image size and views."""
        return self._config

    def place_exterior(self, poses: Dict[str, CameraPose]) -> None:
        """Move the exterior cameras (takes effect at the next mj_forward / mj_step)."""
        for view, pose in poses.items():
            if view not in EXTERIOR_VIEWS:
                raise ValueError(f'only {EXTERIOR_VIEWS} can be placed, got {view!r}')
            camera = self._ids[view]
            self._model.cam_pos[camera] = pose.position
            self._model.cam_quat[camera] = pose.mujoco_quat()

    def intrinsics(self, view: str) -> CameraIntrinsics:
        """Intrinsics of a view at the configured image size."""
        return self._intrinsics[view]

    def pose(self, data, view: str) -> np.ndarray:
        """Optical-frame pose [4, 4] of a view in the base frame (current ``data``), m."""
        camera = self._ids[view]
        pose = np.eye(4)
        pose[:3, :3] = data.cam_xmat[camera].reshape(3, 3) @ _OPTICAL_FROM_MUJOCO
        pose[:3, 3] = data.cam_xpos[camera]
        return pose

    def render(self, data, views: Sequence[str] = ()) -> Dict[str, np.ndarray]:
        """Render views (default: the configured ones) to RGB uint8 [H, W, 3] arrays."""
        renderer = self._ensure_renderer()
        images = {}
        for view in views or self._config.views:
            renderer.update_scene(data, camera=self._ids[view])
            images[view] = renderer.render()
        return images

    def close(self) -> None:
        """Free the renderer's OpenGL context (rendering again recreates it)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
