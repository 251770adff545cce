"""Where an object the gripper lets go comes to rest: the surface the fixed views agree on.

:func:`support_height` searches the heights below the object for the surface two fixed
views see alike (the table, a bowl's floor, the top of a block it is stacked on), from the
background memory and the rig calibration only. Used by the held-object layer at the
release (:mod:`~ctrl_world_ros.model.composite.held_object`); scored on simulator frames
by ``bench/support_search.py``. Plain numpy + OpenCV.
"""

from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from ctrl_world_ros.model.composite.held_object import (
    CHROMA_THRESHOLD, chromaticity, COLOUR_THRESHOLD, disk, EXTENT)
from ctrl_world_ros.robot.camera import CameraCalibration, project_points

SUPPORT_STEP = 0.005
"""Height step of the search for the surface a let-go object lands on, m."""

SUPPORT_MARGIN = 5.0
"""How much more (mean RGB distance, 0-255 scale) the two fixed views may disagree at a
lower height than at the height they agree on best, for the lower one to be the surface."""

TOP_WINDOW = 0.03
"""How far below the object let go (m) the top of a solid under it is looked for."""

TOP_ABOVE = 0.015
"""How far above the object's estimated bottom (m) the top of a solid under it is looked
for: the bottom comes from the grasp (the grasp point's height then), which may sit a few
millimetres low, and a top at the bottom itself must be a minimum inside the range."""

TOP_TIE = 2.0
"""Disagreement (mean RGB distance) within which heights tie as a solid's top: on a block
of one colour the views see its top face from a few heights below and above the top
alike, and the top is taken in the middle of that run."""

TOP_MARGIN = 20.0
"""How much more (mean RGB distance) the views may disagree on a solid's top than at the
height they agree on best."""

FLAT_VIEW = 8.0
"""Mean RGB distance (0-255 scale) within which a fixed view sees the footprint's points
alike from the table up to a surface found: a textureless one (a white bowl's lit inside,
clipped to white), where that view cannot tell the heights apart."""

FLAT_ABOVE = 0.02
"""Height (m) from which a surface found must look different in each view from the
heights below it (a bowl's floor at 1 cm and the table's texture may not)."""

NO_SURFACE = 70.0
"""Mean RGB distance above which the two views agree at no height: neither sees a surface
the other does (a far view sees a bowl's inner wall only)."""

TOP_PEAK = 10.0
"""How much more (mean RGB distance) the views must disagree somewhere between the lowest
surface and a solid's top (inside the solid they see different faces) than on the top."""

HULL_FRACTION = 0.75
"""Share of the footprint's points that both fixed views must see on something other than
the table around them for a height to be inside a solid's visual hull."""

HULL_ALIKE = 0.5
"""Share of the footprint's points that must also be of one chromaticity in both views (the
same object, lit or shaded) for a height to be inside a solid's hull: less than all, as
near the top the points by its edge blend with what lies behind it in one view."""

HULL_START = 0.015
"""Height (m) by which the run of heights inside a solid's hull must have begun: at the
table the footprint's outer points blend with the table and the solid's shadow."""

HULL_OVERSHOOT = 0.005
"""How far below the highest height inside a solid's hull (m) its top is taken: two views
see a box's hull reach above its top (about 0.5 cm for a 4 cm block, up to 1.5 cm for a
5.5 cm one; the object let go caps it)."""

HULL_KEEP = 0.6
"""Share of a solid's hull top (its height) above which the surface the views agree on is
taken for the solid's own top and kept (below it, they agree on the table beside it)."""

HULL_RING = 0.06
"""Radius (m) of the ring about the footprint whose points must not show the solid's colour
in both views: wider than a block the object can stand on (the simulator's are 4 and 5.5 cm
across, and a policy lets go up to 2 cm off its middle), narrower than a bowl's inside or a
towel, whose hull is no solid under the object. Not scaled with the object let go: its
width is estimated at the grasp and can be half again too large."""

RING_ALIKE = 0.25
"""Share of the ring's points showing the solid's colour in both views at which its hull
is taken for something wide (a bowl, a towel), not a solid under the object."""


