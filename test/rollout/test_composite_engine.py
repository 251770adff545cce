"""The imagination engine running the compositing model (tiny config, random weights)."""

import logging

import numpy as np
import pytest
import torch

from ctrl_world_ros.model.cancellation import PredictionCancelled
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.shipped import SIM_START
from ctrl_world_ros.robot.adapters import load_adapter
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.rollout.engine import ImaginationConfig, ImaginationEngine
from ctrl_world_ros.rollout.initial_observation import from_episode_bag


@pytest.fixture(scope='module')
def engine():
    """Return an engine around a random tiny compositing model."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = CompositeWorldModel.from_config('composite_tiny')
    return ImaginationEngine(model, load_adapter('naive'), ForwardKinematics(),
                             ImaginationConfig(composite_steps=2))


@pytest.fixture(scope='module')
def start():
    """Return the shipped simulator start frame, with its calibration."""
    observation = from_episode_bag(SIM_START)
    assert observation.calibration is not None
    return observation


def test_a_still_robot_is_held_exactly_for_ten_seconds(engine, start):
    engine.reset(start, seed=0)
    first = engine.image.copy()
    for _ in range(10):
        chunk = engine.step(np.zeros((15, 7)), np.full(15, start.gripper_position))
        assert np.array_equal(chunk.images, np.repeat(first[None], 15, axis=0))
    assert engine.calibrated


def test_without_calibration_it_runs_and_says_so_once(engine, start, caplog):
    from dataclasses import replace
    bare = replace(start, calibration=None)
    fresh = ImaginationEngine(engine.model, load_adapter('naive'), ForwardKinematics())
    with caplog.at_level(logging.WARNING):
        fresh.reset(bare)
        fresh.step(np.full((15, 7), 0.2), np.zeros(15))
        fresh.reset(bare)
    assert not fresh.calibrated
    assert sum('no camera calibration' in r.getMessage() for r in caplog.records) == 1


def test_a_cancelled_chunk_leaves_the_engine_as_it_was(engine, start):
    engine.reset(start, seed=3)
    engine.step(np.full((15, 7), 0.3), np.zeros(15))
    state, image = engine.state, engine.image.copy()
    with pytest.raises(PredictionCancelled):
        engine.step(np.full((15, 7), -0.3), np.ones(15), should_stop=lambda: True)
    assert engine.state == state and np.array_equal(engine.image, image)
    after = engine.step(np.full((15, 7), -0.3), np.ones(15))
    engine.reset(start, seed=3)
    engine.step(np.full((15, 7), 0.3), np.zeros(15))
    again = engine.step(np.full((15, 7), -0.3), np.ones(15))
    assert np.array_equal(after.images, again.images)  # the noise was not consumed


def test_step_joints_follows_the_given_trajectory(engine, start):
    engine.reset(start)
    target = start.joint_position + np.linspace(0.0, 0.1, 15)[:, None]
    chunk = engine.step_joints(target, np.zeros(15))
    assert np.allclose(chunk.joint_position, target)
    assert chunk.images.shape == (15, 3, 32, 64, 3)
    with pytest.raises(ValueError, match='joints must be'):
        engine.step_joints(np.zeros((16, 7)), np.zeros(16))


def _closing_chunk(predictor, start, grippers):
    """Run one chunk of the predictor with the arm still and the gripper at ``grippers``."""
    joints = np.repeat(start.joint_position[None], 6, axis=0)
    poses = np.zeros((6, 7))
    return predictor.predict(start.images, joints, grippers, poses,
                             torch.Generator().manual_seed(0), valid_frames=5)


@pytest.mark.parametrize('grasp_memory', [True, False])
def test_the_memory_under_the_grasp_point_follows_the_gripper(engine, start, grasp_memory):
    from ctrl_world_ros.rollout.composite_predictor import CompositePredictor
    config = engine.model.config
    small = start.resized(config.view_height, config.view_width)
    from dataclasses import replace
    model = CompositeWorldModel(replace(engine.model.config, held_object=False)).eval()
    predictor = CompositePredictor(model, 1, grasp_memory=grasp_memory)
    # The episode started with the hand elsewhere: the memory saw the grasp region then.
    elsewhere = small.joint_position + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    predictor.reset(small.images, elsewhere, small.calibration)
    _, seen_before = predictor.memory
    closing = np.array([0.0, 0.1, 0.2, 0.4, 0.5, 0.5])
    _closing_chunk(predictor, small, closing)
    _, seen_closed = predictor.memory
    forgotten = seen_before & ~seen_closed
    assert forgotten.any() == grasp_memory  # the grasp region is forgotten when it closes
    assert not forgotten[2].any()  # the wrist view remembers nothing under the arm anyway
    frames = _closing_chunk(predictor, small, closing[::-1].copy())
    background, seen_open = predictor.memory
    if grasp_memory:
        assert seen_open[forgotten].all()  # on release: taken from the release frame
        assert np.array_equal(background[forgotten], frames[2][forgotten])  # 0.4 -> 0.2


def test_a_held_object_leaves_with_the_hand_and_stays_where_it_is_let_go(start):
    from dataclasses import replace
    from ctrl_world_ros.model.composite.config import get_composite_config
    from ctrl_world_ros.model.composite.support import support_height
    from ctrl_world_ros.robot.arm_geometry import ArmRenderer
    from ctrl_world_ros.robot.camera import project_points
    from ctrl_world_ros.rollout.composite_predictor import CompositePredictor
    torch.manual_seed(0)
    model = CompositeWorldModel(replace(get_composite_config('composite_tiny'), view_height=96,
                                        view_width=160, held_object=True)).eval()
    small = start.resized(96, 160)
    renderer = ArmRenderer()
    rig = small.calibration

    def grasp_pixels(joints, height=None):
        flange = renderer.link_poses(joints[None])[0][renderer.flange_index]
        point = renderer.tcp_point(flange)
        if height is not None:
            point[2] = height
        return [np.round(project_points(rig.cameras[view], point)[0]).astype(int)
                for view in (0, 1)], point

    block = (30, 80, 200)
    images = small.images.copy()
    (pixels, grasp_point) = grasp_pixels(small.joint_position)
    for view, (u, v) in enumerate(pixels):
        images[view, v - 1:v + 2, u - 1:u + 2] = block
    predictor = CompositePredictor(model, 1)
    elsewhere = small.joint_position + np.array([1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    predictor.reset(images, elsewhere, rig)  # the memory saw the block then
    still = np.repeat(small.joint_position[None], 6, axis=0)
    poses = np.zeros((6, 7))

    def chunk(current, joints, grippers):
        return predictor.predict(current, joints, np.asarray(grippers, float), poses,
                                 torch.Generator().manual_seed(0), valid_frames=5)

    frames = chunk(images, still, [0.0, 0.1, 0.2, 0.4, 0.5, 0.5])  # close on it
    lifted = small.joint_position + np.array([0.0, -0.25, 0.0, 0.0, 0.0, 0.0, 0.0])
    lift = small.joint_position + np.linspace(0.0, 1.0, 6)[:, None] * (lifted - still[0])
    frames = chunk(frames[-1], lift, [0.5] * 6)
    moved, lifted_point = grasp_pixels(lifted)
    assert np.linalg.norm(lifted_point - grasp_point) > 0.05
    for view, ((u, v), (u0, v0)) in enumerate(zip(moved, pixels)):
        assert np.abs(np.array([u - u0, v - v0])).max() >= 3
        assert np.all(frames[-1][view, v, u] == block)  # it went with the hand
    background, _ = predictor.memory
    for view, (u, v) in enumerate(pixels):
        assert not np.any(np.all(background[view, v - 1:v + 2, u - 1:u + 2] == block, -1))
    opening = [0.5, 0.3, 0.1, 0.0, 0.0, 0.0]
    before, seen_before = predictor.memory
    lifted_flange = renderer.link_poses(lifted[None])[0][renderer.flange_index]
    surface = support_height(before, seen_before, rig.at(lifted_flange), rig.on_flange,
                             lifted_point[:2], lifted_point[2] - grasp_point[2],
                             predictor._layer.held.size)
    frames = chunk(frames[-1], np.repeat(lifted[None], 6, axis=0), opening)  # let go
    rest, _ = grasp_pixels(lifted, height=surface + grasp_point[2])
    background, seen = predictor.memory
    for view, (u, v) in enumerate(rest):
        assert seen[view, v, u] and np.all(background[view, v, u] == block)
        assert np.all(frames[1][view, v, u] == block)  # the frame it is let go in


@pytest.mark.parametrize('grasp_fit', [False, True])
def test_with_grasp_fit_a_finger_on_a_block_holds_nothing(start, grasp_fit):
    from dataclasses import replace
    from ctrl_world_ros.model.composite.config import get_composite_config
    from ctrl_world_ros.robot.arm_geometry import ArmRenderer
    from ctrl_world_ros.robot.camera import project_points
    from ctrl_world_ros.rollout.composite_predictor import CompositePredictor
    torch.manual_seed(0)
    model = CompositeWorldModel(replace(get_composite_config('composite_tiny'), view_height=96,
                                        view_width=160, held_object=True,
                                        grasp_fit=grasp_fit)).eval()
    small = start.resized(96, 160)
    renderer = ArmRenderer()
    low = small.joint_position + np.array([0.0, 0.7, 0.0, -0.3, 0.0, 0.9, 0.0])  # 3 cm up
    flange = renderer.link_poses(low[None])[0][renderer.flange_index]
    # a block under one finger: 3.6 cm along the closing axis from the grasp point
    block = renderer.tcp_point(flange) + 0.036 * flange[:3, 1]
    images = small.images.copy()
    for view in (0, 1):
        u, v = np.round(project_points(small.calibration.cameras[view], block)[0]).astype(int)
        images[view, v - 1:v + 2, u - 1:u + 2] = (30, 80, 200)
    predictor = CompositePredictor(model, 1)
    elsewhere = small.joint_position + np.array([1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    predictor.reset(images, elsewhere, small.calibration)
    predictor.predict(images, np.repeat(low[None], 6, axis=0),
                      np.array([0.0, 0.1, 0.2, 0.4, 0.5, 0.5]), np.zeros((6, 7)),
                      torch.Generator().manual_seed(0), valid_frames=5)
    layer = predictor._layer
    assert layer.closed
    assert (layer.held is None and layer.missed) if grasp_fit else layer.held is not None
