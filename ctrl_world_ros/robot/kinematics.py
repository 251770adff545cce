"""Forward kinematics of the DROID arm in torch (batched, CPU or GPU).

DROID's ``cartesian_position`` is the pose of the flange (``<prefix>link8``) in the
base frame (``<prefix>link0``): xyz in metres followed by euler angles in scipy's
``'xyz'`` convention (extrinsic rotations about x, then y, then z), radians.
:func:`matrix_to_euler_xyz` reproduces scipy's conversion in torch, angle ranges and
gimbal-lock handling included.
"""

import math
from typing import Union

import numpy as np
import torch

from ctrl_world_ros.robot.description import ARM_DOF, RobotDescription

_GIMBAL_EPS = 1e-7
"""Tolerance of scipy's gimbal-lock test, rad (the same in every dtype, as in scipy)."""

ArrayOrTensor = Union[float, np.ndarray, torch.Tensor]


def wrap_angle(x: ArrayOrTensor) -> ArrayOrTensor:
    """Wrap angles (rad) to (-pi, pi]; tensors stay tensors, arrays and floats stay numpy."""
    if isinstance(x, torch.Tensor):
        return math.pi - torch.remainder(math.pi - x, 2 * math.pi)
    return math.pi - np.remainder(math.pi - np.asarray(x, dtype=np.float64), 2 * math.pi)


def _matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """Convert rotation matrices [..., 3, 3] to unit quaternions [..., 4] (x, y, z, w).

    The same branch choice as scipy's ``Rotation.from_matrix`` (largest of the diagonal
    and the trace). The matrices are assumed orthonormal (scipy would orthogonalise).
    """
    m = matrix
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = torch.stack([
        torch.stack([1 - trace + 2 * m[..., 0, 0], m[..., 1, 0] + m[..., 0, 1],
                     m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] - m[..., 1, 2]], dim=-1),
        torch.stack([m[..., 0, 1] + m[..., 1, 0], 1 - trace + 2 * m[..., 1, 1],
                     m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0]], dim=-1),
        torch.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                     1 - trace + 2 * m[..., 2, 2], m[..., 1, 0] - m[..., 0, 1]], dim=-1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1], 1 + trace], dim=-1),
    ], dim=-2)
    decision = torch.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], trace], dim=-1)
    choice = torch.argmax(decision, dim=-1)
    index = choice[..., None, None].expand(*choice.shape, 1, 4)
    quat = torch.take_along_dim(candidates, index, dim=-2).squeeze(-2)
    return quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)


def matrix_to_euler_xyz(matrix: torch.Tensor) -> torch.Tensor:
    """Convert rotation matrices [..., 3, 3] to euler angles [..., 3], rad, scipy 'xyz'.

    Equals ``Rotation.from_matrix(matrix).as_euler('xyz')``: extrinsic x-y-z angles,
    the first and third in [-pi, pi), the second in [-pi/2, pi/2]. At gimbal lock (second
    angle within 1e-7 rad of +-pi/2) only the sum or difference of the other two is
    defined; like scipy, the third angle is then set to 0 (without scipy's warning).
    Runs on the device and in the dtype of ``matrix``.

    Raises:
        ValueError: ``matrix`` is not a floating tensor of shape [..., 3, 3].

    """
    if not isinstance(matrix, torch.Tensor) or not matrix.is_floating_point():
        raise ValueError(f'expected a floating-point torch.Tensor [..., 3, 3], got '
                         f'{type(matrix).__name__} {getattr(matrix, "dtype", "")}'.rstrip())
    if matrix.ndim < 2 or tuple(matrix.shape[-2:]) != (3, 3):
        raise ValueError(f'expected rotation matrices of shape [..., 3, 3], got shape '
                         f'{list(matrix.shape)}')
    qx, qy, qz, qw = _matrix_to_quaternion(matrix).unbind(dim=-1)
    # scipy's quaternion-to-euler method (Bernardes and Viollet 2022) for the
    # extrinsic sequence x, y, z (a Tait-Bryan sequence with sign +1).
    a, b, c, d = qw - qy, qx + qz, qy + qw, qz - qx
    half_sum = torch.atan2(b, a)
    half_diff = torch.atan2(d, c)
    theta = 2 * torch.atan2(torch.hypot(c, d), torch.hypot(a, b))
    lock_zero = torch.abs(theta) <= _GIMBAL_EPS
    lock_pi = torch.abs(theta - math.pi) <= _GIMBAL_EPS
    regular = ~(lock_zero | lock_pi)
    first = torch.where(regular, half_sum - half_diff,
                        torch.where(lock_zero, 2 * half_sum, -2 * half_diff))
    third = torch.where(regular, half_sum + half_diff, torch.zeros_like(half_sum))
    angles = torch.stack([first, theta - math.pi / 2, third], dim=-1)
    return torch.remainder(angles + math.pi, 2 * math.pi) - math.pi


