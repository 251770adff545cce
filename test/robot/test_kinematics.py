"""ForwardKinematics and the euler helpers, against scipy, Franka's DH table and DROID."""

import math
import warnings

import numpy as np
import pytest
import pytorch_kinematics as pk
from scipy.spatial.transform import Rotation
import torch

from ctrl_world_ros.data.droid_annotation import load_droid_episode
from ctrl_world_ros.robot.description import DROID_RESET_POSE, RobotDescription
from ctrl_world_ros.robot.kinematics import ForwardKinematics, matrix_to_euler_xyz, wrap_angle

# Franka's published modified (Craig) DH parameters of joint1..7 and the flange.
DH_A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088, 0.0]
DH_D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0, 0.107]
DH_ALPHA = [0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2,
            math.pi / 2, 0.0]

# DROID's cartesian_position should be reproduced to float32 round-off of the URDF
# origins (pytorch-kinematics parses them in float32: about 1e-7); this is far inside
# the 1 mm / 1e-3 rad that downstream code relies on.
POSITION_TOL = 1e-5
ROTATION_TOL = 1e-5


@pytest.fixture(scope='module')
def fk():
    return ForwardKinematics(RobotDescription('panda'))


def _dh_flange(q):
    """Flange pose [4, 4] by Franka's DH table, in numpy (an independent reference)."""
    pose = np.eye(4)
    for a, d, alpha, theta in zip(DH_A, DH_D, DH_ALPHA, [*q, 0.0]):
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
        pose = pose @ np.array([[ct, -st, 0, a],
                                [st * ca, ct * ca, -sa, -d * sa],
                                [st * sa, ct * sa, ca, d * ca],
                                [0, 0, 0, 1]])
    return pose


def _random_joints(rng, *shape):
    description = RobotDescription('panda')
    return rng.uniform(description.position_lower, description.position_upper, (*shape, 7))


def _geodesic(r1, r2):
    """Rotation angle [...] (rad) between rotation matrices [..., 3, 3]."""
    relative = np.swapaxes(r1, -1, -2) @ r2
    return Rotation.from_matrix(relative.reshape(-1, 3, 3)).magnitude().reshape(r1.shape[:-2])


def _scipy_euler(matrices):
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', UserWarning)  # scipy's gimbal-lock warning
        return Rotation.from_matrix(matrices).as_euler('xyz')


def test_zero_pose(fk):
    pose = fk.flange_pose(torch.zeros(7, dtype=torch.float64))
    np.testing.assert_allclose(pose[:3].numpy(), [0.088, 0.0, 0.926], atol=1e-6)
    np.testing.assert_allclose(fk.flange_matrix(torch.zeros(7))[:3, :3].numpy(),
                               np.diag([1.0, -1.0, -1.0]), atol=1e-6)
    # roll of a half turn, in scipy's [-pi, pi) range
    np.testing.assert_allclose(pose[3:].numpy(), [-math.pi, 0.0, 0.0], atol=1e-6)


def test_matches_franka_dh_table(fk):
    q = _random_joints(np.random.default_rng(1), 64)
    matrices = fk.flange_matrix(torch.from_numpy(q)).numpy()
    for qi, matrix in zip(q, matrices):
        np.testing.assert_allclose(matrix, _dh_flange(qi), atol=1e-6)


def test_prefix_and_model_do_not_change_kinematics(fk):
    q = torch.from_numpy(_random_joints(np.random.default_rng(2), 16))
    expected = fk.flange_matrix(q)
    for description in (RobotDescription('fr3'), RobotDescription('panda', '')):
        torch.testing.assert_close(ForwardKinematics(description).flange_matrix(q), expected)


@pytest.mark.shared_data
def test_reproduces_droid_cartesian_position(fk, droid_train_episodes, droid_val_episodes):
    assert droid_train_episodes and droid_val_episodes
    steps = 0
    worst_position = worst_rotation = worst_angle = 0.0
    for path in [*droid_train_episodes, *droid_val_episodes]:
        episode = load_droid_episode(path)
        matrices = fk.flange_matrix(torch.from_numpy(episode.joint_position)).numpy()
        pose = fk.flange_pose_numpy(episode.joint_position)
        expected = episode.cartesian_position
        position_error = np.linalg.norm(matrices[:, :3, 3] - expected[:, :3], axis=-1)
        rotation_error = _geodesic(matrices[:, :3, :3],
                                   Rotation.from_euler('xyz', expected[:, 3:]).as_matrix())
        # Far from gimbal lock, so the euler angles themselves must agree too.
        assert np.all(np.abs(expected[:, 4]) < math.pi / 2 - 0.1), path
        angle_error = np.abs(wrap_angle(pose[:, 3:] - expected[:, 3:]))
        np.testing.assert_allclose(pose[:, :3], expected[:, :3], rtol=0, atol=POSITION_TOL)
        worst_position = max(worst_position, float(position_error.max()))
        worst_rotation = max(worst_rotation, float(rotation_error.max()))
        worst_angle = max(worst_angle, float(angle_error.max()))
        steps += len(expected)
    assert steps == sum(load_droid_episode(p).num_steps
                        for p in [*droid_train_episodes, *droid_val_episodes])
    assert worst_position < POSITION_TOL, f'position error {worst_position:.3g} m'
    assert worst_rotation < ROTATION_TOL, f'rotation error {worst_rotation:.3g} rad'
    assert worst_angle < ROTATION_TOL, f'euler angle error {worst_angle:.3g} rad'


