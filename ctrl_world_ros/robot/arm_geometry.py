"""The arm as the cameras see it: capsules around its links, rasterised from FK and calibration.

Everything a calibrated rig knows about where its own body appears in an image: the URDF
collision shapes as capsules fixed to the links (plus the hand, fingers and wrist-camera
mount), projected with a view's :class:`~ctrl_world_ros.robot.camera.CameraCalibration`.
Plain numpy + OpenCV; no simulator state.
"""

from dataclasses import dataclass
from typing import Mapping, Sequence, Tuple

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ctrl_world_ros.robot.camera import CameraCalibration, project_points
from ctrl_world_ros.robot.description import RobotDescription, TCP_OFFSET
from ctrl_world_ros.robot.urdf_parser import parse_urdf


@dataclass(frozen=True)
class Capsule:
    """A segment with a radius, fixed to a link: start and end in the link frame, m."""

    link: str
    start: Tuple[float, float, float]
    end: Tuple[float, float, float]
    radius: float


def arm_capsules(description: RobotDescription = RobotDescription(),
                 tcp_offset: float = TCP_OFFSET) -> Tuple[Capsule, ...]:
    """Capsules covering the URDF collision shapes of the arm, hand and fingers (link frames)."""
    shapes, _ = parse_urdf(description.urdf())
    flange = description.flange_link
    capsules = []
    for link, link_shapes in shapes.items():
        if link in (description.hand_link, f'{description.joint_prefix}left_finger',
                    f'{description.joint_prefix}right_finger'):
            continue
        for shape in link_shapes:
            rotation = Rotation.from_euler('xyz', shape.rpy).as_matrix()
            if shape.kind == 'cylinder':
                axis = rotation[:, 2] * shape.size[1]
                radius = shape.size[0]
            else:
                axis = np.zeros(3)
                radius = float(np.linalg.norm(shape.size))
            centre = np.asarray(shape.xyz)
            capsules.append(Capsule(link, tuple(centre - axis), tuple(centre + axis),
                                    float(radius)))
    # Hand, open fingers and the wrist camera mount, fixed to the flange.
    offset = float(tcp_offset)
    capsules.append(Capsule(flange, (0.0, 0.0, 0.0), (0.0, 0.0, offset + 0.02), 0.055))
    capsules.append(Capsule(flange, (-0.105, 0.0, 0.06), (-0.105, 0.0, 0.08), 0.05))
    return tuple(capsules)


def robot_mask(calibration: CameraCalibration, links: Mapping[str, np.ndarray],
               capsules: Sequence[Capsule], margin: float = 1.3,
               margin_pixels: float = 1.0) -> np.ndarray:
    """Bool mask [H, W] of the pixels the arm's capsules cover in one view.

    Args:
        calibration: the view's calibration (at the image size).
        links: link name -> pose [4, 4] in the base frame (forward kinematics).
        capsules: the arm's capsules (link frame).
        margin: radius scale (covers blur and kinematic error).
        margin_pixels: extra radius, pixels.

    """
    mask = np.zeros((calibration.height, calibration.width), dtype=np.uint8)
    for capsule in capsules:
        pose = links.get(capsule.link)
        if pose is not None:
            _draw_capsule(mask, capsule, pose, calibration, margin, margin_pixels)
    return mask.astype(bool)


CARRY_LINK = 'carry'
"""Pseudo link of :meth:`ArmRenderer.carry_capsule`: where a held object can be."""


