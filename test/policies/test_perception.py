"""Perception from images and calibration: the arm's mask and fused estimates.

Estimates are checked on frames rendered by the simulator (truth from the simulator state,
read in the tests only) at the rendered 192x320 and at the world model's 64x96.
"""

import math

import cv2
import mujoco
import numpy as np
import pytest

from ctrl_world_ros.policies.base import PolicyObservation
from ctrl_world_ros.policies.perception import Perception, PerceptionConfig
from ctrl_world_ros.robot.arm_geometry import arm_capsules, robot_mask
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS

SIZES = ((192, 320), (64, 96))


@pytest.fixture(scope='module')
def env():
    with DroidSimEnv(DroidSimConfig(render=False)) as sim:
        yield sim


@pytest.fixture(scope='module')
def perception():
    return Perception()


def _observation(env, images, size=None, joints=None):
    if size is not None:
        images = {view: cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA)
                  for view, image in images.items()}
    return PolicyObservation(
        images=images, joint_position=env.joint_position() if joints is None else joints,
        gripper_position=0.0, instruction=env.episode.instruction,
        calibration=env.calibration())


def _truth(env) -> dict:
    """Object name ('red', 'bowl', ...) -> true position [3] (the region: its centre)."""
    state = env.state()
    truth = {}
    for placement in env.episode.placements:
        key = placement.name.split('_')[0] if 'block' in placement.name else placement.name
        truth[key] = state.objects[placement.name][:3].copy()
    if env.episode.region_center is not None:
        truth['region'] = np.array([*env.episode.region_center, 0.0])
    return truth


def test_perception_config_validation():
    with pytest.raises(ValueError, match='max_ray_distance'):
        PerceptionConfig(max_ray_distance=0.0)
    with pytest.raises(ValueError, match='candidates'):
        PerceptionConfig(candidates=0)


# -- the arm in the images ------------------------------------------------------


def test_robot_mask_covers_the_arm(env, perception):
    env.reset(task='pick_place', seed=2)
    for _ in range(10):
        env.step(np.r_[np.array([0.4, 0.3, 0.0, 0.3, 0.0, -0.2, 0.0]), 0.0])
    renderer = mujoco.Renderer(env.model, env.config.image_height, env.config.image_width)
    renderer.enable_segmentation_rendering()
    robot_bodies = {b for b in range(env.model.nbody)
                    if (mujoco.mj_id2name(env.model, mujoco.mjtObj.mjOBJ_BODY, b) or ''
                        ).startswith(env.description.joint_prefix)}
    links = perception.kinematics.link_matrices(env.joint_position())
    capsules = arm_capsules(perception.kinematics.description, perception.kinematics.tcp_offset)
    try:
        for view, calibration in env.calibration().items():
            renderer.update_scene(env.data, camera=view)
            geoms = renderer.render()[..., 0]
            valid = geoms >= 0
            body = np.where(valid, env.model.geom_bodyid[np.clip(geoms, 0, None)], -1)
            arm = np.isin(body, list(robot_bodies))
            mask = robot_mask(calibration, links, capsules)
            assert arm.sum() > 500
            assert (mask & arm).sum() / arm.sum() > 0.97, view
            assert mask.mean() < 2.5 * arm.mean()
    finally:
        renderer.close()


# -- fused estimates on rendered frames -------------------------------------------------


@pytest.mark.parametrize('size', SIZES)
def test_object_positions_from_two_views(env, perception, size):
    errors = {'block': [], 'bowl': [], 'towel': [], 'region': []}
    heights = []
    for task, seed in (('pick_place', 0), ('stack', 1), ('place_on_towel', 2),
                       ('push_to_region', 3), ('pick_place', 4)):
        env.reset(task=task, seed=seed)
        observation = _observation(env, env.render(), size)
        truth = _truth(env)
        estimates = perception.locate_many(observation, list(truth))
        for name, position in truth.items():
            estimate = estimates[name]
            assert estimate is not None, (task, seed, name)
            kind = name if name in errors else 'block'
            errors[kind].append(float(np.linalg.norm(estimate.position[:2] - position[:2])))
            if kind == 'block':
                assert len(estimate.views) == 2 and estimate.confidence > 0.6
                heights.append(estimate.triangulated[2] - position[2])
    assert max(errors['block']) < 0.02 and np.median(errors['block']) < 0.006, errors
    for kind in ('bowl', 'towel', 'region'):
        assert max(errors[kind]) < 0.02, (kind, errors[kind])
    assert np.max(np.abs(heights)) < 0.012


@pytest.mark.parametrize('size', SIZES)
def test_footprints_of_towel_and_marker(env, perception, size):
    for task, name, expected in (('place_on_towel', 'towel', (0.20, 0.15)),
                                 ('push_to_region', 'region', (0.12, 0.12))):
        env.reset(task=task, seed=5)
        observation = _observation(env, env.render(), size)
        footprint = perception.footprint(observation, name)
        assert footprint is not None
        truth = _truth(env)[name]
        assert math.hypot(footprint.center[0] - truth[0], footprint.center[1] - truth[1]) < 0.015
        # A pixel of the 64x96 views spans about 2 cm of table.
        tolerance = 0.03 if size[0] > 100 else 0.05
        assert sorted(footprint.size) == pytest.approx(sorted(expected), abs=tolerance)
        assert footprint.contains(truth[:2]) and not footprint.contains(truth[:2] + 0.3)


def test_a_missing_object_is_none(env, perception):
    env.reset(task='stack', seed=0)
    observation = _observation(env, env.render())
    assert perception.locate(observation, 'bowl') is None
    assert perception.footprint(observation, 'towel') is None


@pytest.mark.parametrize('size', SIZES)
def test_wrist_view_estimates(env, perception, size):
    env.reset(task='pick_place', seed=0)
    truth = _truth(env)
    observation = _observation(env, env.render(), size)
    seen = 0
    for color in BLOCK_COLORS:
        if color not in truth:
            continue
        estimate = perception.locate_in_wrist(observation, color, prior=truth[color])
        if estimate is not None:
            seen += 1
            # From the reset pose the wrist camera sees the table from 0.4 m up, obliquely.
            assert np.linalg.norm(estimate.position[:2] - truth[color][:2]) < 0.03, color
    assert seen >= 2
    # No block of a colour that is not on the table.
    absent = [c for c in BLOCK_COLORS if c not in truth]
    assert all(perception.locate_in_wrist(observation, c) is None for c in absent)
