"""The object the gripper holds, as a layer of its own (imagination, fixed and flange views).

Measured cause (``docs/results.md``): in imagination a grasped object never left its place.
Its pixels sit in the hand's FK silhouette, the background memory behind them was kept
from before the grasp, and once the hand has gone the current frame holds them outside the
change gate. Here the robot's own knowledge moves it:

* at the frame the gripper closes (:func:`find_held_object`): in each fixed view, the
  background memory's pixels that differ from the memory inpainted there from its
  surroundings, connected to such pixels within :data:`SEARCH_RADIUS` of the grasp
  point's projection and nearer their median colour than the background's or of its
  chromaticity (a face in shade), are the object (none: the grasp missed, nothing is
  held). Given the flange pose (the model
  config's ``grasp_fit``), it is held only if it fits between the open fingers
  (:mod:`~ctrl_world_ros.model.composite.grasp_fit`: its centre triangulated from the two
  fixed views, where they place it to :data:`FIT_PRECISION`): where a finger comes down
  on it, the real gripper closes on nothing and it stays (a flange camera sees it stay).
  Closing fingers push what they hold to their middle, so it is then carried centred
  between them;
* while it is held (:meth:`HeldObjectLayer.draw`): a fixed view shows it moved with the
  grasp point's projection, and where it was the background takes its place; a camera on
  the flange shows a cube of the object's size and median colour at the grasp point;
* at the release: it falls straight down onto the surface below
  (:func:`~ctrl_world_ros.model.composite.support.support_height`:
  the lowest height at which the two fixed views agree on the colours over the middle of
  its footprint, the table or a bowl's floor; or, near the object let go, the top of a
  solid whose faces the views see differently, or of a narrow solid both views see under
  it (its visual hull): a block it is stacked on), the
  background memory takes it there, and the later frames show it there in front of all
  but the arm until the next grasp.

Plain numpy + OpenCV; what the layer needs is what a robot has: the published frames, the
background memory, the grasp point from FK and the rig calibration.
"""

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from ctrl_world_ros.model.composite.grasp_fit import fits_between_fingers, triangulated_centre
from ctrl_world_ros.robot.camera import CameraCalibration, project_points
from ctrl_world_ros.robot.description import FINGER_CLOSING_AXIS, GRIPPER_FINGER_TRAVEL

SEARCH_RADIUS = 0.035
"""Radius around the grasp point where the held object is looked for, m."""

EXTENT = 2.0
"""How far (in search radii) the pixels of an object found there may reach."""

COLOUR_THRESHOLD = 40.0
"""RGB distance (0-255 scale) from the inpainted background above which a pixel is object."""

CHROMA_THRESHOLD = 0.12
"""Chromaticity distance (RGB over its sum) within which a flange camera's pixel shows an
object's colour, lit or shaded (its colour there differs from the fixed views')."""

MIN_BRIGHTNESS = 60.0
"""RGB sum (0-765) below which a pixel is too dark for its chromaticity to tell."""

MIN_PIXELS = 3
"""Object pixels a fixed view needs to count as showing the object."""

SIZE_RANGE = (0.015, 0.08)
"""Bounds of the object's estimated edge, m."""

FIT_PRECISION = 0.01
"""How precisely (m: the rays' distance, and along the fingers' closing axis) the two fixed
views must place an object, within :data:`SEARCH_RADIUS` of the grasp point along the
approach, for the grasp to be judged by whether it fits between the fingers (else it is)."""


@dataclass(frozen=True)
class HeldObject:
    """An object in the gripper as the fixed views saw it at the grasp (V views of H x W).

    Attributes:
        pixels: [V, H, W, 3] uint8 the object's pixels at the grasp (0 elsewhere).
        mask: [V, H, W] bool where the object was at the grasp (empty for a flange view).
        anchor: [V, 2] float64 the grasp point's pixel (u, v) at the grasp.
        rest_height: the grasp point's height at the grasp, m (where it comes to rest).
        colour: [3] uint8 the object's median colour.
        size: the object's estimated edge, m.
        grasped: whether the fingers hold it (False: a finger came down on it; it stays
            where it is, and a flange camera sees it stay).

    """

    pixels: np.ndarray
    mask: np.ndarray
    anchor: np.ndarray
    rest_height: float
    colour: np.ndarray
    size: float
    grasped: bool = True


def disk(shape: Tuple[int, int], centre: np.ndarray, radius: float) -> np.ndarray:
    """Return [H, W] bool: the pixels within ``radius`` of ``centre`` (u, v)."""
    rows, cols = np.ogrid[0:shape[0], 0:shape[1]]
    return (cols - centre[0]) ** 2 + (rows - centre[1]) ** 2 <= radius ** 2


