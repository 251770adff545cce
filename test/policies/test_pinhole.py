"""Pinhole geometry: projection, back-projection, triangulation, the hand-eye calibration."""

import mujoco
import numpy as np
import pytest

from ctrl_world_ros.policies.base import PolicyObservation
from ctrl_world_ros.policies.perception import Perception
from ctrl_world_ros.policies.pinhole import (
    backproject_to_plane, HandEyeCalibration, pixel_rays, triangulate)
from ctrl_world_ros.robot.camera import project_points
from ctrl_world_ros.sim.cameras import CameraIntrinsics, project
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv


@pytest.fixture(scope='module')
def env():
    with DroidSimEnv(DroidSimConfig(render=False)) as sim:
        yield sim


def test_projection_backprojection_and_triangulation(env):
    env.reset(seed=3)
    calibration = env.calibration()
    points = np.array([[0.5, 0.1, 0.02], [0.62, -0.2, 0.0], [0.45, 0.0, 0.12]])
    for view, cal in calibration.items():
        uv, depth = project_points(cal, points)
        intrinsics = CameraIntrinsics(cal.width, cal.height, cal.fx, cal.fy, cal.cx, cal.cy)
        np.testing.assert_allclose(uv, project(points, intrinsics, cal.pose)[:, :2], atol=1e-9)
        assert np.all(depth > 0)
        for point, pixel in zip(points, uv):
            np.testing.assert_allclose(backproject_to_plane(cal, pixel, point[2]), point,
                                       atol=1e-9)
    origins, directions = [], []
    for cal in calibration.values():
        uv, _ = project_points(cal, points[2])
        origin, direction = pixel_rays(cal, uv)
        origins.append(origin)
        directions.append(direction)
    point, residual = triangulate(origins, directions)
    np.testing.assert_allclose(point, points[2], atol=1e-9)
    assert residual < 1e-9
    with pytest.raises(ValueError, match='parallel'):
        triangulate([np.zeros(3), np.ones(3)], [np.array([1.0, 0, 0])] * 2)
    # A ray that never comes down to the plane gives NaN.
    cal = calibration['exterior_1']
    assert np.isnan(backproject_to_plane(cal, np.array([cal.cx, -1e4]), 0.0)).all()


def test_hand_eye_calibration_matches_the_wrist_camera(env):
    env.reset(seed=1)
    for _ in range(6):
        env.step(np.r_[np.array([0.3, -0.2, 0.2, 0.3, -0.4, 0.3, 0.5]), 0.0])
    mujoco.mj_forward(env.model, env.data)  # camera poses of the current joints
    perception = Perception()
    observation = PolicyObservation(images=env.render(), joint_position=env.joint_position(),
                                    gripper_position=0.0)
    calibration = perception.wrist_calibration(observation)
    np.testing.assert_allclose(calibration.pose, env.camera_pose('wrist'), atol=1e-6)
    intrinsics = env.intrinsics('wrist')
    assert calibration.fx == pytest.approx(intrinsics.fx)
    assert calibration.cx == pytest.approx(intrinsics.cx)
    with pytest.raises(ValueError, match='tilt_deg'):
        HandEyeCalibration(tilt_deg=100.0)
