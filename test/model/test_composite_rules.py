"""The compositing model's geometry rules: pixels whose source the robot's geometry knows."""

import numpy as np
import pytest
import torch

from ctrl_world_ros.model.composite.config import CompositeConfig, get_composite_config
from ctrl_world_ros.model.composite.geometry import GeometryBuilder
from ctrl_world_ros.model.composite.images import unstack_views
from ctrl_world_ros.model.composite.rules import forced_candidates, NETWORK
from ctrl_world_ros.robot.arm_geometry import ArmRenderer

MOVED = np.array([0.25, 0.15, 0.0, -0.2, 0.0, 0.2, 0.0])
"""A joint offset that moves every link of the arm in both exterior views (rad)."""


def _geometry(start, future_joints, gripper_future=None):
    config = get_composite_config('composite_tiny')
    builder = GeometryBuilder(ArmRenderer(), config.view_height, config.view_width, 3)
    poses = builder.renderer.link_poses(np.stack([start.joint_position, future_joints]))
    gripper = np.array([start.gripper_position if gripper_future is None
                        else gripper_future])
    return builder.build(poses[0], poses[1:], start.gripper_position, gripper,
                         start.calibration, reference=poses[0])


def _forced(model, geometry, gripper_now=0.0, gripper_then=0.0):
    offered = np.ones(geometry.change.shape[1:], bool)
    return forced_candidates(geometry, geometry.arm_valid, offered, model.config.candidates,
                             model.config.change_dilation, gripper_now,
                             np.array([gripper_then]), hand_link=geometry.hand_link)


def test_arm_pixels_take_the_arm_and_vacated_pixels_the_memory(start, tiny_model):
    model = tiny_model(geometry_rules=True)
    geometry = _geometry(start, start.joint_position + MOVED)
    forced = _forced(model, geometry)
    names = model.config.candidates
    gate = geometry.change[0, :2] > 0.5
    hand = (geometry.future_link[0, :2] == geometry.hand_link) & gate
    arm = (geometry.arm_future[0, :2] > 0.5) & gate & ~hand
    valid = geometry.arm_valid[0, :2] > 0.5
    assert hand.any() and np.all(forced[0, :2][hand] == NETWORK)  # the open hand: network
    assert np.all(forced[0, :2][arm & valid] == names.index('arm'))
    assert np.all(forced[0, :2][arm & ~valid] == names.index('generated'))
    left = (geometry.arm_current[:2] > 0.5) & (geometry.arm_future[0, :2] < 0.5) & (
        geometry.change[0, :2] > 0.5)  # where the arm was, not is
    assert left.any() and not np.any(forced[0, :2][left] == names.index('static'))
    assert (forced[0, :2] == names.index('memory')).any()
    assert np.all(forced[0, 2] == NETWORK)  # the wrist camera: the network's
    assert np.all(forced[geometry.change <= 0.5] == NETWORK)
    # an open gripper leaves the carry region to the network
    assert not np.any(forced[0][geometry.carry_future[0]] == names.index('carried'))


def test_a_closed_gripper_carries_what_is_below_the_fingers(start, tiny_model):
    model = tiny_model(geometry_rules=True)
    geometry = _geometry(start, start.joint_position + MOVED, gripper_future=1.0)
    forced = _forced(model, geometry, gripper_now=1.0, gripper_then=1.0)
    gate = geometry.change[0, :2] > 0.5
    carry = geometry.carry_future[0, :2] & gate
    hand = (geometry.future_link[0, :2] == geometry.hand_link) & gate
    assert carry.any() and hand.any()
    carried = model.config.candidates.index('carried')
    assert np.all(forced[0, :2][carry | hand] == carried)  # the hand and what it holds


def test_sampled_pixels_are_the_forced_candidates_exactly(start, tiny_model):
    geometry = _geometry(start, start.joint_position + MOVED)
    memory = np.full_like(start.images, 200)
    pose = np.zeros((1, 2, 7))
    frames = {}
    for rules in (True, False):
        model = tiny_model(geometry_rules=rules)
        inputs = model.prepare(start.images[None], [geometry], memory[None],
                               np.ones((1,) + start.images.shape[:3], bool), pose[:, 0],
                               pose[:, 1:], reference=start.images[None])
        frames[rules] = unstack_views(model.sample(inputs, 2, torch.Generator().manual_seed(0),
                                                   hard=True)[0], 3)[0]
        if rules:
            forced = inputs.forced[0, 0, 0].numpy().reshape(3, *start.images.shape[1:3])
            arm = unstack_views(inputs.arm[0], 3)[0]
    names = CompositeConfig().candidates
    at_memory = forced == names.index('memory')
    at_arm = forced == names.index('arm')
    assert at_memory.any() and at_arm.any()
    assert np.all(frames[True][at_memory] == 200)
    np.testing.assert_array_equal(frames[True][at_arm], arm[at_arm])
    assert not np.all(frames[False][at_memory] == 200)  # the random network's own choice


def test_old_configs_load_without_the_rules():
    data = CompositeConfig().to_dict()
    del data['geometry_rules']
    assert CompositeConfig.from_dict(data).geometry_rules is False
    assert CompositeConfig().geometry_rules is True
    assert get_composite_config('default_no_geometry_rules').geometry_rules is False
    with pytest.raises(ValueError, match='geometry_rules'):
        CompositeConfig(geometry_rules=1)


def test_training_fits_the_network_mixture_everywhere(start, tiny_model):
    geometry = _geometry(start, start.joint_position + MOVED)
    target = torch.zeros((1, 1, 3, 3 * 32, 64))
    losses = []
    for rules in (True, False):
        model = tiny_model(geometry_rules=rules)
        inputs = model.prepare(start.images[None], [geometry], start.images[None],
                               np.ones((1,) + start.images.shape[:3], bool), np.zeros((1, 7)),
                               np.zeros((1, 1, 7)), reference=start.images[None])
        assert (inputs.forced is not None) == rules
        losses.append(model.training_loss(inputs, target,
                                          torch.Generator().manual_seed(0)).item())
    assert losses[0] == losses[1]  # the rules are for sampling only