def support_height(memory: np.ndarray, memory_valid: np.ndarray,
                   cameras: Sequence[CameraCalibration], on_flange: Sequence[bool],
                   xy: np.ndarray, highest: float, size: float) -> float:
    """Return the height of the surface below ``xy`` that a let-go object lands on, m.

    A surface is where the first two fixed views agree: at each height from the table (0)
    up to ``highest`` (step :data:`SUPPORT_STEP`), a 5 x 5 grid of points over the middle
    of the object's footprint (``size`` / 2 across) is projected into both views, and the
    background memory's colours there are compared (mean RGB distance). Inside a solid
    object (a block under the hand) the views see its different faces; on its top, on a
    bowl's floor, on the table they see the same points. The surface is the lowest height
    whose disagreement is within :data:`SUPPORT_MARGIN` of the least (the table, a bowl's
    floor), unless a solid's top lies near the object let go: the best-agreeing local
    minimum of the disagreement (the middle of the run of heights within :data:`TOP_TIE`
    of it) from :data:`TOP_WINDOW` below ``highest`` to :data:`TOP_ABOVE` above it (the
    bottom estimated from the grasp can sit at or just below the top; above a block the
    disagreement can fall again, so an end of the search is no minimum), above the lowest
    one, within :data:`TOP_MARGIN` of the least (up to ``highest``), with a disagreement
    at least :data:`TOP_PEAK` higher somewhere between the two (the solid's inside), and
    seen in both views on something other than what surrounds the footprint
    (:func:`_seen_on_an_object`); never above ``highest`` (a let-go object does not rise).
    The sides of a plain block look alike in both views at table height, so without that
    test a block stacked on it would sink to the table. 0 when fewer than two fixed views
    see the footprint, when the views agree at no height (by more than
    :data:`NO_SURFACE`), or when one of them sees the surface's points alike with the
    points below it down to the table (within :data:`FLAT_VIEW`; a surface from
    :data:`FLAT_ABOVE` up: a textureless one, such as a white bowl's inside clipped to
    white, where that view cannot tell the heights apart).

    The top of a narrow solid that way is small at the model size (a 4 cm block's is one or
    two pixels, blended with its edges), so the views can disagree on it: where the surface
    so found lies below :data:`HULL_KEEP` of the height of a solid's visual hull that
    reaches up to within :data:`TOP_WINDOW` of ``highest`` (:func:`_hull_top`), the object
    lands on that solid, :data:`HULL_OVERSHOOT` below its hull top, never above ``highest``.

    Args:
        memory: [V, H, W, 3] uint8 the background memory.
        memory_valid: [V, H, W] bool where it holds a pixel.
        cameras: each view's calibration (model size).
        on_flange: per view, whether its camera rides on the flange.
        xy: [2] the point in the base frame, m.
        highest: where the object's bottom is, m: the highest table or floor to
            consider (a solid's top may lie up to :data:`TOP_ABOVE` above it).
        size: the object's width, m.

    """
    views = [view for view in range(len(cameras)) if not on_flange[view]][:2]
    if len(views) < 2:
        return 0.0
    xy = np.asarray(xy, np.float64)[:2]
    offsets = np.linspace(-size / 4.0, size / 4.0, 5)
    grid = np.stack(np.meshgrid(offsets, offsets), axis=-1).reshape(-1, 2) + xy
    reach = max(float(highest), 0.0)
    levels = np.arange(0.0, reach + TOP_ABOVE + 1e-9, SUPPORT_STEP)
    found = _agreed_surface(memory, memory_valid, cameras, views, grid, xy, levels, reach, size)
    solid = _hull_top(memory, memory_valid, cameras, views, grid, xy, levels, size)
    if solid is not None and solid >= reach - TOP_WINDOW - 1e-9 and found < HULL_KEEP * solid:
        return min(solid - HULL_OVERSHOOT, reach)
    return found


