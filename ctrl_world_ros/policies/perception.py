"""Perception from images and camera calibration only: instructions, colours, positions.

What a scripted policy (and an image judge) needs to find the tabletop objects of the
simulator's tasks without reading simulator state, so that it works unchanged on
imagined (world-model) images:

- :func:`parse_instruction`: the task, the target colour, the goal and a referring
  relation ('left', 'larger', ...), table-driven from the task templates of
  :mod:`ctrl_world_ros.sim.tasks` (:mod:`ctrl_world_ros.policies.referring` resolves the
  relations);
- :func:`color_mask`: HSV colour segmentation of the scene's object colours, tolerant
  of blur and of small (64 x 96) images; :func:`find_blobs`: connected components;
- :func:`pixel_rays`, :func:`backproject_to_plane`, :func:`triangulate`,
  :func:`project_points`: pinhole geometry with a :class:`CameraCalibration` (pose =
  optical frame, x right, y down, z forward, in the robot base frame);
- :func:`robot_mask`: the pixels the arm covers, from its joints (forward kinematics of
  the URDF collision shapes), so that white arm links are not taken for the bowl;
- :class:`Perception`: fuses the two exterior views into one base-frame estimate with a
  confidence (:class:`ObjectEstimate`; :meth:`Perception.locate_all`: one per object
  when several share a colour), finds flat footprints (towel, square marker) and
  reads the wrist view (its calibration from the joints and the hand-eye calibration).

Units: metres and radians in the robot base frame (table top z = 0); images are RGB
uint8 [H, W, 3]; pixel (0, 0) is the centre of the top-left pixel.
"""

import colorsys
from dataclasses import dataclass
import math
import re
from types import MappingProxyType
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from ctrl_world_ros.policies.base import CameraCalibration, PolicyObservation
from ctrl_world_ros.policies.motion import ArmKinematics
from ctrl_world_ros.robot.arm_geometry import arm_capsules, Capsule, robot_mask  # noqa: F401
from ctrl_world_ros.robot.camera import project_points  # noqa: F401 (re-exported)
from ctrl_world_ros.sim.tasks import SIDES, SIZES, TASKS
from ctrl_world_ros.sim.vocabulary import COLORS, NOVEL_BLOCK_COLORS

EXTERIOR_VIEWS = ('exterior_1', 'exterior_2')
"""The exterior views a policy localises objects in."""

WRIST_VIEW = 'wrist'
"""The wrist view."""

OBJECT_COLORS: Mapping[str, str] = MappingProxyType({
    'bowl': 'white', 'towel': 'purple', 'region': 'orange'})
"""Colour (a key of :data:`ctrl_world_ros.sim.vocabulary.COLORS`) of each non-block object."""

GOAL_KINDS: Mapping[str, str] = MappingProxyType({
    'pick_place': 'bowl', 'place_on_towel': 'towel', 'push_to_region': 'region',
    'stack': 'block', 'pick_place_spatial': 'bowl', 'pick_place_size': 'bowl',
    'pick_place_unseen': 'bowl'})
"""What the goal of each task is: an object name, or 'block' (another block)."""

OBJECT_HEIGHTS: Mapping[str, float] = MappingProxyType({
    'block': 0.025, 'bowl': 0.02, 'towel': 0.003, 'region': 0.001})
"""Height of the point an object's image blob stands for, above the table, m."""

OBJECT_HEIGHT_RANGES: Mapping[str, Tuple[float, float]] = MappingProxyType({
    'block': (-0.02, 0.3), 'bowl': (-0.01, 0.09), 'towel': (-0.02, 0.03),
    'region': (-0.02, 0.03)})
"""Heights (min, max) above the table, m, where a triangulated object may be."""

BLOCK_GOAL = 'block'


# -- instructions ---------------------------------------------------------------------


