"""The compositing world model inside the imagination engine: geometry, memory, sampling.

Per chunk: link poses of the current frame and of the chunk's future frames (FK of the
adapter's joints), the chunk geometry from the episode's rig calibration, the background
memory (newest unoccluded pixel of every frame so far, updated with each published
frame: pose-conditioned retrieval through the arm's FK-rendered occupancy), then a few
Euler steps of the model.

With the config's ``grasp_memory`` the memory under the grasp point follows the gripper: when it
closes the remembered pixels there are forgotten (the object may leave with the hand;
the model then sees the surroundings inpainted), when it opens they are taken from the
frame of the release (what the hand lets go stays where it was put). With its
``held_object`` the held object is a layer of its own instead
(:mod:`~ctrl_world_ros.model.composite.held_object`): found in the memory where the gripper
closes, drawn moved with the grasp point into the published frames, written into the
memory where the gripper opens. Without a calibration the model runs without arm masks
(said once in the log).
"""

import logging
from typing import Optional

import numpy as np
import torch

from ctrl_world_ros.model.cancellation import StopCheck
from ctrl_world_ros.model.composite.geometry import ChunkGeometry, GeometryBuilder
from ctrl_world_ros.model.composite.held_object import find_held_object, HeldObjectLayer
from ctrl_world_ros.model.composite.images import reference_static_views, unstack_views
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.composite.relief import bare_reference, reference_relief
from ctrl_world_ros.model.composite.support import support_height
from ctrl_world_ros.robot.arm_geometry import ArmRenderer
from ctrl_world_ros.robot.camera import RigCalibration
from ctrl_world_ros.robot.description import gripper_to_finger, RobotDescription

LOGGER = logging.getLogger(__name__)
GRIPPER_ACTS = 0.25
"""Gripper position (0 open .. 1 closed) whose crossing counts as grasping or releasing."""