class ArmRenderer:
    """Rasterises the arm's links into per-link bit masks from joints and calibration.

    Bit ``i`` of a pixel is set when capsule(s) of link ``links[i]`` cover it; the last
    bit is the carry region (a capsule below the fingers where a held or pushed object
    sits), which moves with the flange but is not part of the arm.

    Args:
        description: the arm (URDF, link names).
        tcp_offset: grasp point distance from the flange along z, m.
        margin: radius scale of the capsules (covers kinematic and calibration error).
        margin_pixels: extra radius, pixels.
        carry_radius: radius of the carry capsule, m.

    """

    def __init__(self, description: RobotDescription = RobotDescription(),
                 tcp_offset: float = TCP_OFFSET, margin: float = 1.3,
                 margin_pixels: float = 1.0, carry_radius: float = 0.05) -> None:
        """Build the kinematic chain and the capsules once."""
        import pytorch_kinematics as pk
        import torch

        if not 1.0 <= float(margin) <= 3.0:
            raise ValueError(f'margin must be in [1, 3], got {margin!r}')
        if not 0.0 <= float(carry_radius) <= 0.2:
            raise ValueError(f'carry_radius must be in [0, 0.2] m, got {carry_radius!r}')
        self._description = description
        self._torch = torch
        chain = pk.build_serial_chain_from_urdf(
            description.urdf().encode('utf-8'), description.flange_link,
            description.base_link)
        self._chain = chain.to(dtype=torch.float64)
        self._tcp_offset = float(tcp_offset)
        self._margin = float(margin)
        self._margin_pixels = float(margin_pixels)
        capsules = list(arm_capsules(description, tcp_offset))
        offset = self._tcp_offset
        capsules.append(Capsule(CARRY_LINK, (0.0, 0.0, offset - 0.02), (0.0, 0.0, offset + 0.05),
                                float(carry_radius) / self._margin))
        self._capsules = tuple(capsules)
        names = []
        for capsule in capsules:
            if capsule.link not in names and capsule.link != CARRY_LINK:
                names.append(capsule.link)
        self._links = tuple(names) + (CARRY_LINK,)
        self._by_link = tuple(tuple(c for c in capsules if c.link == name)
                              for name in self._links)
        if len(self._links) > 16:
            raise ValueError(f'{len(self._links)} links do not fit a 16-bit mask')
        self._points = tuple(_capsule_points(capsules) for capsules in self._by_link)
        # Every capsule's end points [C, 2, 3] (link frame) and its bit, in drawing order.
        self._ends = np.array([(c.start, c.end) for group in self._by_link for c in group],
                              np.float64)
        self._end_link = np.array([index for index, group in enumerate(self._by_link)
                                   for _ in group])

    @property
    def links(self) -> Tuple[str, ...]:
        """Return the link of each bit (the last is :data:`CARRY_LINK`)."""
        return self._links

    @property
    def carry_bit(self) -> int:
        """Return the bit value of the carry region."""
        return 1 << (len(self._links) - 1)

    @property
    def flange_index(self) -> int:
        """Return the index of the flange link in :attr:`links`."""
        return self._links.index(self._description.flange_link)

    @property
    def flange_bits(self) -> int:
        """Return the bits that move with the flange (hand, fingers, camera mount, carry)."""
        return (1 << self._links.index(self._description.flange_link)) | self.carry_bit

    def link_poses(self, joints: np.ndarray) -> np.ndarray:
        """Return the pose [N, L, 4, 4] of every bit's link at joints [N, 7] (rad), base frame.

        The carry pseudo link has the flange's pose.
        """
        q = self._torch.as_tensor(np.array(joints, dtype=np.float64).reshape(-1, 7))
        frames = self._chain.forward_kinematics(q, end_only=False)
        flange = self._description.flange_link
        poses = [frames[flange if name == CARRY_LINK else name].get_matrix().numpy()
                 for name in self._links]
        return np.stack(poses, axis=1)

    def render(self, poses: np.ndarray, calibration: CameraCalibration) -> np.ndarray:
        """Return the uint16 bit mask [H, W] of the links at ``poses`` [L, 4, 4] in one view."""
        bits = np.zeros((calibration.height, calibration.width), dtype=np.uint16)
        scratch = np.zeros_like(bits, dtype=np.uint8)
        rotations, origins = poses[self._end_link, :3, :3], poses[self._end_link, :3, 3]
        uv, depth = project_points(calibration, np.einsum('cek,cjk->cej', self._ends,
                                                          rotations) + origins[:, None])
        row = 0
        for index, capsules in enumerate(self._by_link):
            drawn = False
            for capsule in capsules:
                drawn |= _draw_projected(scratch, uv[row], depth[row], capsule.radius,
                                         calibration, self._margin, self._margin_pixels)
                row += 1
            if drawn:
                np.bitwise_or(bits, scratch.astype(np.uint16) << index, out=bits)
                scratch[...] = 0
        return bits

    def link_points(self, index: int) -> np.ndarray:
        """Return sample points [N, 3] of bit ``index``'s capsules in its link frame, m.

        Each capsule's end points and the points a radius away from them along the link
        frame's axes: enough to fit how the link's image moves (:meth:`link_motion`).
        """
        return self._points[index].copy()

    def link_motion(self, index: int, before: np.ndarray, after: np.ndarray,
                    camera_before: CameraCalibration,
                    camera_after: CameraCalibration) -> np.ndarray:
        """Return A [2, 3]: the affine map from bit ``index``'s pixels after a move to before.

        ``before`` and ``after`` are the link's poses [4, 4]; the map is the least-squares
        fit over :meth:`link_points` projected at both poses (the link's image motion,
        inverted, for sampling the earlier image at the later pixels). Links behind a
        camera give the identity.
        """
        local = self._points[index]
        uv_before, depth_before = project_points(
            camera_before, local @ before[:3, :3].T + before[:3, 3])
        uv_after, depth_after = project_points(
            camera_after, local @ after[:3, :3].T + after[:3, 3])
        if np.any(depth_before <= 0.02) or np.any(depth_after <= 0.02):
            return np.eye(2, 3)
        design = np.concatenate([uv_after, np.ones((len(uv_after), 1))], axis=1)
        solution, *_ = np.linalg.lstsq(design, uv_before, rcond=None)
        return solution.T

    def link_motions(self, indices: Sequence[int], before: np.ndarray, after: np.ndarray,
                     camera_before: CameraCalibration,
                     camera_after: CameraCalibration) -> np.ndarray:
        """Return [N, 2, 3]: :meth:`link_motion` of each bit in ``indices`` at once.

        ``before`` and ``after`` are the poses [L, 4, 4] of every bit's link. The points of
        all the links are projected together and the N least-squares fits solved as one
        batch (pseudo-inverses), so this costs about one :meth:`link_motion`.
        """
        indices = [int(index) for index in indices]
        if not indices:
            return np.zeros((0, 2, 3))
        counts = [len(self._points[index]) for index in indices]
        local = np.zeros((len(indices), max(counts), 3))
        used = np.zeros(local.shape[:2], bool)
        for row, (index, count) in enumerate(zip(indices, counts)):
            local[row, :count] = self._points[index]
            used[row, :count] = True
        rotations, origins = before[indices, :3, :3], before[indices, :3, 3]
        uv_before, depth_before = project_points(
            camera_before, np.einsum('npk,njk->npj', local, rotations) + origins[:, None])
        rotations, origins = after[indices, :3, :3], after[indices, :3, 3]
        uv_after, depth_after = project_points(
            camera_after, np.einsum('npk,njk->npj', local, rotations) + origins[:, None])
        behind = np.any(used & ((depth_before <= 0.02) | (depth_after <= 0.02)), axis=1)
        design = np.concatenate([uv_after, np.ones(uv_after.shape[:2] + (1,))], axis=2)
        design = np.where(used[..., None] & ~behind[:, None, None], design, 0.0)
        target = np.where(used[..., None] & ~behind[:, None, None], uv_before, 0.0)
        motions = np.swapaxes(np.linalg.pinv(design) @ target, 1, 2)
        motions[behind] = np.eye(2, 3)
        return motions

    def moved_bits(self, before: np.ndarray, after: np.ndarray, gripper_before: float,
                   gripper_after: float, tolerance: float = 5e-4) -> int:
        """Return the bits of the links that move between two poses [L, 4, 4].

        A link moved when a point 10 cm from its origin moves more than ``tolerance`` m;
        the hand's bits count as moved when the gripper changes by more than 0.01.
        """
        change = np.abs(before[:, :3, 3] - after[:, :3, 3]).max(axis=1) + 0.1 * np.abs(
            before[:, :3, :3] - after[:, :3, :3]).max(axis=(1, 2))
        bits = 0
        for index, moved in enumerate(change > tolerance):
            if moved:
                bits |= 1 << index
        if abs(float(gripper_after) - float(gripper_before)) > 0.01:
            bits |= self.flange_bits
        if bits & (1 << self._links.index(self._description.flange_link)):
            bits |= self.carry_bit
        return bits

    def tcp_point(self, flange: np.ndarray) -> np.ndarray:
        """Return the grasp point [3] in the base frame with the flange at ``flange`` [4, 4], m."""
        flange = np.asarray(flange, dtype=np.float64)
        return flange[:3, 3] + self._tcp_offset * flange[:3, 2]

    def tcp_pixel(self, flange: np.ndarray, calibration: CameraCalibration) -> np.ndarray:
        """Return the pixel (u, v) [2] of the grasp point with the flange at ``flange`` [4, 4]."""
        uv, _ = project_points(calibration, self.tcp_point(flange))
        return uv