@dataclass(frozen=True)
class ParsedInstruction:
    """What an instruction asks for.

    Attributes:
        task: the task whose template matched (a key of ``sim.tasks.TASKS``; an
            instruction of ``pick_place``'s form whose colour is one of
            ``NOVEL_BLOCK_COLORS`` is ``pick_place_unseen``).
        target: colour of the block to move (a key of ``COLORS``); '' when the
            instruction names no colour ('left' / 'right': any block).
        goal: 'bowl', 'towel', 'region' or 'block' (put it on another block).
        goal_color: colour of the goal (the other block's for 'block').
        relation: the referring expression that picks the block among the candidates:
            '' (the colour alone), 'left' / 'right' (the block with the largest /
            smallest base-frame y), 'larger' / 'smaller' (of the blocks of the target
            colour); see :mod:`ctrl_world_ros.policies.referring`.

    """

    task: str
    target: str
    goal: str
    goal_color: str
    relation: str = ''

    @property
    def goal_name(self) -> str:
        """Name the goal is located by: the goal block's colour, or the goal object."""
        return self.goal_color if self.goal == BLOCK_GOAL else self.goal


_PLACEHOLDERS: Mapping[str, str] = MappingProxyType({
    'target': '(?P<target>[a-z]+)', 'goal': '(?P<goal>[a-z]+)',
    'side': '(?P<side>' + '|'.join(SIDES) + ')',
    'size': '(?P<size>' + '|'.join(SIZES) + ')'})

_NOVEL_TASKS: Mapping[str, str] = MappingProxyType({'pick_place': 'pick_place_unseen'})
"""The task an instruction of a base task's form is when it names a novel colour."""


def _template_pattern(template: str) -> 're.Pattern':
    parts = re.split(r'(\{[a-z]+\})', template)
    regex = ''.join(_PLACEHOLDERS[part[1:-1]] if part.startswith('{') else
                    r'\s+'.join(re.escape(word) for word in part.split(' '))
                    for part in parts)
    return re.compile(regex.replace(r'\ ', r'\s+'))


_PATTERNS: Tuple[Tuple[str, 're.Pattern'], ...] = tuple(
    (name, _template_pattern(template)) for name, task in sorted(TASKS.items())
    for template in task.templates)


def parse_instruction(instruction: str) -> ParsedInstruction:
    """Parse an instruction of the simulator's tasks (case and spacing insensitive).

    Raises:
        ValueError: no task template matches, or it names an unknown colour.

    """
    text = ' '.join(str(instruction).lower().replace('.', ' ').split())
    for task, pattern in _PATTERNS:
        match = pattern.fullmatch(text)
        if match is None:
            continue
        groups = match.groupdict()
        target = groups.get('target') or ''
        goal = GOAL_KINDS[task]
        goal_color = groups.get('goal') or OBJECT_COLORS.get(goal, '')
        relation = groups.get('side') or groups.get('size') or ''
        for color in ((target, goal_color) if 'target' in groups else (goal_color,)):
            if color not in COLORS:
                raise ValueError(f'instruction {instruction!r} names an unknown colour '
                                 f'{color!r} (known: {", ".join(sorted(COLORS))})')
        if target in NOVEL_BLOCK_COLORS and task in _NOVEL_TASKS:
            task = _NOVEL_TASKS[task]
        return ParsedInstruction(task, target, goal, goal_color, relation)
    examples = '; '.join(TASKS[name].templates[0] for name in sorted(TASKS))
    raise ValueError(f'cannot parse instruction {instruction!r}: it matches no task template '
                     f'(e.g. {examples})')


# -- colours --------------------------------------------------------------------------


