"""Object-centric policy input from the images only: colour-blob features per view.

Each view is resized (area interpolation) to a fixed ``FEATURE_SIZE`` and segmented
into the scene colours with the thresholds of
:class:`~ctrl_world_ros.policies.segmentation.SegmentationConfig` (every pixel gets at
most one colour, as :func:`~ctrl_world_ros.policies.segmentation.color_mask` decides). For
each view, each colour and each of the ``blobs`` largest connected blobs of that colour
the feature vector holds 6 values:

- ``u``, ``v``: the blob centroid, normalised to [-1, 1] (left/top -1, right/bottom 1);
- ``sqrt(area / image area)``;
- ``present``: 1, or 0 with every other value 0 when there is no such blob;
- ``cos 4a``, ``sin 4a``: the orientation a of the smallest rectangle around the blob
  (a square block looks the same every 90 degrees), in the image, or on the table plane
  when the view is calibrated.

With camera calibrations (``calibrations`` given, even empty: the *calibrated* layout)
each blob has 8 values: the 6 above, then ``x / PLANE_SCALE``, ``y / PLANE_SCALE``, the
base-frame point where the centroid's ray meets the plane ``z = PLANE_HEIGHT`` (about
a block's centre; clipped to +- ``PLANE_LIMIT``), and the orientation is measured in
that plane (the block's yaw in the base frame, modulo 90 degrees; coarse: a few-pixel
blob of a cube's top and side faces); x, y are 0 for views without a calibration (the
wrist in a DROID observation) and for absent blobs. The exterior cameras of the
simulator move from episode to episode, so pixel positions alone do not say where an
object is; the calibrated values do.

The layout is view-major, then colour, then blob: index
``((view * len(colors) + colour) * blobs + blob) * values``. Segmenting at a fixed
size makes the features (nearly) independent of the camera resolution: a 96x160
training set and a 192x320 simulator agree.

The calibration is not used to mask the arm: in the exterior views the white arm is
segmented as white like the (white) bowl, so white needs several blob slots (3 by
default in :class:`~ctrl_world_ros.policies.bc.BCConfig`); the network gets the joints
too and can tell the arm's blobs from the bowl's. The wrist view sees the bowl without
the arm.
"""

import colorsys
from typing import Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from ctrl_world_ros.policies.base import CameraCalibration
from ctrl_world_ros.policies.pinhole import backproject_to_plane
from ctrl_world_ros.policies.segmentation import SegmentationConfig
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS, COLORS, NOVEL_BLOCK_COLORS

FEATURE_COLORS = BLOCK_COLORS + NOVEL_BLOCK_COLORS + ('white', 'purple', 'orange')
"""Default colours: every block colour, the bowl (white), towel (purple) and region (orange)."""

FEATURE_SIZE = (96, 160)
"""(height, width) every view is segmented at, pixels."""

VALUES_PER_BLOB = 6
"""Values per blob slot: u, v, sqrt(area fraction), present, cos 4a, sin 4a."""

CALIBRATED_VALUES_PER_BLOB = 8
"""Values per blob slot of the calibrated layout: the 6 above, then x, y on the plane."""

PLANE_HEIGHT = 0.02
"""Height of the plane the calibrated centroids are projected onto, m (base frame)."""

PLANE_SCALE = 0.25
"""Calibrated plane coordinates are divided by it, m."""

PLANE_LIMIT = 4.0
"""Calibrated plane coordinates are clipped to +- PLANE_LIMIT (1 m; the arm's white blobs
can project far away, and large inputs would dominate the network's input LayerNorm)."""

Calibrations = Mapping[str, CameraCalibration]

_CHROMATIC = tuple(name for name in sorted(COLORS)
                   if colorsys.rgb_to_hsv(*COLORS[name][:3])[1] > 0.3)
_HUES = np.array([360.0 * colorsys.rgb_to_hsv(*COLORS[name][:3])[0] for name in _CHROMATIC])


def check_colors(colors: Sequence[str]) -> Tuple[str, ...]:
    """Return ``colors`` as a tuple; raise ValueError unless they are distinct scene colours."""
    if isinstance(colors, str):
        raise ValueError(f'colors must be a sequence of colour names, got {colors!r}')
    colors = tuple(colors)
    unknown = [color for color in colors if color not in COLORS]
    if not colors or unknown or len(set(colors)) != len(colors):
        raise ValueError(f'colors must be distinct names out of {sorted(COLORS)}, got '
                         f'{colors!r}')
    return colors


