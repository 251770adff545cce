"""What the robot knows about a chunk's images: arm masks, the change gate, camera warps.

For the current frame and each future frame of a chunk (joints from the adapter, the
rig calibration of the episode), per view at the model's view size:

* ``arm``: where the arm is (FK + calibration, :class:`~ctrl_world_ros.robot.arm_geometry.
  ArmRenderer`), for the current frame and every future frame;
* ``change``: where the image may differ from the current frame: the pixels of the links
  that move (at both poses) and, when the hand moves or the gripper acts, the carry region
  below the fingers, dilated; for a camera on the flange, the whole view if the flange
  moves or the gripper acts. Everything else is the current frame, exactly;
* ``shift``: the grasp point's pixel motion (what a held object does in a fixed view);
* ``arm_source``: for the pixels of a moving link at a future frame, where that link's
  surface was in the current frame (each link's image motion fitted as an affine map
  from its capsules' projections): the current arm moved link by link to its new pose;
  ``arm_valid`` where that pixel showed the same link now;
* ``homography``: for a camera on the flange, the table-plane homography from a future
  frame's pixels to the current frame's (the static world seen from the moved camera);
  the identity for fixed cameras;
* ``reference_*`` (with a reference frame, the episode's first, real one): the same arm
  motion and wrist homography from the reference frame's link poses instead of the
  current frame's, for every arm pixel of a future frame (not only the moving links):
  in imagination the current frame is itself imagined, and a candidate taken from it
  carries its errors into the next chunk; the first frame never degrades.

Without a calibration every view may change everywhere, masks are zero, warps identity.
Plain numpy + OpenCV.
"""

from dataclasses import dataclass, replace
from typing import Optional, Tuple

import cv2
import numpy as np

from ctrl_world_ros.model.composite.relief import relief_source
from ctrl_world_ros.robot.arm_geometry import ArmRenderer
from ctrl_world_ros.robot.camera import (CameraCalibration, plane_homography,
                                         RigCalibration)


@dataclass(frozen=True)
class ChunkGeometry:
    """Geometry of one chunk (F future frames, V views of H x W).

    Attributes:
        arm_current: [V, H, W] float32 0/1, the arm in the current frame.
        arm_future: [F, V, H, W] float32 0/1, the arm in each future frame.
        occupied: [V, H, W] bool, the dilated arm (and carry region) now: what the
            background memory must not take from the current frame.
        occupied_future: [F, V, H, W] bool, the same for each future frame.
        carry_future: [F, V, H, W] bool, the carry region below the fingers (dilated)
            outside the arm at each future frame: where a held object is.
        change: [F, V, H, W] float32 0/1, where a future frame may differ from the current.
        shift: [F, V, 2] float32 grasp point motion (u, v), pixels.
        homography: [F, V, 3, 3] float32, future pixel -> current pixel (static world).
        arm_source: [F, V, H, W, 2] float32, the current-frame pixel (u, v) each future
            pixel of a moving link comes from (elsewhere the pixel itself).
        arm_valid: [F, V, H, W] float32 0/1, where ``arm_source`` shows the same link now.
        calibrated: whether the geometry came from a calibration.
        reference_source: [F, V, H, W, 2] float32, the reference-frame pixel each future
            arm pixel comes from (None without a reference).
        reference_valid: [F, V, H, W] float32 0/1, where ``reference_source`` shows the
            same link in the reference frame.
        reference_homography: [F, V, 3, 3] float32, future pixel -> reference pixel
            (static world; identity for fixed cameras).
        reference_static_valid: [F, V, H, W] float32 0/1, for a camera on the flange
            where ``reference_homography`` (or ``reference_static_source``) lands inside
            the reference view (0 elsewhere).
        reference_static_source: [F, V, H, W, 2] float32, with the first frame's relief
            (:mod:`~ctrl_world_ros.model.composite.relief`): for a camera on the flange
            the reference pixel each pixel shows, objects where they stand (replaces
            ``reference_homography`` there; None without a relief).
        reference_static_bare: [F, V, H, W] bool, where such a pixel sees the table that
            an object hides in the reference (to be taken from the reference with its
            objects inpainted away).
        future_link: [F, V, H, W] int16, the link shown at each pixel of a future frame
            (the most distal one covering it; -1: no link, or a camera on the flange).
        reference_link: [V, H, W] int16, the same for the reference frame.
        on_flange: per view, whether its camera rides on the flange (None: uncalibrated).
        hand_link: the index of the hand's link in ``future_link`` (None: uncalibrated).

    """

    arm_current: np.ndarray
    arm_future: np.ndarray
    occupied: np.ndarray
    occupied_future: np.ndarray
    carry_future: np.ndarray
    change: np.ndarray
    shift: np.ndarray
    homography: np.ndarray
    arm_source: np.ndarray
    arm_valid: np.ndarray
    calibrated: bool
    reference_source: Optional[np.ndarray] = None
    reference_valid: Optional[np.ndarray] = None
    reference_homography: Optional[np.ndarray] = None
    reference_static_valid: Optional[np.ndarray] = None
    reference_static_source: Optional[np.ndarray] = None
    reference_static_bare: Optional[np.ndarray] = None
    future_link: Optional[np.ndarray] = None
    reference_link: Optional[np.ndarray] = None
    on_flange: Optional[Tuple[bool, ...]] = None
    hand_link: Optional[int] = None