@dataclass(frozen=True)
class SegmentationConfig:
    """Colour thresholds (HSV, each in [0, 1]; hue distances in degrees).

    A pixel is of a chromatic colour when its saturation and value are high enough and
    its hue is nearer to that colour's hue than to any other scene colour's, within
    ``max_hue_distance``; white (the bowl) is low saturation and high value.

    Attributes:
        min_saturation: saturation of chromatic pixels (the table has about 0.39).
        orange_min_saturation: saturation of orange pixels (the table's hue is orange's).
        min_value: value of chromatic pixels.
        max_hue_distance: largest hue distance to a colour, degrees.
        white_max_saturation: saturation of white pixels.
        white_min_value: value of white pixels.
        min_blob_fraction: smallest blob, as a fraction of the image area.
        min_blob_pixels: smallest blob in any image, pixels (2: a lone pixel where two
            colours blend, e.g. red next to green looks yellow, is no object).

    """

    min_saturation: float = 0.45
    orange_min_saturation: float = 0.6
    min_value: float = 0.2
    max_hue_distance: float = 22.0
    white_max_saturation: float = 0.16
    white_min_value: float = 0.62
    min_blob_fraction: float = 1.5e-4
    min_blob_pixels: int = 2

    def __post_init__(self) -> None:
        """Validate the thresholds."""
        for name in ('min_saturation', 'orange_min_saturation', 'min_value',
                     'white_max_saturation', 'white_min_value'):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f'{name} must be in [0, 1], got {value!r}')
        if not 1.0 <= self.max_hue_distance <= 90.0:
            raise ValueError(f'max_hue_distance must be in [1, 90] degrees, got '
                             f'{self.max_hue_distance!r}')
        if not 0.0 <= self.min_blob_fraction < 0.1:
            raise ValueError(f'min_blob_fraction must be in [0, 0.1), got '
                             f'{self.min_blob_fraction!r}')
        if isinstance(self.min_blob_pixels, bool) or not isinstance(
                self.min_blob_pixels, int) or self.min_blob_pixels < 1:
            raise ValueError(f'min_blob_pixels must be an int >= 1, got '
                             f'{self.min_blob_pixels!r}')

    def min_area(self, height: int, width: int) -> int:
        """Smallest blob in an image of height x width, pixels."""
        return max(self.min_blob_pixels, int(round(self.min_blob_fraction * height * width)))


_CHROMATIC = tuple(name for name in sorted(COLORS)
                   if colorsys.rgb_to_hsv(*COLORS[name][:3])[1] > 0.3)
_HUES = np.array([360.0 * colorsys.rgb_to_hsv(*COLORS[name][:3])[0] for name in _CHROMATIC])


def to_hsv(image: np.ndarray) -> np.ndarray:
    """HSV float32 [H, W, 3] of an RGB uint8 image: hue in degrees [0, 360), s and v in [0, 1]."""
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
    hsv[..., 0] *= 360.0 / 256.0
    hsv[..., 1:] /= 255.0
    return hsv


def color_mask(hsv: np.ndarray, color: str,
               config: SegmentationConfig = SegmentationConfig()) -> np.ndarray:
    """Bool mask [H, W] of the pixels of ``color`` in an HSV image from :func:`to_hsv`.

    Raises:
        ValueError: ``color`` is not a scene colour.

    """
    if color not in COLORS:
        raise ValueError(f'unknown colour {color!r} (known: {", ".join(sorted(COLORS))})')
    hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    if color not in _CHROMATIC:
        return (saturation <= config.white_max_saturation) & (value >= config.white_min_value)
    distance = np.abs(hue[..., None] - _HUES)
    distance = np.minimum(distance, 360.0 - distance)
    nearest = np.argmin(distance, axis=-1)
    index = _CHROMATIC.index(color)
    minimum = config.orange_min_saturation if color == 'orange' else config.min_saturation
    return ((nearest == index) & (distance[..., index] <= config.max_hue_distance)
            & (saturation >= minimum) & (value >= config.min_value))


@dataclass(frozen=True)
class Blob:
    """A connected region of a mask.

    Attributes:
        area: pixels.
        centroid: (u, v) pixels.
        bbox: (u0, v0, width, height) pixels.

    """

    area: int
    centroid: Tuple[float, float]
    bbox: Tuple[int, int, int, int]


def find_blobs(mask: np.ndarray, min_area: int = 1) -> List[Blob]:
    """Return the connected components (8-connected) of a bool mask [H, W], largest first."""
    count, _, stats, centroids = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8)
    blobs = [Blob(int(stats[i, cv2.CC_STAT_AREA]),
                  (float(centroids[i, 0]), float(centroids[i, 1])),
                  tuple(int(x) for x in stats[i, :4]))
             for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] >= min_area]
    return sorted(blobs, key=lambda blob: -blob.area)


# -- geometry -------------------------------------------------------------------------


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


# -- the arm in the images --------------------------------------------------------------


