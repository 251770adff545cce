"""What a camera on the flange sees of the static world from a new pose, objects included.

Measured cause (``docs/results.md``, session 19): the wrist camera's view of the static
world was the episode's first frame warped by the table-plane homography, which puts
everything on the table: a block's top, 4-5.5 cm above it, landed 1-1.6 cm away from
where the camera would see it once above the block, so a policy that locates a block in
its wrist view (the scripted pickers' refinement) reached 1-1.6 cm beside it in
imagination and not on the robot.

Here the first frame's wrist pixels get a height first (:func:`reference_relief`, once an
episode): the view is cut into regions of one colour (:func:`_regions`); a region the two
fixed views also show, as a region of its colour on its middle pixel's ray, is an object:
its centre is triangulated from those two regions, its top is twice the centre's height
(it rests on the table), and its pixels lie on a vertical cylinder of that top about the
centre (:func:`_object_heights`). Everything else lies on the table. A moved camera's
pixel then shows (:func:`relief_source`) the first point down its ray, level by level from
the top, that the reference pixel it meets there says is at that height; a pixel no level
explains keeps the table-plane warp, and where that lands on an object it sees the table
behind it, taken from the first frame with its objects inpainted (:func:`bare_reference`).
Plain numpy + OpenCV; what it needs is the rig calibration and the first frame.
"""

from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from ctrl_world_ros.model.composite.held_object import (CHROMA_THRESHOLD, chromaticity,
                                                        MIN_BRIGHTNESS)
from ctrl_world_ros.robot.camera import (CameraCalibration, pixel_rays, plane_homography_pencil,
                                         project_points, triangulate)

MAX_HEIGHT = 0.1
"""The highest top an object may have, m."""

MIN_OBJECT_PIXELS = 4
"""Pixels a region of the flange view needs to count as an object."""

NEIGHBOUR_ALIKE = 20.0
"""RGB distance (0-255 scale) below which two neighbouring pixels show one surface."""

MAX_REGIONS = 32
"""Regions of the flange view looked for in the fixed views at most (the largest)."""

MIN_FIXED_PIXELS = 8
"""Pixels an object's region in a fixed view needs (fewer: mostly hidden, its centroid off)."""

MAX_OBJECT_FRACTION = 0.1
"""Share of a fixed view above which a region of one colour is the table, not an object."""

MAX_REGION_FRACTION = 0.25
"""Share of the flange view above which a region of one colour is the table."""

RAY_PIXELS = 3.0
"""How near (pixels) a fixed view's region must come to the image of a ray to be on it."""

RAY_DISTANCE = 0.04
"""How far (m) from the flange view's ray the fixed views may place an object on it."""

MIN_RADIUS, MAX_RADIUS = 0.01, 0.15
"""Bounds of an object's radius about its centre, m."""

LEVEL_TOLERANCE = 0.002
"""How far (m) from a level a reference pixel's height may be for a ray to meet it there."""

LEVEL_STEP = 0.004
"""The heights a ray is tried at between the table and an object's top, m."""

COLOUR_ALIKE = 40.0
"""RGB distance (0-255 scale) within which two views see one surface point."""

CHROMA_ALIKE = 0.06
"""Chromaticity distance within which two views see one surface point lit differently."""

MIN_SATURATION = 0.08
"""Chromaticity distance from grey above which a colour tells an object's shaded faces."""