def _agreed_surface(memory: np.ndarray, memory_valid: np.ndarray,
                    cameras: Sequence[CameraCalibration], views: Sequence[int],
                    grid: np.ndarray, xy: np.ndarray, levels: np.ndarray, reach: float,
                    size: float) -> float:
    """Return the surface the two ``views`` agree on below ``reach`` m (see support_height).

    ``grid`` [N, 2] is the footprint's points, ``levels`` [L] the heights searched, m.
    """
    height, width = memory.shape[1:3]
    disagreement, pixels, seen_colours = [], [], []
    for level in levels:
        points = np.concatenate([grid, np.full((len(grid), 1), level)], axis=1)
        colours, seen, level_pixels = [], np.ones(len(grid), bool), []
        for view in views:
            uv, inside = _project(cameras[view], points, height, width)
            seen &= inside & memory_valid[view][uv[:, 1], uv[:, 0]]
            colours.append(memory[view][uv[:, 1], uv[:, 0]].astype(np.float32))
            level_pixels.append(uv)
        pixels.append(level_pixels)
        seen_colours.append(np.where(seen[:, None], np.stack(colours), np.nan))
        disagreement.append(float(np.linalg.norm(colours[0] - colours[1], axis=-1)[
            seen].mean()) if seen.sum() >= len(grid) // 2 else np.inf)
    disagreement = np.asarray(disagreement)
    below = int(np.searchsorted(levels, reach + 1e-9))  # the levels up to the object
    if not np.isfinite(disagreement[:below]).any():
        return 0.0
    least = disagreement[:below].min()
    if least > NO_SURFACE:
        return 0.0
    lowest = int(np.argmax(disagreement[:below] <= least + SUPPORT_MARGIN))
    start = int(np.searchsorted(levels, reach - TOP_WINDOW - 1e-9))
    inner = np.full(len(disagreement), np.inf)  # the local minima inside the search
    inner[1:-1] = np.where((disagreement[1:-1] <= disagreement[:-2])
                           & (disagreement[1:-1] <= disagreement[2:]), disagreement[1:-1],
                           np.inf)
    if not np.isfinite(inner[start:]).any():
        return _evidenced(lowest, levels, seen_colours)
    window = disagreement[start:]
    best = int(np.argmin(inner[start:]))
    tied = window <= window[best] + TOP_TIE
    first, last = best, best
    while first > 0 and tied[first - 1]:
        first -= 1
    while last < len(window) - 1 and tied[last + 1]:
        last += 1
    top = start + (first + last) // 2  # the middle of the run of heights tied with the best
    if lowest < top and disagreement[top] <= least + TOP_MARGIN and \
            disagreement[lowest:top].max() >= disagreement[top] + TOP_PEAK and all(
                _seen_on_an_object(memory[view], cameras[view], pixels[top][index],
                                   np.append(xy, levels[top]), size)
                for index, view in enumerate(views)):
        return min(_evidenced(top, levels, seen_colours), reach)  # it does not rise
    return _evidenced(lowest, levels, seen_colours)


def _evidenced(index: int, levels: np.ndarray, colours: Sequence[np.ndarray]) -> float:
    """Return ``levels[index]``, or 0 where a view sees it as the heights below it.

    From :data:`FLAT_ABOVE` up, each view must see the surface's points differently from
    the points below it (:func:`_a_view_is_flat` of ``colours`` [L] of [2, N, 3] up to it).
    """
    if levels[index] >= FLAT_ABOVE - 1e-9 and _a_view_is_flat(np.stack(colours[:index + 1])):
        return 0.0
    return float(levels[index])


def _a_view_is_flat(colours: np.ndarray) -> bool:
    """Whether a view sees the grid alike at each level: ``colours`` [L, 2, N, 3] (NaN unseen).

    Each view's colours at a level are compared with its colours at the lowest level
    (mean RGB distance over the points seen at both); flat: within :data:`FLAT_VIEW` at
    every level.
    """
    if len(colours) < 2:
        return False
    distance = np.linalg.norm(colours - colours[:1], axis=-1)  # [L, 2, N]
    seen = ~np.isnan(distance)
    count = seen.sum(axis=-1)
    mean = np.where(seen, distance, 0.0).sum(axis=-1) / np.maximum(count, 1)
    mean[count == 0] = np.inf
    return bool(np.any(np.all(mean <= FLAT_VIEW, axis=0)))


def _seen_on_an_object(image: np.ndarray, camera: CameraCalibration, uv: np.ndarray,
                       point: np.ndarray, size: float) -> bool:
    """Whether the pixels ``uv`` [N, 2] of ``image`` [H, W, 3] show an object, not the table.

    Their median distance from the image inpainted over a disk about ``point``'s
    projection (radius :data:`EXTENT` times ``size`` m at its depth) exceeds
    :data:`COLOUR_THRESHOLD`, as an object's pixels do in
    :func:`~ctrl_world_ros.model.composite.held_object.find_held_object`.
    """
    background = _table_around(image, camera, point, size)
    distance = np.linalg.norm(image[uv[:, 1], uv[:, 0]].astype(np.float32)
                              - background[uv[:, 1], uv[:, 0]].astype(np.float32), axis=-1)
    return bool(np.median(distance) > COLOUR_THRESHOLD)


def _table_around(image: np.ndarray, camera: CameraCalibration, point: np.ndarray,
                  size: float) -> np.ndarray:
    """Return ``image`` [H, W, 3] inpainted over a disk about ``point`` [3]'s projection.

    The disk's radius is :data:`EXTENT` times ``size`` m at the point's depth: what the
    view would show there without the objects near the point (the table around them).
    """
    centre, depth = project_points(camera, point)
    radius = EXTENT * camera.fx * size / max(float(depth), 1e-3)
    region = disk(image.shape[:2], centre, radius)
    return cv2.inpaint(image, region.astype(np.uint8), 3, cv2.INPAINT_TELEA)


def _hull_top(memory: np.ndarray, memory_valid: np.ndarray,
              cameras: Sequence[CameraCalibration], views: Sequence[int], grid: np.ndarray,
              xy: np.ndarray, levels: np.ndarray, size: float) -> Optional[float]:
    """Return the highest of ``levels`` [L] (m) inside a narrow solid under ``grid``, or None.

    A height is inside the solid's visual hull where at least :data:`HULL_FRACTION` of the
    footprint's points ``grid`` [N, 2] are, in both ``views``, on something other than the
    table around them (:func:`_table_around`), and :data:`HULL_ALIKE` of them also of one
    chromaticity in both. The run of
    such heights must begin by :data:`HULL_START` and end below the last level (the views
    must see the solid end). None as well where the solid's colour (at half its height)
    spreads to :data:`RING_ALIKE` of a ring :data:`HULL_RING` about ``xy`` in both views:
    a bowl or a towel, whose inside or top the views agree on.
    """
    height, width = memory.shape[1:3]
    tables = [_table_around(memory[view], cameras[view], np.append(xy, levels[-1] / 2.0), size)
              for view in views]

    def colours(view: int, points: np.ndarray) -> np.ndarray:
        uv, _ = _project(cameras[view], points, height, width)
        return memory[view][uv[:, 1], uv[:, 0]].astype(np.float32)

    inside_hull = []
    for level in levels:
        points = np.concatenate([grid, np.full((len(grid), 1), level)], axis=1)
        on_object, seen = np.ones(len(grid), bool), []
        for index, view in enumerate(views):
            uv, inside = _project(cameras[view], points, height, width)
            colour = memory[view][uv[:, 1], uv[:, 0]].astype(np.float32)
            table = tables[index][uv[:, 1], uv[:, 0]].astype(np.float32)
            on_object &= inside & memory_valid[view][uv[:, 1], uv[:, 0]] & (
                np.linalg.norm(colour - table, axis=-1) > COLOUR_THRESHOLD)
            seen.append(colour)
        alike = np.linalg.norm(chromaticity(seen[0]) - chromaticity(seen[1]),
                               axis=-1) < CHROMA_THRESHOLD
        inside_hull.append(on_object.mean() >= HULL_FRACTION
                           and (on_object & alike).mean() >= HULL_ALIKE)
    starts = np.flatnonzero(np.asarray(inside_hull) & (levels <= HULL_START + 1e-9))
    if not len(starts):
        return None
    top = int(starts[0])
    while top + 1 < len(levels) and inside_hull[top + 1]:
        top += 1
    if top == len(levels) - 1:
        return None
    middle = np.concatenate([grid, np.full((len(grid), 1), levels[top] / 2.0)], axis=1)
    angles = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
    around = HULL_RING * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    ring = np.concatenate([xy + around, np.full((len(angles), 1), levels[top] / 2.0)], axis=1)
    spread = np.ones(len(ring), bool)
    for view in views:
        solid_colour = chromaticity(colours(view, middle)).mean(axis=0)
        spread &= np.linalg.norm(chromaticity(colours(view, ring)) - solid_colour,
                                 axis=-1) < CHROMA_THRESHOLD
    if spread.mean() >= RING_ALIKE:
        return None
    return float(levels[top])


def _project(camera: CameraCalibration, points: np.ndarray, height: int,
             width: int) -> Tuple[np.ndarray, np.ndarray]:
    """Return (pixels [N, 2], inside [N]) of ``points`` [N, 3] m in a ``height`` x ``width`` view.

    The pixels are the nearest (u, v), clipped into the image; ``inside`` marks the points
    that fall in it.
    """
    uv = np.round(project_points(camera, points)[0]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return np.clip(uv, 0, [width - 1, height - 1]), inside