# -- estimates ------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectEstimate:
    """Where one object is, fused over views.

    Attributes:
        name: a block colour, or 'bowl', 'towel', 'region'.
        position: [3] base frame, m: triangulated from two views, or on the plane of
            the object's assumed height when one view sees it.
        confidence: 0 (guess) .. 1 (both views agree closely).
        views: the views that saw it.
        spread: xy distance between the views' estimates, m (0 with one view).
        area: blob area per view, as a fraction of the image.
        triangulated: [3] the point nearest to both views' blob-centre rays, m (None
            with one view): unlike ``position`` it holds for objects off the table,
            e.g. a stacked block.
        residual: RMS distance of the triangulated point to the rays, m (0 with one view).

    """

    name: str
    position: np.ndarray
    confidence: float
    views: Tuple[str, ...]
    spread: float
    area: Mapping[str, float]
    triangulated: Optional[np.ndarray] = None
    residual: float = 0.0


@dataclass(frozen=True)
class Footprint:
    """A flat object's rectangle on the table (towel, square marker).

    Attributes:
        center: (x, y), m.
        size: (length, width), m (minimum-area rectangle of the seen pixels).
        yaw: rectangle angle about z, rad.
        confidence: as in :class:`ObjectEstimate`.

    """

    center: Tuple[float, float]
    size: Tuple[float, float]
    yaw: float
    confidence: float

    def contains(self, xy: Sequence[float], margin: float = 0.0) -> bool:
        """Whether (x, y) lies inside the rectangle shrunk by ``margin`` m on each side."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = xy[0] - self.center[0], xy[1] - self.center[1]
        local = (c * dx + s * dy, -s * dx + c * dy)
        return (abs(local[0]) < self.size[0] / 2 - margin
                and abs(local[1]) < self.size[1] / 2 - margin)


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
        if not -80.0 <= self.tilt_deg <= 80.0:
            raise ValueError(f'tilt_deg must be in [-80, 80], got {self.tilt_deg!r}')
        if not 10.0 <= self.fovy_deg <= 150.0:
            raise ValueError(f'fovy_deg must be in [10, 150], got {self.fovy_deg!r}')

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


@dataclass(frozen=True)
class PerceptionConfig:
    """How the views are read and fused.

    Attributes:
        segmentation: colour thresholds.
        max_ray_distance: largest RMS distance of two views' blob rays to their
            triangulated point for the blobs to be the same object, m.
        mask_robot: blank the pixels the arm covers (needs the joints).
        robot_margin: radius scale of the arm's capsules in the mask.
        candidates: blobs per view considered when pairing the views.
        prior_radius: with a prior position, blobs farther than this are ignored, m.

    """

    segmentation: SegmentationConfig = SegmentationConfig()
    max_ray_distance: float = 0.02
    mask_robot: bool = True
    robot_margin: float = 1.3
    candidates: int = 3
    prior_radius: float = 0.12

    def __post_init__(self) -> None:
        """Validate the fields."""
        if not isinstance(self.segmentation, SegmentationConfig):
            raise ValueError(f'segmentation must be a SegmentationConfig, got '
                             f'{self.segmentation!r}')
        for name in ('max_ray_distance', 'prior_radius'):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f'{name} must be in (0, 1] m, got {value!r}')
        if not 1.0 <= self.robot_margin <= 3.0:
            raise ValueError(f'robot_margin must be in [1, 3], got {self.robot_margin!r}')
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or not (
                1 <= self.candidates <= 10):
            raise ValueError(f'candidates must be an int in [1, 10], got {self.candidates!r}')
        if not isinstance(self.mask_robot, bool):
            raise ValueError(f'mask_robot must be a bool, got {self.mask_robot!r}')


def object_color(name: str) -> str:
    """Colour of an object name: a block colour is itself; 'bowl' is 'white', etc."""
    if name in OBJECT_COLORS:
        return OBJECT_COLORS[name]
    if name in COLORS:
        return name
    raise ValueError(f'unknown object {name!r} (a colour of {", ".join(sorted(COLORS))} '
                     f'or one of {", ".join(OBJECT_COLORS)})')


def object_height(name: str) -> float:
    """Assumed height of an object's blob point above the table, m."""
    return OBJECT_HEIGHTS.get(name, OBJECT_HEIGHTS['block'])


