"""Perception from images and calibration: instructions, colours, geometry, fused estimates.

Estimates are checked on frames rendered by the simulator (truth from the simulator state,
read in the tests only) at the rendered 192x320 and at the world model's 64x96.
"""

import colorsys
import math

import cv2
import mujoco
import numpy as np
import pytest

from ctrl_world_ros.policies.base import PolicyObservation
from ctrl_world_ros.policies.perception import (
    arm_capsules, backproject_to_plane, color_mask, find_blobs, HandEyeCalibration,
    parse_instruction, ParsedInstruction, Perception, PerceptionConfig, pixel_rays,
    project_points, robot_mask, SegmentationConfig, to_hsv, triangulate)
from ctrl_world_ros.sim.cameras import CameraIntrinsics, project
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.tasks import SIDES, SIZES as SIZE_WORDS, TASKS
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS, COLORS, NOVEL_BLOCK_COLORS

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


# -- instructions ---------------------------------------------------------------------


@pytest.mark.parametrize('task', sorted(TASKS))
def test_parse_every_template(task):
    for template in TASKS[task].templates:
        for target, goal in (('red', 'blue'), ('yellow', 'green')):
            for relation in {'pick_place_spatial': SIDES,
                             'pick_place_size': SIZE_WORDS}.get(task, ('',)):
                text = template.format(target=target, goal=goal, side=relation, size=relation)
                parsed = parse_instruction(text)
                # pick_place_unseen's instructions are pick_place's with a novel colour.
                expected = 'pick_place' if task == 'pick_place_unseen' else task
                assert parsed.task == expected and parsed.relation == relation
                assert parsed.target == ('' if task == 'pick_place_spatial' else target)
                if task == 'stack':
                    assert parsed.goal == 'block' and parsed.goal_color == goal
                    assert parsed.goal_name == goal
                else:
                    assert parsed.goal_name == {'place_on_towel': 'towel',
                                                'push_to_region': 'region'}.get(task, 'bowl')
    assert parse_instruction('  Put the RED block   in the bowl. ').target == 'red'


def test_parse_referring_and_novel_colour_instructions():
    assert parse_instruction('Put the block on the LEFT in the bowl.') == ParsedInstruction(
        'pick_place_spatial', '', 'bowl', 'white', 'left')
    assert parse_instruction('pick up the smaller green block and put it in the bowl') == (
        ParsedInstruction('pick_place_size', 'green', 'bowl', 'white', 'smaller'))
    for color in NOVEL_BLOCK_COLORS:
        parsed = parse_instruction(f'put the {color} block in the bowl')
        assert parsed == ParsedInstruction('pick_place_unseen', color, 'bowl', 'white')
    # Only the two sides and the two sizes are references.
    with pytest.raises(ValueError, match='matches no task template'):
        parse_instruction('put the block on the top in the bowl')
    with pytest.raises(ValueError, match="unknown colour 'pink'"):
        parse_instruction('put the larger pink block in the bowl')


def test_parse_rejects_unknown_instructions():
    with pytest.raises(ValueError, match='matches no task template'):
        parse_instruction('wave at the camera')
    with pytest.raises(ValueError, match="unknown colour 'pink'"):
        parse_instruction('put the pink block in the bowl')


# -- colours --------------------------------------------------------------------------


def test_color_mask_classifies_shaded_and_blurred_colours():
    names = list(BLOCK_COLORS) + ['orange', 'purple', 'white'] + list(NOVEL_BLOCK_COLORS)
    table = np.array([0.62, 0.50, 0.38])
    patch = 12
    image = np.tile((table * 255).astype(np.uint8), (patch, patch * len(names), 1))
    for index, name in enumerate(names):
        shade = 0.65 if index % 2 else 1.0
        rgb = np.clip(np.array(COLORS[name][:3]) * shade, 0, 1)
        image[:, index * patch:(index + 1) * patch] = (rgb * 255).astype(np.uint8)
    # Blur as a world model would, then shrink like the 64x96 views.
    blurred = cv2.GaussianBlur(image, (5, 5), 1.5)
    small = cv2.resize(blurred, None, fx=1 / 3, fy=1 / 3, interpolation=cv2.INTER_AREA)
    for picture, scale in ((image, 1), (blurred, 1), (small, 3)):
        hsv = to_hsv(picture)
        for index, name in enumerate(names):
            mask = color_mask(hsv, name)
            centre = int((index + 0.5) * patch / scale)
            assert mask[int(patch / 2 / scale), centre], (name, scale)
            others = np.concatenate([mask[:, :int(index * patch / scale)],
                                     mask[:, int((index + 1) * patch / scale):]], axis=1)
            assert others.mean() < 0.1, (name, scale)
    plain = to_hsv(np.tile((table * 255).astype(np.uint8), (4, 4, 1)))
    assert not any(color_mask(plain, name).any() for name in names)
    with pytest.raises(ValueError, match='unknown colour'):
        color_mask(plain, 'pink')


def test_novel_colours_take_no_pixels_of_the_base_colours():
    """A hue sweep: each base colour's mask is what it was without the novel colours."""
    hue = np.arange(0.0, 360.0, 0.25, dtype=np.float32)
    hsv = np.stack([hue, np.full_like(hue, 0.8), np.full_like(hue, 0.8)], axis=-1)[None]
    base = [name for name in COLORS if name not in NOVEL_BLOCK_COLORS
            and colorsys.rgb_to_hsv(*COLORS[name][:3])[1] > 0.3]
    hues = np.array([360.0 * colorsys.rgb_to_hsv(*COLORS[name][:3])[0] for name in base])
    distance = np.abs(hue[:, None] - hues)
    distance = np.minimum(distance, 360.0 - distance)
    config = SegmentationConfig()
    for index, name in enumerate(base):
        expected = (np.argmin(distance, axis=-1) == index) & (
            distance[:, index] <= config.max_hue_distance)
        np.testing.assert_array_equal(color_mask(hsv, name)[0], expected, err_msg=name)
    for name in NOVEL_BLOCK_COLORS:
        novel = color_mask(hsv, name)[0]
        assert novel.sum() > 100
        assert not any((novel & color_mask(hsv, other)[0]).any() for other in base)


def test_find_blobs_largest_first():
    mask = np.zeros((20, 30), dtype=bool)
    mask[2:4, 2:4] = True
    mask[10:16, 10:20] = True
    blobs = find_blobs(mask, min_area=2)
    assert [b.area for b in blobs] == [60, 4]
    assert blobs[0].centroid == pytest.approx((14.5, 12.5))
    assert find_blobs(mask, min_area=5)[0].area == 60


@pytest.mark.parametrize('kwargs, message', [
    ({'min_saturation': 1.5}, 'min_saturation'),
    ({'max_hue_distance': 0.0}, 'max_hue_distance'),
    ({'min_blob_pixels': 0}, 'min_blob_pixels'),
])
def test_segmentation_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SegmentationConfig(**kwargs)


def test_perception_config_validation():
    with pytest.raises(ValueError, match='max_ray_distance'):
        PerceptionConfig(max_ray_distance=0.0)
    with pytest.raises(ValueError, match='candidates'):
        PerceptionConfig(candidates=0)


# -- geometry -------------------------------------------------------------------------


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