def _alike(colour: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Return [...] bool: whether colours [..., 3] float look like one surface point.

    Near in RGB, or (both bright enough to tell) of one chromaticity: a face lit in one
    view and shaded in another.
    """
    near = np.linalg.norm(colour - other, axis=-1) < COLOUR_ALIKE
    bright = (colour.sum(axis=-1) >= MIN_BRIGHTNESS) & (other.sum(axis=-1) >= MIN_BRIGHTNESS)
    tint = np.linalg.norm(chromaticity(colour) - chromaticity(other), axis=-1) < CHROMA_ALIKE
    return near | (bright & tint)


def _of_object(pixels: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """Return [H, W] bool: the pixels [H, W, 3] float of an object whose face has ``colour``.

    A saturated colour (chromaticity :data:`MIN_SATURATION` from grey): every pixel of its
    chromaticity (to the held object's ``CHROMA_THRESHOLD``), bright enough to tell (its
    faces lit or shaded); a grey or white one: the pixels alike it (:func:`_alike`).
    """
    tint = chromaticity(colour)
    if np.linalg.norm(tint - 1.0 / 3.0) < MIN_SATURATION or colour.sum() < MIN_BRIGHTNESS:
        return _alike(pixels, colour[None, None, :])
    return (np.linalg.norm(chromaticity(pixels) - tint, axis=-1) < CHROMA_THRESHOLD) & (
        pixels.sum(axis=-1) >= MIN_BRIGHTNESS)


def _regions(image: np.ndarray):
    """Yield the regions [H, W] bool of one colour in ``image`` [H, W, 3] uint8, and the colour.

    Neighbouring pixels within :data:`NEIGHBOUR_ALIKE` belong to one region (a face of an
    object, or the table with its shading); each region takes in the pixels of its edge
    alike its median colour. Regions of at least :data:`MIN_OBJECT_PIXELS` and at most
    :data:`MAX_REGION_FRACTION` of the view (else the table or the floor), the largest
    :data:`MAX_REGIONS` first.
    """
    pixels = image.astype(np.float32)
    edge = np.zeros(image.shape[:2], bool)
    across = np.linalg.norm(pixels[:, 1:] - pixels[:, :-1], axis=-1) >= NEIGHBOUR_ALIKE
    down = np.linalg.norm(pixels[1:] - pixels[:-1], axis=-1) >= NEIGHBOUR_ALIKE
    edge[:, 1:] |= across
    edge[:, :-1] |= across
    edge[1:] |= down
    edge[:-1] |= down
    count, labels, stats, _ = cv2.connectedComponentsWithStats((~edge).astype(np.uint8),
                                                               connectivity=4)
    areas = stats[1:, cv2.CC_STAT_AREA]
    wanted = [label + 1 for label in np.argsort(-areas, kind='stable')
              if MIN_OBJECT_PIXELS <= areas[label] <= MAX_REGION_FRACTION * edge.size]
    kernel = np.ones((3, 3), np.uint8)
    for label in wanted[:MAX_REGIONS]:
        region = labels == label
        colour = np.median(pixels[region], axis=0)
        rim = (cv2.dilate(region.astype(np.uint8), kernel) > 0) & edge
        yield region | (rim & _alike(pixels, colour[None, None, :])), colour


def _fixed_centroid(image: np.ndarray, camera: CameraCalibration, colour: np.ndarray,
                    ray: Tuple[np.ndarray, np.ndarray]) -> Optional[np.ndarray]:
    """Return the pixel centroid (u, v) of the object of ``colour`` on ``ray`` in a fixed view.

    The object: the connected region of pixels of its colour (:func:`_of_object`: all its
    faces, lit or shaded) that comes nearest
    the ray's image (its points from the table to :data:`MAX_HEIGHT`), within
    :data:`RAY_PIXELS`; None where there is none, or where it has fewer than
    :data:`MIN_FIXED_PIXELS` or covers more than :data:`MAX_OBJECT_FRACTION` of the view.
    """
    origin, direction = ray
    levels = np.linspace(0.0, MAX_HEIGHT, 9)
    points = origin + ((levels - origin[2]) / direction[2])[:, None] * direction
    line, depth = project_points(camera, points)
    line = line[depth > 1e-3]
    if len(line) < 2:
        return None
    alike = _of_object(image.astype(np.float32), colour)
    count, labels = cv2.connectedComponents(alike.astype(np.uint8), connectivity=8)
    sizes = np.bincount(labels.ravel(), minlength=count)
    rows, cols = np.nonzero(labels)
    if not len(rows):
        return None
    pixels = np.stack([cols, rows], -1).astype(np.float64)
    start, step = line[0], line[-1] - line[0]
    along = np.clip(((pixels - start) @ step) / max(float(step @ step), 1e-9), 0.0, 1.0)
    distance = np.linalg.norm(pixels - (start + along[:, None] * step), axis=-1)
    nearest = int(np.argmin(distance))
    if distance[nearest] > RAY_PIXELS:
        return None
    label = labels[rows[nearest], cols[nearest]]
    if not MIN_FIXED_PIXELS <= sizes[label] <= MAX_OBJECT_FRACTION * labels.size:
        return None  # a sliver (the object mostly hidden), or the table (or floor) itself
    return pixels[labels[rows, cols] == label].mean(axis=0)


def _object_heights(rays: Tuple[np.ndarray, np.ndarray], centre: np.ndarray,
                    top: float) -> np.ndarray:
    """Return [N] heights (m) where rays (origin [3], directions [N, 3]) meet an object.

    The object: a vertical cylinder from the table to ``top`` about ``centre`` [3], of the
    radius at which half the rays pass it at half its height (a block's faces or a bowl's
    rim, seen from one side). A ray meets its top inside the radius, else its side (one
    that passes the side: where it comes nearest the axis), at least :data:`LEVEL_STEP`
    above the table.
    """
    origin, directions = rays
    flat = origin[:2] - centre[:2]

    def across(level: float) -> np.ndarray:
        reach = (level - origin[2]) / directions[:, 2]
        return np.linalg.norm(flat + reach[:, None] * directions[:, :2], axis=-1)

    radius = float(np.clip(np.median(across(top / 2.0)), MIN_RADIUS, MAX_RADIUS))
    # the side: |flat + t d_xy| = radius, the first t past the top's plane; a ray that
    # passes the side (the object's outline, rounded off) where it comes nearest the axis
    a = np.maximum(np.sum(directions[:, :2] ** 2, axis=-1), 1e-12)
    b = 2.0 * directions[:, :2] @ flat
    c = float(flat @ flat) - radius ** 2
    discriminant = b ** 2 - 4.0 * a * c
    entry = np.where(discriminant > 0, (-b - np.sqrt(np.clip(discriminant, 0.0, None)))
                     / (2.0 * a), -b / (2.0 * a))
    side = np.clip(origin[2] + entry * directions[:, 2], LEVEL_STEP, top)
    return np.where(across(top) <= radius, top, side)


def reference_relief(images: np.ndarray, cameras: Sequence[CameraCalibration],
                     on_flange: Sequence[bool], view: int) -> Optional[np.ndarray]:
    """Return [H, W] float32 heights (m above the table) of flange view ``view``'s pixels.

    ``images`` [V, H, W, 3] uint8 is the first frame, ``cameras`` its calibration (the
    flange at the first frame, the same size). None unless two fixed views are there. An
    object's pixels (a region of one colour: :func:`_regions`) lie on a cylinder about its centre,
    triangulated from the two fixed views' regions of its colour on its middle pixel's
    ray (:func:`_fixed_centroid`); a resting object's top is twice its centre's height.
    Every other pixel, and a region the fixed views do not place within
    :data:`RAY_DISTANCE` of that ray with a top up to :data:`MAX_HEIGHT`, is on the
    table (0).
    """
    fixed = [index for index, flange in enumerate(on_flange) if not flange][:2]
    if len(fixed) < 2:
        return None
    height, width = images.shape[1:3]
    relief = np.zeros((height, width), np.float32)
    for region, colour in _regions(images[view]):
        rows, cols = np.nonzero(region)
        if len(rows) < MIN_OBJECT_PIXELS:
            continue
        middle = np.array([cols.mean(), rows.mean()])
        ray = pixel_rays(cameras[view], middle)
        if ray[1][2] > -1e-6:
            continue
        centroids = [_fixed_centroid(images[index], cameras[index], colour, ray)
                     for index in fixed]
        if any(centroid is None for centroid in centroids):
            continue
        try:
            centre, _ = triangulate(*zip(*[pixel_rays(cameras[index], centroid)
                                           for index, centroid in zip(fixed, centroids)]))
        except ValueError:
            continue
        offset = centre - ray[0]
        top = 2.0 * float(centre[2])
        if np.linalg.norm(offset - (offset @ ray[1]) * ray[1]) > RAY_DISTANCE or not (
                LEVEL_TOLERANCE < top <= MAX_HEIGHT):
            continue
        rays = pixel_rays(cameras[view], np.stack([cols, rows], -1).astype(np.float64))
        relief[rows, cols] = _object_heights(rays, centre, top)
    return relief


def relief_source(target: CameraCalibration, reference: CameraCalibration,
                  relief: np.ndarray, grid: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Return the reference pixel [H, W, 2] float32 each ``target`` pixel shows, and where bare.

    ``relief`` [H, W] is the reference view's heights (:func:`reference_relief`), ``grid``
    [H, W, 2] the pixel coordinates (u, v). A pixel takes the first level (every
    :data:`LEVEL_STEP` down from the highest) at which its ray meets a reference pixel of
    that height, to :data:`LEVEL_TOLERANCE`; one no level explains, the table plane's.
    Bare [H, W] bool: such a pixel whose table point the reference shows an object at (the
    table behind it, which the reference does not see). Only the pixels whose ray passes
    over the objects' bounding box in the reference are searched.
    """
    height, width = relief.shape
    base, slope = plane_homography_pencil(target, reference)
    pixels = np.concatenate([grid.reshape(-1, 2), np.ones((height * width, 1), np.float32)],
                            axis=1)
    # homogeneous [N, 3] each; float32 is precise to well below a pixel at these sizes
    at_table = pixels @ base.T.astype(np.float32)
    per_metre = pixels @ slope.T.astype(np.float32)
    source = _dehomogenised(at_table)
    bare = np.zeros(height * width, bool)
    top = float(relief.max())
    if top > LEVEL_TOLERANCE:
        padded = np.pad(relief, 1, constant_values=-1.0).ravel()  # -1: outside the view
        levels = np.arange(top, LEVEL_TOLERANCE, -LEVEL_STEP)
        rows, cols = np.nonzero(relief > LEVEL_TOLERANCE)
        low = np.array([cols.min(), rows.min()]) - 1.0
        high = np.array([cols.max(), rows.max()]) + 1.0
        at_top = _dehomogenised(at_table + top * per_metre)
        over = np.all((np.maximum(source, at_top) >= low) & (np.minimum(source, at_top) <= high),
                      axis=1)
        candidates = np.flatnonzero(over)
        lifted = at_table[candidates][None] + levels[:, None, None].astype(np.float32) * (
            per_metre[candidates][None])
        mapped = _dehomogenised(lifted)  # [L, n, 2]
        found = padded[_padded_index(mapped, height, width)]
        ahead = np.sign(lifted[..., 2]) == np.sign(at_table[candidates, 2])[None]  # same side
        meets = (np.abs(found - levels[:, None]) <= LEVEL_TOLERANCE) & ahead
        first = np.argmax(meets, axis=0)
        hit = meets[first, np.arange(len(candidates))]
        source[candidates[hit]] = mapped[first[hit], np.flatnonzero(hit)]
        missed = candidates[~hit]
        bare[missed] = padded[_padded_index(source[missed], height, width)] > LEVEL_TOLERANCE
    return source.reshape(height, width, 2), bare.reshape(height, width)


def _dehomogenised(points: np.ndarray) -> np.ndarray:
    """Return the pixels [..., 2] of homogeneous points [..., 3]."""
    scale = points[..., 2:]
    return points[..., :2] / np.where(np.abs(scale) > 1e-9, scale, np.float32(1e-9))


def _padded_index(pixels: np.ndarray, height: int, width: int) -> np.ndarray:
    """Return indices [...] into a view padded by one pixel of the nearest pixels [..., 2].

    Pixels outside the view index the padding.
    """
    col = np.clip(np.rint(pixels[..., 0]), -1, width).astype(np.int64) + 1
    row = np.clip(np.rint(pixels[..., 1]), -1, height).astype(np.int64) + 1
    return row * (width + 2) + col


def bare_reference(image: np.ndarray, relief: np.ndarray) -> np.ndarray:
    """Return ``image`` [H, W, 3] uint8 with its objects (``relief`` [H, W] > 0) inpainted.

    With 2 pixels about them (their blended edge).
    """
    objects = cv2.dilate((relief > LEVEL_TOLERANCE).astype(np.uint8), np.ones((5, 5), np.uint8))
    if not objects.any() or objects.all():
        return image.copy()
    return cv2.inpaint(image, objects, 3, cv2.INPAINT_TELEA)