@dataclass(frozen=True)
class _ViewCandidate:
    view: str
    blob: Blob
    point: np.ndarray
    fraction: float


class Perception:
    """Object positions from the exterior views and the wrist view of an observation.

    Args:
        config: thresholds and fusion settings.
        kinematics: the arm's kinematics (for the robot mask and the wrist camera).
        hand_eye: the wrist camera's calibration on the hand.

    """

    def __init__(self, config: PerceptionConfig = PerceptionConfig(),
                 kinematics: Optional[ArmKinematics] = None,
                 hand_eye: HandEyeCalibration = HandEyeCalibration()) -> None:
        """Keep the parts; precompute the arm's capsules."""
        if not isinstance(config, PerceptionConfig):
            raise ValueError(f'config must be a PerceptionConfig, got {config!r}')
        self._config = config
        self._kinematics = ArmKinematics() if kinematics is None else kinematics
        self._hand_eye = hand_eye
        self._capsules = arm_capsules(self._kinematics.description, self._kinematics.tcp_offset)

    @property
    def config(self) -> PerceptionConfig:
        """Return the configuration."""
        return self._config

    @property
    def kinematics(self) -> ArmKinematics:
        """Return the arm kinematics."""
        return self._kinematics

    # -- per view -------------------------------------------------------------------

    def view_masks(self, observation: PolicyObservation, names: Sequence[str],
                   views: Sequence[str] = EXTERIOR_VIEWS,
                   joints: Optional[np.ndarray] = None) -> Dict[str, Dict[str, np.ndarray]]:
        """Masks [H, W] per view and object name.

        With the config's ``mask_robot``, the pixels the arm covers at ``joints``
        (default: the observation's) are blanked in the masks of white objects (the
        bowl), which the arm's white links could be taken for.
        """
        q = observation.joint_position if joints is None else np.asarray(joints)
        links = None
        if self._config.mask_robot and any(object_color(n) not in _CHROMATIC for n in names):
            links = self._kinematics.link_matrices(q)
        result: Dict[str, Dict[str, np.ndarray]] = {}
        for view in views:
            if view not in observation.images:
                continue
            image = np.asarray(observation.images[view])
            hsv = to_hsv(image)
            blank = None
            if links is not None and view in observation.calibration:
                blank = robot_mask(observation.camera(view), links, self._capsules,
                                   self._config.robot_margin)
            masks = {}
            for name in names:
                color = object_color(name)
                mask = color_mask(hsv, color, self._config.segmentation)
                if blank is not None and color not in _CHROMATIC:
                    # Only white objects can be taken for the (white) arm links.
                    mask &= ~blank
                masks[name] = mask
            result[view] = masks
        return result

    def _candidates(self, observation: PolicyObservation, view: str, mask: np.ndarray,
                    name: str, height: float,
                    prior: Optional[np.ndarray]) -> List[_ViewCandidate]:
        calibration = observation.camera(view)
        area = calibration.width * calibration.height
        blobs = find_blobs(mask, self._config.segmentation.min_area(*mask.shape))
        candidates = []
        for blob in blobs:
            point = backproject_to_plane(calibration, np.array(blob.centroid), height)
            if not np.all(np.isfinite(point)):
                continue
            if prior is not None and np.linalg.norm(point[:2] - prior[:2]) > (
                    self._config.prior_radius):
                continue
            candidates.append(_ViewCandidate(view, blob, point, blob.area / area))
            if len(candidates) >= self._config.candidates:
                break
        return candidates

    # -- fused ----------------------------------------------------------------------

    def locate(self, observation: PolicyObservation, name: str,
               prior: Optional[np.ndarray] = None,
               masks: Optional[Mapping[str, Mapping[str, np.ndarray]]] = None,
               height: Optional[float] = None) -> Optional[ObjectEstimate]:
        """Fused estimate of object ``name`` from the exterior views, or None if unseen.

        Args:
            observation: images (and calibration) of the exterior views.
            name: a block colour, or 'bowl', 'towel', 'region'.
            prior: [2] or [3] position near which to look, m (None: anywhere).
            masks: precomputed :meth:`view_masks` (None: computed here).
            height: assumed height of the blob point, m (None: :func:`object_height`).

        """
        height = object_height(name) if height is None else float(height)
        if masks is None:
            masks = self.view_masks(observation, [name])
        prior = None if prior is None else np.asarray(prior, dtype=np.float64)
        per_view = [self._candidates(observation, view, view_masks[name], name, height,
                                     prior)
                    for view, view_masks in masks.items()
                    if view in observation.calibration and name in view_masks]
        per_view = [c for c in per_view if c]
        if not per_view:
            return None
        if len(per_view) >= 2:
            best = None
            for a in per_view[0]:
                for b in per_view[1]:
                    fused = self._fused(observation, name, (a, b))
                    if fused is None:
                        continue
                    score = fused.residual - 0.002 * math.log(
                        max(a.fraction * b.fraction, 1e-12))
                    if best is None or score < best[0]:
                        best = (score, fused)
            if best is not None:
                return best[1]
        # No agreeing pair: the largest blob of any view, with a low confidence.
        single = max((c[0] for c in per_view), key=lambda c: c.fraction)
        confidence = 0.35 if len(per_view) == 1 else 0.2
        return ObjectEstimate(name, single.point.copy(), confidence, (single.view,), 0.0,
                              {single.view: single.fraction})

    def _fused(self, observation: PolicyObservation, name: str,
               pair: Tuple[_ViewCandidate, _ViewCandidate]) -> Optional[ObjectEstimate]:
        """Triangulate two views' blobs; None when their rays miss each other."""
        a, b = pair
        rays = [pixel_rays(observation.camera(c.view), np.array(c.blob.centroid))
                for c in pair]
        try:
            point, residual = triangulate([r[0] for r in rays], [r[1] for r in rays])
        except ValueError:
            return None
        limit = self._config.max_ray_distance
        low, high = OBJECT_HEIGHT_RANGES.get(name, OBJECT_HEIGHT_RANGES['block'])
        if residual > limit or not low <= point[2] <= high:
            return None
        spread = float(np.linalg.norm(a.point[:2] - b.point[:2]))
        confidence = 0.6 + 0.4 * max(0.0, 1.0 - residual / limit)
        return ObjectEstimate(name, point.copy(), float(confidence), (a.view, b.view), spread,
                              {a.view: a.fraction, b.view: b.fraction}, point, residual)

    def locate_all(self, observation: PolicyObservation, name: str,
                   masks: Optional[Mapping[str, Mapping[str, np.ndarray]]] = None,
                   height: Optional[float] = None,
                   min_separation: float = 0.05) -> List[ObjectEstimate]:
        """Estimates of every object of ``name``'s colour (e.g. two red blocks), best first.

        The two exterior views' blobs (the config's ``candidates`` largest per view) are
        paired greedily by the score of :meth:`locate`, each blob in one pair at most; a
        blob left unpaired gives a one-view estimate (confidence 0.35) unless it lies
        within ``min_separation`` m (xy) of an estimate already found (the same object,
        its other view's blob cut or merged with another).
        """
        height = object_height(name) if height is None else float(height)
        if masks is None:
            masks = self.view_masks(observation, [name])
        per_view = [(view, self._candidates(observation, view, view_masks[name], name,
                                            height, None))
                    for view, view_masks in masks.items()
                    if view in observation.calibration and name in view_masks]
        per_view = [(view, c) for view, c in per_view if c]
        found: List[ObjectEstimate] = []
        used = [set() for _ in per_view]
        if len(per_view) >= 2:
            pairs = []
            for i, a in enumerate(per_view[0][1]):
                for j, b in enumerate(per_view[1][1]):
                    fused = self._fused(observation, name, (a, b))
                    if fused is not None:
                        score = fused.residual - 0.002 * math.log(
                            max(a.fraction * b.fraction, 1e-12))
                        pairs.append((score, i, j, fused))
            for _, i, j, fused in sorted(pairs, key=lambda pair: pair[0]):
                if i not in used[0] and j not in used[1]:
                    used[0].add(i)
                    used[1].add(j)
                    found.append(fused)
        for (view, candidates), taken in zip(per_view, used):
            for index, candidate in enumerate(candidates):
                if index in taken or any(
                        np.linalg.norm(candidate.point[:2] - e.position[:2]) < min_separation
                        for e in found):
                    continue
                found.append(ObjectEstimate(name, candidate.point.copy(), 0.35, (view,), 0.0,
                                            {view: candidate.fraction}))
        return found

    def locate_many(self, observation: PolicyObservation, names: Sequence[str],
                    priors: Optional[Mapping[str, np.ndarray]] = None
                    ) -> Dict[str, Optional[ObjectEstimate]]:
        """:meth:`locate` of several objects with one segmentation pass per view."""
        masks = self.view_masks(observation, names)
        priors = priors or {}
        return {name: self.locate(observation, name, priors.get(name), masks)
                for name in names}

    def footprint(self, observation: PolicyObservation, name: str,
                  masks: Optional[Mapping[str, Mapping[str, np.ndarray]]] = None
                  ) -> Optional[Footprint]:
        """Rectangle of a flat object ('towel', 'region') on the table, or None if unseen.

        The pixels of the object's largest blob in each view are back-projected to its
        plane; the views that agree with the fused centre are joined into one
        minimum-area rectangle.
        """
        estimate = self.locate(observation, name, masks=masks)
        if estimate is None:
            return None
        if masks is None:
            masks = self.view_masks(observation, [name])
        height = object_height(name)
        points = []
        for view in estimate.views:
            calibration = observation.camera(view)
            mask = masks[view][name].astype(np.uint8)
            count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            if count <= 1:
                continue
            keep = np.zeros(count, dtype=bool)
            for label in range(1, count):
                pixel = np.array([stats[label, 0] + stats[label, 2] / 2,
                                  stats[label, 1] + stats[label, 3] / 2])
                point = backproject_to_plane(calibration, pixel, height)
                if np.all(np.isfinite(point)) and np.linalg.norm(
                        point[:2] - estimate.position[:2]) < 0.2:
                    keep[label] = True
            v, u = np.nonzero(keep[labels])
            if len(u) == 0:
                continue
            # Pixel corners, so that small images still span the object's extent.
            corners = np.concatenate([np.stack([u + du, v + dv], axis=-1)
                                      for du in (-0.5, 0.5) for dv in (-0.5, 0.5)])
            projected = backproject_to_plane(calibration, corners, height)
            points.append(projected[np.all(np.isfinite(projected), axis=-1), :2])
        if not points:
            return None
        cloud = np.concatenate(points).astype(np.float32)
        (cx, cy), (length, width), angle = cv2.minAreaRect(cloud)
        return Footprint((float(cx), float(cy)), (float(length), float(width)),
                         math.radians(angle), estimate.confidence)

    # -- wrist ----------------------------------------------------------------------

    def wrist_calibration(self, observation: PolicyObservation) -> CameraCalibration:
        """Calibration of the observation's wrist image from its joints and the hand-eye.

        Raises:
            KeyError: the observation has no wrist image.

        """
        if WRIST_VIEW not in observation.images:
            raise KeyError(f'no {WRIST_VIEW!r} image in the observation')
        height, width = np.asarray(observation.images[WRIST_VIEW]).shape[:2]
        flange = self._kinematics.flange_matrix(observation.joint_position)
        return self._hand_eye.calibration(flange, width, height)

    def wrist_mask(self, observation: PolicyObservation, name: str) -> np.ndarray:
        """Bool mask [H, W] of object ``name`` in the wrist image."""
        image = np.asarray(observation.images[WRIST_VIEW])
        return color_mask(to_hsv(image), object_color(name), self._config.segmentation)

    def seen_in_wrist(self, observation: PolicyObservation, name: str) -> bool:
        """Whether any blob of ``name`` (at least the smallest blob size) is in the wrist image."""
        mask = self.wrist_mask(observation, name)
        return bool(find_blobs(mask, self._config.segmentation.min_area(*mask.shape)))

    def wrist_fraction(self, observation: PolicyObservation, name: str,
                       region: Tuple[float, float, float, float]) -> float:
        """Fraction of a wrist-image region (u0, v0, u1, v1 as image fractions) of ``name``."""
        mask = self.wrist_mask(observation, name)
        height, width = mask.shape
        u0, v0, u1, v1 = region
        window = mask[int(v0 * height):max(int(v1 * height), int(v0 * height) + 1),
                      int(u0 * width):max(int(u1 * width), int(u0 * width) + 1)]
        return float(window.mean()) if window.size else 0.0

    def locate_in_wrist(self, observation: PolicyObservation, name: str,
                        height: Optional[float] = None,
                        prior: Optional[np.ndarray] = None,
                        radius: Optional[float] = None) -> Optional[ObjectEstimate]:
        """Estimate of ``name`` from the wrist view (blob on the plane z = height), or None.

        Blobs touching the image border are ignored (the object may be cut off); with a
        prior, the blob nearest to it within ``radius`` (default: the config's
        ``prior_radius``) is taken.
        """
        height = object_height(name) if height is None else float(height)
        radius = self._config.prior_radius if radius is None else float(radius)
        mask = self.wrist_mask(observation, name)
        calibration = self.wrist_calibration(observation)
        blobs = find_blobs(mask, self._config.segmentation.min_area(*mask.shape))
        best = None
        for blob in blobs:
            u0, v0, w, h = blob.bbox
            if u0 <= 0 or v0 <= 0 or u0 + w >= mask.shape[1] or v0 + h >= mask.shape[0]:
                continue
            point = backproject_to_plane(calibration, np.array(blob.centroid), height)
            if not np.all(np.isfinite(point)):
                continue
            distance = 0.0 if prior is None else float(
                np.linalg.norm(point[:2] - np.asarray(prior)[:2]))
            if distance > radius:
                continue
            key = (distance, -blob.area)
            if best is None or key < best[0]:
                best = (key, blob, point)
        if best is None:
            return None
        _, blob, point = best
        fraction = blob.area / mask.size
        return ObjectEstimate(name, point, 0.9, (WRIST_VIEW,), 0.0, {WRIST_VIEW: fraction})

    def block_yaw_in_wrist(self, observation: PolicyObservation, name: str,
                           height: float = 0.045,
                           prior: Optional[np.ndarray] = None) -> Optional[float]:
        """Yaw of a block's faces in [-pi/4, pi/4), rad, from its wrist-view pixels, or None.

        The pixels of the largest blob (with a prior [2] or [3], m: the blob whose centre
        on the plane is nearest to it, e.g. one of two same-colour blocks) are
        back-projected to the plane z = height (about the top face) and fitted with a
        minimum-area rectangle.
        """
        mask = self.wrist_mask(observation, name)
        count, labels, stats, centroids = cv2.connectedComponentsWithStats(
            mask.astype(np.uint8), connectivity=8)
        if count <= 1:
            return None
        calibration = self.wrist_calibration(observation)
        if prior is None:
            label = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        else:
            centres = backproject_to_plane(calibration, centroids[1:], height)[:, :2]
            distance = np.linalg.norm(centres - np.asarray(prior, dtype=np.float64)[:2], axis=-1)
            small = stats[1:, cv2.CC_STAT_AREA] < self._config.segmentation.min_area(*mask.shape)
            distance = np.where(np.isfinite(distance) & ~small, distance, np.inf)
            if not np.isfinite(distance).any():
                return None
            label = 1 + int(np.argmin(distance))
        v, u = np.nonzero(labels == label)
        if len(u) < 4:
            return None
        points = backproject_to_plane(calibration,
                                      np.stack([u, v], axis=-1).astype(np.float64), height)
        points = points[np.all(np.isfinite(points), axis=-1), :2].astype(np.float32)
        if len(points) < 4:
            return None
        angle = math.radians(cv2.minAreaRect(points)[2])
        return float((angle + math.pi / 4) % (math.pi / 2) - math.pi / 4)