def feature_count(views: Sequence[str], colors: Sequence[str] = FEATURE_COLORS,
                  blobs: int = 1, calibrated: bool = False) -> int:
    """Return the length of the feature vector of ``views`` x ``colors`` x ``blobs``."""
    values = CALIBRATED_VALUES_PER_BLOB if calibrated else VALUES_PER_BLOB
    return len(tuple(views)) * len(tuple(colors)) * int(blobs) * values


def label_colors(images: np.ndarray, colors: Sequence[str] = FEATURE_COLORS,
                 segmentation: SegmentationConfig = SegmentationConfig()) -> np.ndarray:
    """Return uint8 labels [..., H, W] of RGB uint8 images [..., H, W, 3].

    Label 0: none of ``colors``; label i + 1: ``colors[i]``, the pixels
    :func:`~ctrl_world_ros.policies.segmentation.color_mask` gives that colour (computed in
    one pass for all colours).
    """
    colors = check_colors(colors)
    images = np.ascontiguousarray(images)
    if images.ndim < 3 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f'images must be uint8 [..., H, W, 3], got {images.dtype} '
                         f'{images.shape}')
    flat = images.reshape(-1, images.shape[-2], 3)
    hsv = cv2.cvtColor(flat, cv2.COLOR_RGB2HSV_FULL)
    # 256-entry tables over the uint8 channels, computed as color_mask computes them
    levels = np.arange(256).astype(np.float32)
    hue = levels * (360.0 / 256.0)
    fraction = levels / 255.0
    distance = np.abs(hue[:, None] - _HUES)
    distance = np.minimum(distance, 360.0 - distance)
    nearest = np.argmin(distance, axis=-1)
    hue_ok = distance[np.arange(256), nearest] <= segmentation.max_hue_distance
    # per hue level: the label of its chromatic colour (0: none of colors, or too far)
    hue_label = np.zeros(256, np.uint8)
    # per label: the lowest saturation level it needs (256: never)
    saturation_level = np.full(len(colors) + 1, 256, np.int32)
    white = 0
    for number, color in enumerate(colors, start=1):
        if color in _CHROMATIC:
            hue_label[hue_ok & (nearest == _CHROMATIC.index(color))] = number
            minimum = segmentation.orange_min_saturation if color == 'orange' \
                else segmentation.min_saturation
            saturation_level[number] = int(np.argmax(np.append(fraction >= minimum, True)))
        else:
            white = number
    labels = hue_label[hsv[..., 0]]
    labels[~((fraction >= segmentation.min_value)[hsv[..., 2]]
             & (hsv[..., 1] >= saturation_level[labels]))] = 0
    if white:
        labels[(fraction <= segmentation.white_max_saturation)[hsv[..., 1]]
               & (fraction >= segmentation.white_min_value)[hsv[..., 2]]] = white
    return labels.reshape(images.shape[:-1])