class ForwardKinematics:
    """Flange pose of the DROID arm from joint positions, batched over leading dims.

    The kinematic chain is built once from :meth:`RobotDescription.urdf` with
    pytorch-kinematics and kept on ``device`` in ``dtype``; inputs are moved and cast
    to them, and results come back on ``device`` in ``dtype``. Differentiable.
    pytorch-kinematics parses URDF origins in float32, so even in float64 the pose is
    exact to about 1e-7 m and rad (DROID's own poses are matched to that).

    Args:
        description: the arm (its prefix names the chain's links; limits are unused).
        device: torch device of the chain and of the results.
        dtype: floating dtype of the chain and of the results.

    """

    def __init__(self, description: RobotDescription = RobotDescription(),
                 device: Union[str, torch.device] = 'cpu',
                 dtype: torch.dtype = torch.float64) -> None:
        """Build the kinematic chain once, on ``device`` in ``dtype``."""
        # pytorch_kinematics loads MuJoCo (for its MJCF reader) when it is installed:
        # imported here so that importing this module (the policies, their evaluation)
        # does not load the simulator's optional dependency.
        import pytorch_kinematics as pk

        if not isinstance(description, RobotDescription):
            raise ValueError(f'description must be a RobotDescription, got {description!r}')
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f'dtype must be a floating torch.dtype, got {dtype!r}')
        self._description = description
        self._device = torch.device(device)
        self._dtype = dtype
        chain = pk.build_serial_chain_from_urdf(
            description.urdf().encode('utf-8'), description.flange_link,
            description.base_link)
        self._chain = chain.to(dtype=dtype, device=self._device)
        names = tuple(self._chain.get_joint_parameter_names())
        if names != description.joint_names:
            raise RuntimeError(f'URDF chain joints {names} differ from '
                               f'{description.joint_names}')

    @property
    def description(self) -> RobotDescription:
        """Return the arm description the chain was built from."""
        return self._description

    @property
    def device(self) -> torch.device:
        """Return the device of the chain and of the results."""
        return self._device

    @property
    def dtype(self) -> torch.dtype:
        """Return the floating dtype of the chain and of the results."""
        return self._dtype

    def _joint_tensor(self, q: Union[torch.Tensor, np.ndarray]) -> torch.Tensor:
        if not isinstance(q, torch.Tensor):
            q = torch.as_tensor(np.asarray(q, dtype=np.float64))
        if q.ndim == 0 or q.shape[-1] != ARM_DOF:
            raise ValueError(f'expected joint positions of shape [..., {ARM_DOF}] (rad), got '
                             f'shape {list(q.shape)}')
        if q.is_complex() or q.dtype == torch.bool:
            raise ValueError(f'expected real joint positions, got dtype {q.dtype}')
        q = q.to(device=self._device, dtype=self._dtype)
        if not bool(torch.isfinite(q).all()):
            raise ValueError('joint positions hold NaN or Inf')
        return q

    def flange_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """Flange pose [..., 4, 4] (homogeneous, m) from joint positions q [..., 7], rad.

        Raises:
            ValueError: q's last dimension is not 7, or q holds NaN or Inf.

        """
        q = self._joint_tensor(q)
        batch = q.shape[:-1]
        flat = q.reshape(-1, ARM_DOF)
        if flat.shape[0] == 0:
            return torch.empty(*batch, 4, 4, device=self._device, dtype=self._dtype)
        matrix = self._chain.forward_kinematics(flat).get_matrix()
        return matrix.reshape(*batch, 4, 4)

    def flange_pose(self, q: torch.Tensor) -> torch.Tensor:
        """Flange pose [..., 6] (xyz m, scipy euler 'xyz' rad) from q [..., 7], rad.

        This is DROID's ``cartesian_position``.

        Raises:
            ValueError: q's last dimension is not 7, or q holds NaN or Inf.

        """
        matrix = self.flange_matrix(q)
        return torch.cat([matrix[..., :3, 3], matrix_to_euler_xyz(matrix[..., :3, :3])],
                         dim=-1)

    def flange_pose_numpy(self, q: np.ndarray) -> np.ndarray:
        """Flange pose [..., 6] (xyz m, euler 'xyz' rad, float64) from q [..., 7], rad.

        Raises:
            ValueError: q's last dimension is not 7, or q holds NaN or Inf.

        """
        pose = self.flange_pose(torch.from_numpy(np.array(q, dtype=np.float64)))
        return pose.detach().cpu().numpy().astype(np.float64)