def _touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Return the 8-connected parts of ``mask`` [H, W] bool that overlap ``seeds``."""
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    hit = np.unique(labels[seeds & mask])
    return np.isin(labels, hit[hit > 0])


def find_held_object(memory: np.ndarray, memory_valid: np.ndarray,
                     cameras: Sequence[CameraCalibration], on_flange: Sequence[bool],
                     grasp_point: np.ndarray, flange: Optional[np.ndarray] = None,
                     half_opening: float = GRIPPER_FINGER_TRAVEL
                     ) -> Tuple[Optional[HeldObject], np.ndarray]:
    """Return the object at the grasp point (None: nothing there) and the memory without it.

    Args:
        memory: [V, H, W, 3] uint8 the background memory.
        memory_valid: [V, H, W] bool where it holds a pixel.
        cameras: each view's calibration with the flange at the grasp (model size).
        on_flange: per view, whether its camera rides on the flange.
        grasp_point: [3] the grasp point in the base frame, m.
        flange: [4, 4] the flange pose at the grasp (the fingers' axes); None: the fingers
            unknown, whatever is found is held where it is.
        half_opening: each finger's distance from the grasp point before it closes, m.

    Returns:
        The object (anchored centred between the fingers; ``grasped`` False when it does
        not fit between them), and [V, H, W, 3] the memory with the object's pixels
        replaced by the inpainted background (the memory itself when nothing is held).

    """
    views, height, width = memory.shape[:3]
    grasp_point = np.asarray(grasp_point, np.float64)
    mask = np.zeros((views, height, width), bool)
    anchor = np.zeros((views, 2))
    cleared = memory.copy()
    sizes, edges, colours = [], [], []
    for view in range(views):
        if on_flange[view]:
            continue
        camera = cameras[view]
        anchor[view], depth = project_points(camera, grasp_point)
        depth = max(float(depth), 1e-3)
        radius = camera.fx * SEARCH_RADIUS / depth
        seeds = disk((height, width), anchor[view], radius) & memory_valid[view]
        region = disk((height, width), anchor[view], EXTENT * radius) & memory_valid[view]
        if seeds.sum() < MIN_PIXELS:
            continue
        background = cv2.inpaint(memory[view], region.astype(np.uint8), 3, cv2.INPAINT_TELEA)
        distance = np.linalg.norm(memory[view].astype(np.float32)
                                  - background.astype(np.float32), axis=-1)
        differs = region & (distance > COLOUR_THRESHOLD)
        if (differs & seeds).sum() < MIN_PIXELS:
            continue
        pixels = memory[view].astype(np.float32)
        median = np.median(pixels[differs & seeds], axis=0)
        alike = np.linalg.norm(pixels - median, axis=-1) < distance  # nearer it than the table
        # its shaded faces too: the same chromaticity, darker (left behind, a face's few
        # pixels would be a ghost of the object where it was)
        alike |= _of_colour(memory[view], median)
        found = _touching(differs & alike, seeds)
        if found.sum() < MIN_PIXELS:
            continue
        mask[view] = found
        edge = _grown(found) & region  # its blended edge pixels too
        cleared[view][edge] = background[edge]
        colours.append(memory[view][found])
        sizes.append(float(np.sqrt(found.sum())) * depth / camera.fx)
        edges.append(max(float(np.sqrt(found.sum())) - 1.0, 1.0) * depth / camera.fx)
    if not colours:
        return None, memory
    pixels = np.where(mask[..., None], memory, 0).astype(np.uint8)
    colour = np.median(np.concatenate(colours), axis=0).astype(np.uint8)
    size = float(np.clip(np.median(sizes), *SIZE_RANGE))
    if flange is not None:
        flange = np.asarray(flange, np.float64)
        closing = flange[:3, :3] @ np.asarray(FINGER_CLOSING_AXIS, np.float64)
        centre, spread = triangulated_centre(mask, cameras, on_flange, closing)
        if centre is not None and spread <= FIT_PRECISION and abs(
                float((centre - grasp_point) @ flange[:3, 2])) <= SEARCH_RADIUS:
            edge = float(np.median(edges))
            if not fits_between_fingers(centre - grasp_point, closing, flange[:3, 0], edge,
                                        half_opening):
                return HeldObject(pixels, mask, anchor, float(grasp_point[2]), colour, size,
                                  grasped=False), memory
            # the closing fingers push it to their middle: anchor it there
            along = float((centre - grasp_point) @ closing)
            for view in range(views):
                if mask[view].any():
                    anchor[view] = project_points(cameras[view],
                                                  grasp_point + along * closing)[0]
    return HeldObject(pixels, mask, anchor, float(grasp_point[2]), colour, size), cleared


def _grown(mask: np.ndarray) -> np.ndarray:
    """Return ``mask`` [..., H, W] bool grown by one pixel (8-neighbourhood)."""
    kernel = np.ones((3, 3), np.uint8)
    if mask.ndim == 2:
        return cv2.dilate(mask.astype(np.uint8), kernel) > 0
    return np.stack([_grown(m) for m in mask])


def _of_colour(image: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """Return [H, W] bool: the pixels of ``image`` [H, W, 3] uint8 of ``colour`` [3] lit or shaded.

    Their chromaticity (RGB over its sum) is within :data:`CHROMA_THRESHOLD` of the
    colour's, and they are not too dark to tell (RGB sum at least :data:`MIN_BRIGHTNESS`).
    """
    pixels = image.astype(np.float32)
    return (np.linalg.norm(chromaticity(pixels) - chromaticity(colour), axis=-1)
            < CHROMA_THRESHOLD) & (pixels.sum(axis=-1) >= MIN_BRIGHTNESS)


def chromaticity(colours: np.ndarray) -> np.ndarray:
    """Return [..., 3] float ``colours`` [..., 3] (RGB, any scale) over their sum (0 stays 0)."""
    colours = np.asarray(colours, np.float32)
    return colours / np.maximum(colours.sum(axis=-1, keepdims=True), 1.0)


def _shifted(image: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Return ``image`` [H, W, ...] moved by the whole-pixel ``offset`` (u, v); 0 outside."""
    du, dv = (int(round(float(o))) for o in offset)
    out = np.zeros_like(image)
    height, width = image.shape[:2]
    src_rows = slice(max(0, -dv), min(height, height - dv))
    dst_rows = slice(max(0, dv), min(height, height + dv))
    src_cols = slice(max(0, -du), min(width, width - du))
    dst_cols = slice(max(0, du), min(width, width + du))
    if src_rows.start < src_rows.stop and src_cols.start < src_cols.stop:
        out[dst_rows, dst_cols] = image[src_rows, src_cols]
    return out


class HeldObjectLayer:
    """Draws a held object into the published frames of one episode (see the module).

    Args:
        on_flange: per view, whether its camera rides on the flange.

    """

    def __init__(self, on_flange: Sequence[bool]) -> None:
        """Start with nothing held."""
        self._on_flange = np.array([bool(v) for v in on_flange])
        self._held: Optional[HeldObject] = None
        self._cube: Optional[np.ndarray] = None  # [V, H, W] the flange views' cube, last
        self._cube_chunks = 0  # chunks in which a let-go cube is still cleared
        self._origin: Optional[np.ndarray] = None  # [V, H, W] where the chunk's current
        # frame may show it (its last drawing, and what the arm hid of earlier ones)
        self._last: Optional[np.ndarray] = None  # the same for the next chunk
        self._resting: Optional[Tuple[np.ndarray, np.ndarray]] = None  # mask, pixels
        self._missed: Optional[np.ndarray] = None  # [3] the colour of what a finger is on

    @property
    def held(self) -> Optional[HeldObject]:
        """Return the held object (None: nothing held)."""
        return self._held

    @property
    def missed(self) -> bool:
        """Return whether a finger is on an object (grasped, but nothing held)."""
        return self._missed is not None

    @property
    def closed(self) -> bool:
        """Return whether a grasp is on (an object held, or a finger on one) until let go."""
        return self._held is not None or self._missed is not None

    @property
    def idle(self) -> bool:
        """Return whether nothing is held, missed or resting where let go (draw: a no-op)."""
        return not self.closed and self._resting is None

    def grasp(self, held: Optional[HeldObject]) -> None:
        """Start holding ``held`` (from :func:`find_held_object`; None: nothing there).

        An object ``held`` that is not ``grasped`` stays where it is until the gripper
        opens; a flange camera sees the static world where the frame shows its colour.
        """
        self._missed = None if held is None or held.grasped else held.colour
        held = held if held is not None and held.grasped else None
        self._held = held
        self._resting = None
        self._cube = None
        self._origin = None if held is None else _grown(held.mask)
        self._last = self._origin

    def end_chunk(self) -> None:
        """Start the next chunk: its current frame is the last frame drawn."""
        self._origin = self._last
        self._cube_chunks = max(0, self._cube_chunks - 1)
        if not self._cube_chunks:
            self._cube = None

    def draw(self, frame: np.ndarray, background: np.ndarray, arm: np.ndarray,
             cameras: Sequence[CameraCalibration], grasp_point: np.ndarray,
             released: bool, shift: Optional[np.ndarray] = None,
             surface: float = 0.0) -> np.ndarray:
        """Draw the held object into ``frame`` in place; return where it is [V, H, W] bool.

        Each frame of a chunk is predicted from the chunk's current frame, so a fixed view
        may show the object where the current frame does (copied) and moved from there
        with the grasp point (``shift``, the carried candidate): those pixels take the
        background wherever the arm does not cover them.

        Args:
            frame: [V, H, W, 3] uint8 a published frame (changed in place).
            background: [V, H, W, 3] uint8 the background where the object was drawn
                before (fixed views: the memory; a flange view: the static world seen
                from there, taken where the cube was from the frame it is let go in to
                the end of the next chunk).
            arm: [V, H, W] bool the arm in this frame (not painted over by the background).
            cameras: each view's calibration at this frame.
            grasp_point: [3] the grasp point at this frame, m.
            released: the gripper opened at this frame: the object comes to rest below
                the grasp point and nothing is held afterwards (the later frames show it
                there, in front of all but the arm, until the next :meth:`grasp`: the
                network would otherwise redraw it where the retreating hand uncovers it).
            shift: [V, 2] the grasp point's pixel motion (u, v) from the chunk's current
                frame to this one (None: none).
            surface: the height of the surface a let-go object lands on, m (the grasp
                point then rests ``rest_height`` above it: the object was grasped from the
                table; :func:`~ctrl_world_ros.model.composite.support.support_height`).

        """
        held = self._held
        drawn = np.zeros(frame.shape[:3], bool)
        fixed = ~self._on_flange
        if self._missed is not None:
            if released:
                self._missed = None
                return drawn
            for view in np.flatnonzero(self._on_flange):  # it stays below the fingers
                drawn[view] = _of_colour(frame[view], self._missed)
                frame[view][drawn[view]] = background[view][drawn[view]]
            return drawn
        if held is not None:
            grasp_point = np.asarray(grasp_point, np.float64)
            point = (np.array([grasp_point[0], grasp_point[1],
                               float(surface) + held.rest_height])
                     if released else grasp_point)
            offsets = {view: project_points(cameras[view], point)[0] - held.anchor[view]
                       for view in np.flatnonzero(fixed)}
            for view, offset in offsets.items():
                drawn[view] = _shifted(held.mask[view], offset)
        elif self._resting is not None:  # let go earlier: it stays there
            drawn = self._resting[0] & ~arm
        elif self._origin is None:
            return drawn
        if self._origin is not None:
            stale = self._origin.copy()
            for view in np.flatnonzero(fixed):
                if shift is not None:
                    stale[view] |= _shifted(self._origin[view], shift[view])
            stale &= fixed[:, None, None] & ~drawn
            leave = stale & ~arm
            frame[leave] = background[leave]
            self._last = drawn | (stale & arm)
        else:
            self._last = drawn.copy()
        if held is None:
            frame[drawn] = self._resting[1][drawn]
            if self._cube is not None:  # the flange camera's copies of the cube
                frame[self._cube] = background[self._cube]
            return drawn
        for view in np.flatnonzero(self._on_flange):
            if released:  # what the camera sees below the fingers without it
                if self._cube is not None:
                    frame[view][self._cube[view]] = background[view][self._cube[view]]
            else:
                drawn[view] = self._draw_cube(frame[view], cameras[view], grasp_point)
        for view, offset in offsets.items():
            pixels = _shifted(held.pixels[view], offset)
            frame[view][drawn[view]] = pixels[drawn[view]]
        if released:
            self._resting = (drawn.copy(), np.where(drawn[..., None], frame, 0))
            self._held = None
            self._cube_chunks = 2  # this chunk's frames and the next chunk's
        else:
            self._cube = drawn & self._on_flange[:, None, None]
        return drawn

    def _draw_cube(self, image: np.ndarray, camera: CameraCalibration,
                   centre: np.ndarray) -> np.ndarray:
        """Paint the held cube (edge ``size``, axis-aligned) into ``image``; return its mask."""
        half = self._held.size / 2.0
        signs = np.array(np.meshgrid((-1, 1), (-1, 1), (-1, 1))).reshape(3, -1).T
        corners = centre + half * signs.astype(np.float64)
        uv, depth = project_points(camera, corners)
        mask = np.zeros(image.shape[:2], np.uint8)
        if (depth > 1e-3).all():
            hull = cv2.convexHull(np.round(uv).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1)
        region = mask > 0
        image[region] = self._held.colour
        return region