def _resize(frames: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """Resize uint8 frames [T, h, w, 3] to ``size`` (area when shrinking, linear otherwise)."""
    height, width = size
    if frames.shape[1:3] == (height, width):
        return frames
    shrink = frames.shape[1] >= height and frames.shape[2] >= width
    method = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return np.stack([cv2.resize(frame, (width, height), interpolation=method)
                     for frame in frames])


def _orientation(points: np.ndarray) -> Tuple[float, float]:
    """Return (cos 4a, sin 4a) of the angle a of the smallest rectangle around points [N, 2].

    A square looks the same every 90 degrees, so 4a is its orientation; (0, 0) for fewer
    than 3 points.
    """
    if len(points) < 3:
        return 0.0, 0.0
    scale = 1.0 / max(float(np.ptp(points, axis=0).max()), 1e-9)
    centred = ((points - points.mean(0)) * scale * 100.0).astype(np.float32)
    angle = np.deg2rad(cv2.minAreaRect(centred)[2])
    return float(np.cos(4.0 * angle)), float(np.sin(4.0 * angle))


def _frame_features(labels: np.ndarray, count: int, blobs: int, min_area: int,
                    out: np.ndarray, camera: Optional[CameraCalibration]) -> None:
    """Write the blob features of one label image [H, W] into ``out`` [count, blobs, values].

    ``camera`` (the view's calibration at the label image's size, or None) turns the
    blob pixels into table-plane points for the orientation and values 6, 7.
    """
    height, width = labels.shape
    for number in range(count):
        mask = (labels == number + 1).astype(np.uint8)
        if not mask.any():
            continue
        found, components, stats, centroids = cv2.connectedComponentsWithStats(
            mask, connectivity=8)
        areas = stats[1:found, cv2.CC_STAT_AREA]
        order = [i for i in np.argsort(-areas, kind='stable') if areas[i] >= min_area][:blobs]
        for slot, index in enumerate(order):
            u, v = centroids[index + 1]
            x0, y0, w, h = stats[index + 1, :4]
            ys, xs = np.nonzero(components[y0:y0 + h, x0:x0 + w] == index + 1)
            pixels = np.stack([xs + x0, ys + y0], axis=1).astype(np.float64)
            values = [2.0 * (u + 0.5) / width - 1.0, 2.0 * (v + 0.5) / height - 1.0,
                      np.sqrt(areas[index] / (height * width)), 1.0]
            if camera is None:
                out[number, slot, :6] = values + list(_orientation(pixels))
                continue
            points = backproject_to_plane(camera, np.vstack([[u, v], pixels]),
                                          PLANE_HEIGHT)[:, :2]
            if not np.all(np.isfinite(points)):
                out[number, slot, :6] = values + [0.0, 0.0]
                continue
            out[number, slot] = values + list(_orientation(points[1:])) \
                + list(np.clip(points[0] / PLANE_SCALE, -PLANE_LIMIT, PLANE_LIMIT))


def blob_feature_series(frames: Mapping[str, np.ndarray], views: Sequence[str],
                        colors: Sequence[str] = FEATURE_COLORS, blobs: int = 1,
                        size: Tuple[int, int] = FEATURE_SIZE,
                        segmentation: SegmentationConfig = SegmentationConfig(),
                        calibrations: Optional[Calibrations] = None) -> np.ndarray:
    """Return the blob features float32 [T, F] of T frames per view.

    Args:
        frames: view -> uint8 [T, h, w, 3] RGB frames (any size; all views T frames).
        views: the views, in feature order.
        colors: the colours, in feature order (scene colours).
        blobs: blob slots per colour (the largest first).
        size: (height, width) the frames are segmented at.
        segmentation: the colour thresholds.
        calibrations: view -> calibration (at any image size; views may be missing):
            the calibrated layout; None: the plain one.

    Raises:
        ValueError: a missing view, malformed frames or views of different lengths.

    """
    colors = check_colors(colors)
    views = tuple(views)
    if isinstance(blobs, bool) or not isinstance(blobs, int) or blobs < 1:
        raise ValueError(f'blobs must be an int >= 1, got {blobs!r}')
    missing = [view for view in views if view not in frames]
    if missing:
        raise ValueError(f'blob features need views {list(views)}; missing {missing}')
    lengths = {len(frames[view]) for view in views}
    if len(lengths) != 1:
        raise ValueError(f'every view needs the same number of frames, got {sorted(lengths)}')
    steps = lengths.pop()
    values = VALUES_PER_BLOB if calibrations is None else CALIBRATED_VALUES_PER_BLOB
    out = np.zeros((steps, len(views), len(colors), blobs, values), np.float32)
    min_area = segmentation.min_area(*size)
    for number, view in enumerate(views):
        series = np.asarray(frames[view])
        if series.ndim != 4 or series.shape[-1] != 3 or series.dtype != np.uint8:
            raise ValueError(f'frames[{view!r}] must be uint8 [T, H, W, 3], got '
                             f'{series.dtype} {series.shape}')
        if not steps:
            continue
        labels = label_colors(_resize(series, size), colors, segmentation)
        calibration = (calibrations or {}).get(view)
        if calibration is not None and not isinstance(calibration, CameraCalibration):
            raise ValueError(f'calibrations must hold CameraCalibration, got {calibration!r}')
        camera = None if calibration is None else calibration.resized(size[1], size[0])
        for step in range(steps):
            _frame_features(labels[step], len(colors), blobs, min_area, out[step, number],
                            camera)
    return out.reshape(steps, -1)


def blob_features(images: Mapping[str, np.ndarray], views: Sequence[str],
                  colors: Sequence[str] = FEATURE_COLORS, blobs: int = 1,
                  size: Tuple[int, int] = FEATURE_SIZE,
                  segmentation: SegmentationConfig = SegmentationConfig(),
                  calibrations: Optional[Calibrations] = None) -> np.ndarray:
    """Return the blob features float32 [F] of one observation's views (uint8 [H, W, 3]).

    See :func:`blob_feature_series` for the arguments and the module docstring for the
    layout; ``F = feature_count(views, colors, blobs, calibrations is not None)``.
    """
    single = {}
    for view in views:
        if view not in images:
            raise ValueError(f'blob features need views {list(views)}; missing {view!r} '
                             f'(has {sorted(images)})')
        single[view] = np.asarray(images[view])[None]
    return blob_feature_series(single, views, colors, blobs, size, segmentation,
                               calibrations)[0]