def _capsule_points(capsules: Sequence[Capsule]) -> np.ndarray:
    """Return [N, 3]: each capsule's end points and the points a radius off them on each axis."""
    points = []
    for capsule in capsules:
        for end in (capsule.start, capsule.end):
            end = np.asarray(end, np.float64)
            points.append(end)
            for axis in np.eye(3):
                points.extend((end + capsule.radius * axis, end - capsule.radius * axis))
    return np.array(points)


def _draw_capsule(image: np.ndarray, capsule: Capsule, pose: np.ndarray,
                  calibration: CameraCalibration, margin: float, margin_pixels: float) -> bool:
    """Draw one capsule filled with 1 into ``image`` [H, W] uint8; False when not drawn."""
    ends = np.array([capsule.start, capsule.end]) @ pose[:3, :3].T + pose[:3, 3]
    uv, depth = project_points(calibration, ends)
    return _draw_projected(image, uv, depth, capsule.radius, calibration, margin,
                           margin_pixels)


def _draw_projected(image: np.ndarray, uv: np.ndarray, depth: np.ndarray, radius: float,
                    calibration: CameraCalibration, margin: float,
                    margin_pixels: float) -> bool:
    """Draw a capsule of ``radius`` (m) with projected ends uv [2, 2] at depths [2] (m)."""
    if np.any(depth <= 0.02) or not np.all(np.isfinite(uv)) or np.any(np.abs(uv) > 1e5):
        return False
    radius = radius * margin * calibration.fx / float(np.min(depth))
    thickness = max(1, int(round(2 * radius + 2 * margin_pixels)))
    points = [tuple(int(round(c)) for c in point) for point in uv]
    cv2.line(image, points[0], points[1], 1, thickness)
    for point in points:
        cv2.circle(image, point, thickness // 2, 1, -1)
    return True