class CompositePredictor:
    """Predicts chunks with a :class:`CompositeWorldModel` and keeps its background memory.

    Args:
        model: the model (eval mode).
        steps: Euler steps per chunk.
        description: the arm (link names and URDF for the masks).
        grasp_memory: let the memory under the grasp point follow the gripper (default:
            the model config's).

    """

    def __init__(self, model: CompositeWorldModel, steps: int = 2,
                 description: RobotDescription = RobotDescription(),
                 grasp_memory: Optional[bool] = None) -> None:
        """Build the arm renderer and the geometry builder once."""
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f'steps must be a positive int, got {steps!r}')
        cfg = model.config
        self._model = model.eval()
        self._steps = steps
        self._builder = GeometryBuilder(ArmRenderer(description), cfg.view_height,
                                        cfg.view_width, cfg.num_views, cfg.change_dilation,
                                        cfg.motion_tolerance)
        self._rig: Optional[RigCalibration] = None
        self._background: Optional[np.ndarray] = None
        self._valid: Optional[np.ndarray] = None
        self._first: Optional[np.ndarray] = None
        self._first_poses: Optional[np.ndarray] = None
        self._relief: Optional[np.ndarray] = None  # [V, H, W] the first frame's heights
        self._bare: Optional[np.ndarray] = None  # the first frame, its objects inpainted
        self._warned = False
        self._grasp_memory = cfg.grasp_memory if grasp_memory is None else bool(grasp_memory)
        self._layer: Optional[HeldObjectLayer] = None

    @property
    def calibrated(self) -> bool:
        """Return whether the current episode has a rig calibration."""
        return self._rig is not None

    @property
    def memory(self):
        """Return copies of the background memory [V, H, W, 3] and where it saw [V, H, W]."""
        return self._background.copy(), self._valid.copy()

    def reset(self, images: np.ndarray, joints: np.ndarray,
              rig: Optional[RigCalibration]) -> None:
        """Start an episode from views [V, H, W, 3] uint8 (model size) at joints [7]."""
        self._rig = rig
        if rig is None and not self._warned:
            LOGGER.warning('the initial observation has no camera calibration: the world '
                           'model runs without arm masks (static content is not held exactly)')
            self._warned = True
        self._background = np.zeros_like(images)
        self._valid = np.zeros(images.shape[:3], bool)
        self._first = np.array(images, np.uint8)
        self._first_poses = self._builder.renderer.link_poses(
            np.asarray(joints, np.float64)[None])[0]
        self._layer = (HeldObjectLayer(rig.on_flange) if rig is not None
                       and self._model.config.held_object else None)
        self._relief, self._bare = self._first_relief(rig)
        if rig is not None:
            self._remember(images[None], self._builder.occupancy(self._first_poses, rig)[None])

    def _first_relief(self, rig: Optional[RigCalibration]):
        """Return the first frame's relief [V, H, W] and bare frame (None, None: not used).

        With the config's ``wrist_relief`` (and ``reference_frame``): the flange cameras'
        heights of the first frame from the fixed views
        (:mod:`~ctrl_world_ros.model.composite.relief`), 0 in the fixed views.
        """
        cfg = self._model.config
        if rig is None or not (cfg.wrist_relief and cfg.reference_frame):
            return None, None
        cameras = rig.at(self._first_poses[self._builder.renderer.flange_index])
        relief = np.zeros(self._first.shape[:3], np.float32)
        bare = self._first.copy()
        for view, on_flange in enumerate(rig.on_flange):
            if on_flange:
                heights = reference_relief(self._first, cameras, rig.on_flange, view)
                if heights is None:
                    return None, None
                relief[view] = heights
                bare[view] = bare_reference(self._first[view], heights)
        return relief, bare

    def _remember(self, frames: np.ndarray, occupied: np.ndarray) -> None:
        """Update the background memory with frames [N, V, H, W, 3], arm at [N, V, H, W]."""
        for frame, taken in zip(frames, occupied):
            free = ~taken
            np.copyto(self._background, frame, where=free[..., None])
            self._valid |= free

    def predict(self, current: np.ndarray, joints: np.ndarray, grippers: np.ndarray,
                poses: np.ndarray, generator: torch.Generator, valid_frames: int,
                should_stop: StopCheck = None) -> np.ndarray:
        """Return the future frames [F, V, H, W, 3] uint8 of one chunk.

        Args:
            current: [V, H, W, 3] uint8 the current frame.
            joints: [F + 1, 7] joints now and at the F future frames, rad.
            grippers: [F + 1] gripper now and at the future frames.
            poses: [F + 1, 7] flange pose + gripper now and at the future frames.
            generator: the sampling noise.
            valid_frames: how many future frames enter the memory (the chunk's valid ones).
            should_stop: polled between denoising steps (PredictionCancelled).

        """
        model = self._model
        link_poses = self._builder.renderer.link_poses(joints)
        reference = self._first_poses if model.config.reference_frame else None
        geometry = self._builder.build(link_poses[0], link_poses[1:], float(grippers[0]),
                                       np.asarray(grippers[1:], np.float64), self._rig,
                                       reference=reference, relief=self._relief)
        valid = self._valid if self._rig is not None else np.zeros_like(self._valid)
        inputs = model.prepare(current[None], [geometry], self._background[None], valid[None],
                               poses[:1], poses[None, 1:], reference=self._first[None],
                               reference_bare=None if self._bare is None else self._bare[None])
        frames, generated = model.sample(inputs, self._steps, generator, should_stop,
                                         hard=model.config.hard_mixture, return_generated=True)
        views = model.config.num_views
        images = unstack_views(frames[0], views)
        if self._rig is not None:
            kept = geometry.occupied_future[:valid_frames]
            if not model.config.remember_generated:
                shape = (generated.shape[1], views, -1, generated.shape[-1])
                made = (generated[0].reshape(shape) > 0.5).cpu().numpy()
                kept = kept | made[:valid_frames]
            if self._layer is not None:
                kept = kept | self._draw_held(images[:valid_frames], link_poses[1:],
                                              np.asarray(grippers, np.float64), geometry)
            self._remember(images[:valid_frames], kept)
            if self._grasp_memory and self._layer is None:
                self._follow_gripper(images[:valid_frames], geometry.carry_future,
                                     np.asarray(grippers, np.float64)[:valid_frames + 1])
        return images

    def _draw_held(self, frames: np.ndarray, link_poses: np.ndarray, grippers: np.ndarray,
                   geometry: ChunkGeometry) -> np.ndarray:
        """Draw the held object into a chunk's frames in place; return where [N, V, H, W].

        ``frames`` [N, V, H, W, 3] are the published frames, ``link_poses`` [F >= N, L, 4,
        4] theirs, ``grippers`` [N + 1] the gripper now and at them, ``geometry`` the
        chunk's. The object is looked for in the memory where the gripper closes and
        written into it where the gripper opens; a flange camera then shows the first
        frame's static world where the object was
        (:mod:`~ctrl_world_ros.model.composite.held_object`).
        """
        renderer = self._builder.renderer
        shown = np.zeros(frames.shape[:4], bool)
        arm = geometry.arm_future > 0.5
        for index, frame in enumerate(frames):
            flange = link_poses[index][renderer.flange_index]
            cameras = self._rig.at(flange)
            point = renderer.tcp_point(flange)
            before, after = grippers[index], grippers[index + 1]
            if not self._layer.closed and before < GRIPPER_ACTS <= after:
                fingers = flange if self._model.config.grasp_fit else None
                held, cleared = find_held_object(self._background, self._valid, cameras,
                                                 self._rig.on_flange, point, fingers,
                                                 float(gripper_to_finger(before)))
                if held is not None and held.grasped:
                    self._background = cleared
                    LOGGER.debug('holding an object of %.3f m', held.size)
                elif held is not None:
                    LOGGER.debug('a finger came down on an object: nothing held')
                self._layer.grasp(held)
            if self._layer.idle:
                continue
            released = self._layer.closed and after < GRIPPER_ACTS
            filled = np.where(self._valid[..., None], self._background, frame)
            holding = self._layer.held is not None and not released
            if geometry.reference_homography is not None and not holding:
                # a flange camera's background: used where the cube was, once it is let go
                static = reference_static_views(self._first, self._bare, geometry, index)
                seen = geometry.reference_static_valid[index] > 0.5
                flange_view = np.array(self._rig.on_flange)[:, None, None] & seen
                filled = np.where(flange_view[..., None], static, filled)
            surface = 0.0
            if released and self._layer.held is not None:  # it falls onto what is below
                surface = support_height(self._background, self._valid, cameras,
                                         self._rig.on_flange, point[:2],
                                         point[2] - self._layer.held.rest_height,
                                         self._layer.held.size)
            if self._layer.missed and not released:
                # nothing held: what is below the fingers stays (the memory) in fixed views
                below = geometry.carry_future[index] & ~arm[index] & self._valid & ~np.array(
                    self._rig.on_flange)[:, None, None]
                frame[below] = self._background[below]
            shown[index] = self._layer.draw(frame, filled, arm[index], cameras, point,
                                            released, geometry.shift[index], surface)
            if released:
                self._background[shown[index]] = frame[shown[index]]
                self._valid |= shown[index]
        self._layer.end_chunk()
        return shown

    def _follow_gripper(self, frames: np.ndarray, carry: np.ndarray,
                        grippers: np.ndarray) -> None:
        """Forget or take the memory under the grasp point where the gripper acts.

        Args:
            frames: [N, V, H, W, 3] the chunk's published frames.
            carry: [F >= N, V, H, W] the carry region of each future frame.
            grippers: [N + 1] gripper now and at the N frames (0 open .. 1 closed).

        """
        for index, frame in enumerate(frames):
            before, after = grippers[index], grippers[index + 1]
            region = carry[index]
            if before < GRIPPER_ACTS <= after:
                self._valid[region] = False
            elif after < GRIPPER_ACTS <= before:
                self._background[region] = frame[region]
                self._valid |= region