class GeometryBuilder:
    """Builds :class:`ChunkGeometry` from joints, grippers and a rig calibration.

    Args:
        renderer: the arm rasteriser.
        height: view height, pixels.
        width: view width, pixels.
        num_views: views of the model.
        dilation: pixels added around the change region and the occupied region.
        tolerance: link motion below which a link counts as still, m.

    """

    def __init__(self, renderer: ArmRenderer, height: int, width: int, num_views: int,
                 dilation: int = 2, tolerance: float = 5e-4) -> None:
        """Keep the settings; the dilation kernel is made once."""
        self._renderer = renderer
        self._size = (int(height), int(width))
        self._views = int(num_views)
        self._tolerance = float(tolerance)
        self._kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                  (2 * dilation + 1, 2 * dilation + 1))
                        if dilation > 0 else None)
        self._flange = renderer.flange_index
        rows, cols = np.mgrid[0:self._size[0], 0:self._size[1]]
        self._grid = np.stack([cols, rows], axis=-1).astype(np.float32)

    @property
    def renderer(self) -> ArmRenderer:
        """Return the arm rasteriser."""
        return self._renderer

    def _dilate(self, mask: np.ndarray) -> np.ndarray:
        if self._kernel is None:
            return mask
        return cv2.dilate(mask.astype(np.uint8), self._kernel).astype(bool)

    def uncalibrated(self, frames: int) -> ChunkGeometry:
        """Return the geometry of a chunk without calibration (everything may change)."""
        v, (h, w) = self._views, self._size
        eye = np.broadcast_to(np.eye(3, dtype=np.float32), (frames, v, 3, 3)).copy()
        return ChunkGeometry(
            arm_current=np.zeros((v, h, w), np.float32),
            arm_future=np.zeros((frames, v, h, w), np.float32),
            occupied=np.zeros((v, h, w), bool),
            occupied_future=np.zeros((frames, v, h, w), bool),
            carry_future=np.zeros((frames, v, h, w), bool),
            change=np.ones((frames, v, h, w), np.float32),
            shift=np.zeros((frames, v, 2), np.float32), homography=eye,
            arm_source=np.broadcast_to(self._grid, (frames, v, h, w, 2)).copy(),
            arm_valid=np.zeros((frames, v, h, w), np.float32), calibrated=False)

    def occupancy(self, poses: np.ndarray, rig: RigCalibration) -> np.ndarray:
        """Return the dilated arm + carry region [V, H, W] bool at link poses [L, 4, 4]."""
        cameras = rig.at(poses[self._flange])
        v, (h, w) = self._views, self._size
        out = np.zeros((v, h, w), bool)
        for view in range(v):
            if not rig.on_flange[view]:
                out[view] = self._dilate(self._renderer.render(poses, cameras[view]) > 0)
        return out

    def build(self, current: np.ndarray, future: np.ndarray, gripper_current: float,
              gripper_future: np.ndarray, rig: Optional[RigCalibration],
              reference: Optional[np.ndarray] = None,
              relief: Optional[np.ndarray] = None) -> ChunkGeometry:
        """Return the geometry of a chunk.

        Args:
            current: [L, 4, 4] link poses now (:meth:`ArmRenderer.link_poses`).
            future: [F, L, 4, 4] link poses of the future frames.
            gripper_current: gripper now, 0 open .. 1 closed.
            gripper_future: [F] gripper of the future frames.
            rig: the rig calibration at the model's view size, or None.
            reference: [L, 4, 4] link poses of the reference frame, or None (no
                ``reference_*`` fields).
            relief: [V, H, W] float32 the reference frame's heights above the table
                (:func:`~ctrl_world_ros.model.composite.relief.reference_relief`; used for
                the cameras on the flange), or None: the table plane.

        """
        frames = future.shape[0]
        if rig is None:
            return self.uncalibrated(frames)
        if rig.num_views != self._views:
            raise ValueError(f'the calibration has {rig.num_views} views, the model '
                             f'{self._views}')
        renderer = self._renderer
        v, (h, w) = self._views, self._size
        carry = np.uint16(renderer.carry_bit)
        cams_now = rig.at(current[self._flange])
        bits_now = [renderer.render(current, cams_now[view]) if not rig.on_flange[view]
                    else None for view in range(v)]
        arm_current = np.zeros((v, h, w), np.float32)
        occupied = np.zeros((v, h, w), bool)
        for view, bits in enumerate(bits_now):
            if bits is not None:
                arm_current[view] = (bits & ~carry) > 0
                occupied[view] = self._dilate(bits > 0)
        arm_future = np.zeros((frames, v, h, w), np.float32)
        occupied_future = np.zeros((frames, v, h, w), bool)
        carry_future = np.zeros((frames, v, h, w), bool)
        change = np.zeros((frames, v, h, w), np.float32)
        shift = np.zeros((frames, v, 2), np.float32)
        homography = np.broadcast_to(np.eye(3, dtype=np.float32), (frames, v, 3, 3)).copy()
        arm_source = np.broadcast_to(self._grid, (frames, v, h, w, 2)).copy()
        arm_valid = np.zeros((frames, v, h, w), np.float32)
        future_bits = np.zeros((frames, v, h, w), np.uint16)
        for f in range(frames):
            moved = np.uint16(renderer.moved_bits(current, future[f], gripper_current,
                                                  float(gripper_future[f]), self._tolerance))
            cams = rig.at(future[f][self._flange])
            for view in range(v):
                if rig.on_flange[view]:
                    if moved:
                        change[f, view] = 1.0
                        homography[f, view] = plane_homography(cams[view], cams_now[view])
                    continue
                bits = future_bits[f, view] = renderer.render(future[f], cams[view])
                arm_future[f, view] = (bits & ~carry) > 0
                occupied_future[f, view] = self._dilate(bits > 0)
                carry_future[f, view] = self._dilate((bits & carry) > 0) & ~(
                    arm_future[f, view] > 0)
                if moved:
                    region = ((bits & moved) > 0) | ((bits_now[view] & moved) > 0)
                    change[f, view] = self._dilate(region)
                if moved:
                    self._link_sources(bits & ~carry, moved, bits_now[view], current,
                                       future[f], cams_now[view], cams[view],
                                       arm_source[f, view], arm_valid[f, view])
                shift[f, view] = (renderer.tcp_pixel(future[f][self._flange], cams[view])
                                  - renderer.tcp_pixel(current[self._flange], cams_now[view]))
        geometry = ChunkGeometry(arm_current, arm_future, occupied, occupied_future,
                                 carry_future, change, shift, homography, arm_source,
                                 arm_valid, True, on_flange=tuple(rig.on_flange),
                                 hand_link=self._flange)
        if reference is None:
            return geometry
        return self._with_reference(geometry, reference, future, future_bits, rig, relief)

    def _with_reference(self, geometry: ChunkGeometry, reference: np.ndarray,
                        future: np.ndarray, future_bits: np.ndarray,
                        rig: RigCalibration, relief: Optional[np.ndarray]) -> ChunkGeometry:
        """Return ``geometry`` with the ``reference_*`` fields.

        ``reference`` [L, 4, 4] are the reference frame's link poses, ``future`` [F, L, 4, 4]
        the future frames', ``future_bits`` [F, V, H, W] their rendered links, ``relief``
        as in :meth:`build`.
        """
        renderer = self._renderer
        frames = future.shape[0]
        v, (h, w) = self._views, self._size
        carry = np.uint16(renderer.carry_bit)
        every_link = int(np.uint16(0xFFFF) & ~carry)
        cams_ref = rig.at(reference[self._flange])
        bits_ref = [renderer.render(reference, cams_ref[view]) if not rig.on_flange[view]
                    else None for view in range(v)]
        source = np.broadcast_to(self._grid, (frames, v, h, w, 2)).copy()
        valid = np.zeros((frames, v, h, w), np.float32)
        static_valid = np.zeros((frames, v, h, w), np.float32)
        future_link = np.full((frames, v, h, w), -1, np.int16)
        reference_link = np.full((v, h, w), -1, np.int16)
        for view, bits in enumerate(bits_ref):
            if bits is not None:
                reference_link[view] = self._top_link(bits & ~carry)
        homography = np.broadcast_to(np.eye(3, dtype=np.float32), (frames, v, 3, 3)).copy()
        static_source = None if relief is None else np.broadcast_to(
            self._grid, (frames, v, h, w, 2)).copy()
        bare = None if relief is None else np.zeros((frames, v, h, w), bool)
        for f in range(frames):
            cams = rig.at(future[f][self._flange])
            for view in range(v):
                if rig.on_flange[view]:
                    matrix = plane_homography(cams[view], cams_ref[view])
                    homography[f, view] = matrix
                    static_valid[f, view] = self._lands_inside(matrix)
                    if relief is not None:
                        static_source[f, view], bare[f, view] = relief_source(
                            cams[view], cams_ref[view], relief[view], self._grid)
                    continue
                future_link[f, view] = self._top_link(future_bits[f, view] & ~carry)
                self._link_sources(future_bits[f, view] & ~carry, every_link, bits_ref[view],
                                   reference, future[f], cams_ref[view], cams[view],
                                   source[f, view], valid[f, view], top=future_link[f, view],
                                   top_now=reference_link[view])
        return replace(geometry, reference_source=source, reference_valid=valid,
                       reference_homography=homography, reference_static_valid=static_valid,
                       reference_static_source=static_source, reference_static_bare=bare,
                       future_link=future_link, reference_link=reference_link)

    def _lands_inside(self, matrix: np.ndarray) -> np.ndarray:
        """Return [H, W] float32: 1 where homography ``matrix`` maps a pixel into the view."""
        h, w = self._size
        points = np.concatenate([self._grid.reshape(-1, 2),
                                 np.ones((h * w, 1), np.float32)], axis=1) @ matrix.T
        depth = points[:, 2] * np.sign(points[(h // 2) * w + w // 2, 2])  # the centre's side
        with np.errstate(divide='ignore', invalid='ignore'):
            u, v = points[:, 0] / points[:, 2], points[:, 1] / points[:, 2]
        inside = (depth > 1e-9) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (
            v <= h - 0.5)  # the pixel squares' extent
        return inside.reshape(h, w).astype(np.float32)

    def _link_sources(self, bits: np.ndarray, moved: int, bits_now: np.ndarray,
                      current: np.ndarray, future: np.ndarray, camera_now: CameraCalibration,
                      camera: CameraCalibration, source: np.ndarray, valid: np.ndarray,
                      top: Optional[np.ndarray] = None,
                      top_now: Optional[np.ndarray] = None) -> None:
        """Fill ``source`` [H, W, 2] and ``valid`` [H, W] for the moving links of one view.

        Each arm pixel belongs to the most distal link covering it (the hand in front of
        the forearm; ``top``: :meth:`_top_link` of ``bits`` when already known); a moving
        link's pixels take their source from its affine image motion, valid where the
        current frame shows that link there (given ``top_now``, the current frame's
        :meth:`_top_link`: as the most distal link there, so not behind another one).
        """
        if top is None:
            top = self._top_link(bits)
        covered = top >= 0
        if not covered.any():
            return
        links = np.unique(top[covered])
        links = links[(moved >> links.astype(np.int64)) & 1 > 0]
        if not len(links):
            return
        motions = self._renderer.link_motions(links, current, future, camera_now, camera)
        row_of = np.full(int(links.max()) + 1, -1, np.int64)
        row_of[links] = np.arange(len(links))
        rows_of_top = np.where(covered, row_of[np.clip(top, 0, len(row_of) - 1)], -1)
        pixels = rows_of_top >= 0
        link = top[pixels]
        motion = motions[rows_of_top[pixels]]  # [N, 2, 3]
        grid = self._grid[pixels]
        uv = np.einsum('nk,njk->nj', grid, motion[:, :, :2].astype(np.float32)) + motion[:, :, 2]
        source[pixels] = uv
        height, width = bits.shape
        cols, rows = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
        same = np.zeros(len(uv), bool)
        if top_now is not None:
            same[inside] = top_now[rows[inside], cols[inside]] == link[inside]
        else:
            same[inside] = (bits_now[rows[inside], cols[inside]].astype(np.int64)
                            >> link[inside].astype(np.int64)) & 1 > 0
        valid[pixels] = same

    @staticmethod
    def _top_link(bits: np.ndarray) -> np.ndarray:
        """Return [H, W] int16: the most distal link's index at each pixel of ``bits``, or -1."""
        top = np.full(bits.shape, -1, np.int16)
        covered = bits > 0
        top[covered] = np.floor(np.log2(bits[covered].astype(np.float64))).astype(np.int16)
        return top