@pytest.mark.parametrize('shape', [(), (5,), (3, 4), (2, 1, 3)])
def test_batching_shapes(fk, shape):
    q = torch.from_numpy(_random_joints(np.random.default_rng(3), *shape))
    pose = fk.flange_pose(q)
    matrix = fk.flange_matrix(q)
    assert pose.shape == (*shape, 6) and matrix.shape == (*shape, 4, 4)
    flat = fk.flange_pose(q.reshape(-1, 7))
    torch.testing.assert_close(pose.reshape(-1, 6), flat)
    single = torch.stack([fk.flange_pose(row) for row in q.reshape(-1, 7)])
    torch.testing.assert_close(flat, single)


def test_empty_batch(fk):
    assert fk.flange_pose(torch.zeros(0, 7)).shape == (0, 6)
    assert fk.flange_matrix(torch.zeros(2, 0, 7)).shape == (2, 0, 4, 4)


def test_results_follow_the_chain_dtype(fk):
    q32 = torch.from_numpy(_random_joints(np.random.default_rng(4), 8)).float()
    assert fk.flange_pose(q32).dtype == torch.float64
    fk32 = ForwardKinematics(RobotDescription('panda'), dtype=torch.float32)
    pose32 = fk32.flange_pose(q32)
    assert pose32.dtype == torch.float32 and fk32.dtype == torch.float32
    pose64 = fk.flange_pose(q32.double())
    np.testing.assert_allclose(pose32[:, :3].numpy(), pose64[:, :3].numpy(), atol=1e-5)
    angle_error = wrap_angle(pose32[:, 3:].double() - pose64[:, 3:])
    assert float(angle_error.abs().max()) < 1e-4


def test_numpy_convenience(fk):
    q = _random_joints(np.random.default_rng(5), 2, 3)
    pose = fk.flange_pose_numpy(q)
    assert isinstance(pose, np.ndarray) and pose.dtype == np.float64 and pose.shape == (2, 3, 6)
    np.testing.assert_array_equal(pose, fk.flange_pose(torch.from_numpy(q)).numpy())
    assert fk.flange_pose_numpy(DROID_RESET_POSE).shape == (6,)
    assert fk.flange_pose_numpy(list(DROID_RESET_POSE)).shape == (6,)


def test_differentiable(fk):
    q = torch.from_numpy(_random_joints(np.random.default_rng(6), 4)).requires_grad_()
    fk.flange_pose(q)[..., :3].sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all()
    assert float(q.grad[:, 0].abs().max()) > 0  # joint 1 moves the flange in x/y
    assert float(q.grad[:, 6].abs().max()) < 1e-9  # joint 7 spins about the flange axis


@pytest.mark.parametrize('q', [np.zeros(6), np.zeros((3, 8)), np.zeros(()), np.zeros((7, 1))])
def test_bad_shape_raises(fk, q):
    with pytest.raises(ValueError, match=r'shape \[\.\.\., 7\]'):
        fk.flange_pose(torch.from_numpy(q))
    with pytest.raises(ValueError, match=r'shape \[\.\.\., 7\]'):
        fk.flange_pose_numpy(q)


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_raises(fk, bad):
    q = np.zeros((2, 7))
    q[1, 3] = bad
    with pytest.raises(ValueError, match='NaN or Inf'):
        fk.flange_matrix(torch.from_numpy(q))
    with pytest.raises(ValueError, match='NaN or Inf'):
        fk.flange_pose_numpy(q)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match='dtype'):
        ForwardKinematics(dtype=torch.int64)
    with pytest.raises(ValueError, match='RobotDescription'):
        ForwardKinematics('panda')


