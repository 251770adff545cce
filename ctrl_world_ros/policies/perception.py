"""Perception from images and camera calibration only: objects fused over the views.

What a scripted policy (and an image judge) needs to find the tabletop objects of the
simulator's tasks without reading simulator state, so that it works unchanged on
imagined (world-model) images. :class:`Perception` fuses the two exterior views into one
base-frame estimate with a confidence (:class:`ObjectEstimate`;
:meth:`Perception.locate_all`: one per object when several share a colour), finds flat
footprints (towel, square marker) and reads the wrist view (its calibration from the
joints and the hand-eye calibration). Its parts: instructions
(:mod:`~ctrl_world_ros.policies.instructions`), colour segmentation
(:mod:`~ctrl_world_ros.policies.segmentation`), pinhole geometry
(:mod:`~ctrl_world_ros.policies.pinhole`) and the arm's mask
(:func:`ctrl_world_ros.robot.arm_geometry.robot_mask`: the pixels the arm covers, so
that white arm links are not taken for the bowl).

Units: metres and radians in the robot base frame (table top z = 0); images are RGB
uint8 [H, W, 3]; pixel (0, 0) is the centre of the top-left pixel.
"""

from dataclasses import dataclass
import math
from types import MappingProxyType
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from ctrl_world_ros.policies.base import CameraCalibration, PolicyObservation
from ctrl_world_ros.policies.instructions import object_color
from ctrl_world_ros.policies.motion import ArmKinematics
from ctrl_world_ros.policies.pinhole import (
    backproject_to_plane, HandEyeCalibration, pixel_rays, triangulate)
from ctrl_world_ros.policies.segmentation import (
    Blob, CHROMATIC_COLORS, color_mask, find_blobs, SegmentationConfig, to_hsv)
from ctrl_world_ros.robot.arm_geometry import arm_capsules, robot_mask
from ctrl_world_ros.robot.validation import check_range

EXTERIOR_VIEWS = ('exterior_1', 'exterior_2')
"""The exterior views a policy localises objects in."""

WRIST_VIEW = 'wrist'
"""The wrist view."""

OBJECT_HEIGHTS: Mapping[str, float] = MappingProxyType({
    'block': 0.025, 'bowl': 0.02, 'towel': 0.003, 'region': 0.001})
"""Height of the point an object's image blob stands for, above the table, m."""

OBJECT_HEIGHT_RANGES: Mapping[str, Tuple[float, float]] = MappingProxyType({
    'block': (-0.02, 0.3), 'bowl': (-0.01, 0.09), 'towel': (-0.02, 0.03),
    'region': (-0.02, 0.03)})
"""Heights (min, max) above the table, m, where a triangulated object may be."""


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
        check_range('robot_margin', self.robot_margin, 1.0, 3.0)
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or not (
                1 <= self.candidates <= 10):
            raise ValueError(f'candidates must be an int in [1, 10], got {self.candidates!r}')
        if not isinstance(self.mask_robot, bool):
            raise ValueError(f'mask_robot must be a bool, got {self.mask_robot!r}')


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
        if self._config.mask_robot and any(object_color(n) not in CHROMATIC_COLORS for n in names):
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
                if blank is not None and color not in CHROMATIC_COLORS:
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