def test_chain_is_built_once(fk, monkeypatch):
    def rebuild(*args, **kwargs):
        raise AssertionError('the chain was rebuilt after construction')

    monkeypatch.setattr(pk, 'build_serial_chain_from_urdf', rebuild)
    monkeypatch.setattr(pk, 'build_chain_from_urdf', rebuild)
    assert fk.flange_pose(torch.zeros(3, 7)).shape == (3, 6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason='no CUDA device')
def test_cuda_matches_cpu(fk):
    q = torch.from_numpy(_random_joints(np.random.default_rng(8), 256))
    gpu = ForwardKinematics(RobotDescription('panda'), device='cuda')
    pose = gpu.flange_pose(q)
    assert pose.device.type == 'cuda'
    torch.testing.assert_close(pose.cpu(), fk.flange_pose(q))


def test_euler_matches_scipy_on_random_rotations():
    rotations = Rotation.random(5000, np.random.default_rng(9))
    angles = matrix_to_euler_xyz(torch.from_numpy(rotations.as_matrix())).numpy()
    expected = rotations.as_euler('xyz')
    np.testing.assert_allclose(wrap_angle(angles - expected), 0.0, atol=1e-12)
    assert np.all(angles[:, [0, 2]] >= -math.pi) and np.all(angles[:, [0, 2]] < math.pi)
    assert np.all(np.abs(angles[:, 1]) <= math.pi / 2)


def test_euler_batched_and_float32():
    rotations = Rotation.random(24, np.random.default_rng(10))
    matrices = torch.from_numpy(rotations.as_matrix()).reshape(2, 3, 4, 3, 3)
    angles = matrix_to_euler_xyz(matrices)
    assert angles.shape == (2, 3, 4, 3)
    angles32 = matrix_to_euler_xyz(matrices.float())
    assert angles32.dtype == torch.float32
    error = wrap_angle(angles32.double() - angles)
    assert float(error.abs().max()) < 1e-4


@pytest.mark.parametrize('pitch', [math.pi / 2, -math.pi / 2])
@pytest.mark.parametrize('offset', [0.0, 1e-12, 1e-9, 5e-8, 2e-7, 1e-6, 1e-4])
def test_euler_near_gimbal_lock(pitch, offset):
    rng = np.random.default_rng(11)
    euler = np.stack([rng.uniform(-math.pi, math.pi, 100),
                      np.full(100, pitch - math.copysign(offset, pitch)),
                      rng.uniform(-math.pi, math.pi, 100)], axis=-1)
    matrices = Rotation.from_euler('xyz', euler).as_matrix()
    angles = matrix_to_euler_xyz(torch.from_numpy(matrices)).numpy()
    # The same angles as scipy, including its choice of third angle = 0 at the lock ...
    np.testing.assert_allclose(wrap_angle(angles - _scipy_euler(matrices)), 0.0, atol=1e-9)
    if offset < 1e-7:
        np.testing.assert_array_equal(angles[:, 2], 0.0)
    # ... and the same rotation, up to the lock tolerance (1e-7 rad) that scipy accepts.
    rebuilt = Rotation.from_euler('xyz', angles).as_matrix()
    assert float(_geodesic(rebuilt, matrices).max()) < 1e-6


def test_euler_bad_input_raises():
    with pytest.raises(ValueError, match=r'\[\.\.\., 3, 3\]'):
        matrix_to_euler_xyz(torch.zeros(4, 3))
    with pytest.raises(ValueError, match='floating'):
        matrix_to_euler_xyz(torch.zeros(3, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match='floating'):
        matrix_to_euler_xyz(np.eye(3))


def test_wrap_angle():
    values = np.array([0.0, math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 2 * math.pi, 1.0,
                       -1.0, 7.0, -7.0])
    expected = np.array([0.0, math.pi, math.pi, math.pi, math.pi, 0.0, 1.0, -1.0,
                         7.0 - 2 * math.pi, -7.0 + 2 * math.pi])
    np.testing.assert_allclose(wrap_angle(values), expected, atol=1e-12)
    wrapped = wrap_angle(torch.from_numpy(values))
    assert isinstance(wrapped, torch.Tensor)
    np.testing.assert_allclose(wrapped.numpy(), expected, atol=1e-12)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    x = np.random.default_rng(12).uniform(-50, 50, 1000)
    y = wrap_angle(x)
    assert np.all(y > -math.pi) and np.all(y <= math.pi)
    np.testing.assert_allclose(np.cos(y), np.cos(x), atol=1e-12)
    np.testing.assert_allclose(np.sin(y), np.sin(x), atol=1e-12)
