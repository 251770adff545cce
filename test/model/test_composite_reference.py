"""The compositing model's first-frame candidates and its sampling-time settings."""

import numpy as np
import pytest
import torch

from ctrl_world_ros.model.composite.config import CompositeConfig, get_composite_config
from ctrl_world_ros.model.composite.geometry import GeometryBuilder
from ctrl_world_ros.model.composite.images import unstack_views
from ctrl_world_ros.robot.arm_geometry import ArmRenderer

MOVED = np.array([0.25, 0.15, 0.0, -0.2, 0.0, 0.2, 0.0])
"""A joint offset that moves every link of the arm in both exterior views (rad)."""


def _geometry(start, reference_joints, future_joints):
    config = get_composite_config('composite_tiny')
    builder = GeometryBuilder(ArmRenderer(), config.view_height, config.view_width, 3)
    poses = builder.renderer.link_poses(np.stack([reference_joints, future_joints]))
    return builder.build(poses[0], poses[1:], start.gripper_position,
                         np.array([start.gripper_position]), start.calibration,
                         reference=poses[0])


def _prepare(model, start, geometry, current, reference):
    pose = np.zeros((1, 2, 7))
    return model.prepare(current[None], [geometry], current[None],
                         np.ones((1,) + current.shape[:3], bool), pose[:, 0], pose[:, 1:],
                         reference=reference[None])


def test_the_reference_maps_a_still_arm_onto_itself(start):
    geometry = _geometry(start, start.joint_position, start.joint_position)
    valid = geometry.reference_valid[0, :2] > 0
    assert valid.mean() > 0.05  # the arm shows in the exterior views
    assert np.all(geometry.future_link[0, :2][valid] >= 0)  # only arm pixels
    grid = np.stack(np.meshgrid(np.arange(valid.shape[2]), np.arange(valid.shape[1])),
                    axis=-1)
    for view in range(2):
        error = geometry.reference_source[0, view][valid[view]] - grid[valid[view]]
        assert np.abs(error).max() < 0.5
    # the wrist camera sees no link; its reference homography is the identity
    assert not geometry.reference_valid[0, 2].any()
    assert np.allclose(geometry.reference_homography[0, 2], np.eye(3), atol=1e-3)
    assert geometry.reference_static_valid[0, 2].mean() > 0.99


def test_the_arm_candidate_is_taken_from_the_reference_frame(start, tiny_model):
    geometry = _geometry(start, start.joint_position, start.joint_position + MOVED)
    degraded = np.full_like(start.images, 77)  # an imagined current frame gone flat
    model = tiny_model(reference_frame=True)
    inputs = _prepare(model, start, geometry, degraded, start.images)
    arm = unstack_views(inputs.arm[0], 3)[0]  # [V, H, W, 3]
    valid = geometry.reference_valid[0] > 0
    assert valid[:2].any()
    assert np.abs(arm[valid].astype(int) - 77).mean() > 20  # not the flat current frame
    offered = inputs.arm_valid[0, 0, 0].numpy().reshape(3, *valid.shape[1:]) > 0.5
    assert np.all(offered[valid])
    # the wrist's static candidate comes from the reference where the homography lands
    static = unstack_views(inputs.static[0], 3)[0, 2]
    landed = geometry.reference_static_valid[0, 2] > 0
    assert landed.mean() > 0.5
    assert np.abs(static[landed].astype(int) - 77).mean() > 20
    # without the setting the same inputs take the current frame
    plain = _prepare(tiny_model(reference_frame=False), start, geometry, degraded,
                     start.images)
    assert np.all(unstack_views(plain.static[0], 3)[0, 2] == 77)


def test_links_neither_frame_shows_are_painted_in_their_reference_colour(start,
                                                                         tiny_model):
    geometry = _geometry(start, start.joint_position, start.joint_position + MOVED)
    hidden = (geometry.future_link[0] >= 0) & (geometry.reference_valid[0] < 0.5) & (
        geometry.arm_valid[0] < 0.5)
    assert hidden[:2].any()
    model = tiny_model(reference_frame=True, fill_unseen_links=True)
    inputs = _prepare(model, start, geometry, start.images, start.images)
    offered = inputs.arm_valid[0, 0, 0].numpy().reshape(hidden.shape) > 0.5
    arm = unstack_views(inputs.arm[0], 3)[0]
    filled = 0
    for view in range(2):
        links = geometry.future_link[0, view]
        for index in np.unique(links[hidden[view]]):
            if (geometry.reference_link[view] == index).sum() < 8:
                continue
            region = hidden[view] & (links == index)
            assert np.all(offered[view][region])
            colours = np.unique(arm[view][region].reshape(-1, 3), axis=0)
            assert len(colours) == 1  # one flat colour per link and view
            filled += 1
    assert filled


def test_a_negative_generated_offset_hands_the_pixels_to_the_shown_candidates(
        start, tiny_model):
    geometry = _geometry(start, start.joint_position, start.joint_position + MOVED)
    generated = []
    for offset in (0.0, -20.0):
        model = tiny_model(generated_logit_offset=offset, geometry_rules=False)
        inputs = _prepare(model, start, geometry, start.images, start.images)
        frames, weight = model.sample(inputs, 1, torch.Generator().manual_seed(0),
                                      return_generated=True)
        assert frames.shape == inputs.static.shape and weight.shape == inputs.change.shape
        assert float(weight[inputs.change < 0.5].abs().max()) == 0.0  # only in the gate
        generated.append(float(weight.sum()))
    assert generated[0] > 1.0 and generated[1] < 1e-3 * generated[0]


def test_the_sampling_settings_are_validated_and_old_configs_load_without_them():
    with pytest.raises(ValueError, match='generated_logit_offset'):
        CompositeConfig(generated_logit_offset=50.0)
    with pytest.raises(ValueError, match='reference_frame'):
        CompositeConfig(reference_frame='yes')
    data = CompositeConfig().to_dict()
    for key in ('reference_frame', 'generated_logit_offset', 'remember_generated',
                'fill_unseen_links'):
        del data[key]
    legacy = CompositeConfig.from_dict(data)
    assert (legacy.reference_frame, legacy.generated_logit_offset, legacy.remember_generated,
            legacy.fill_unseen_links) == (False, 0.0, True, False)


def test_with_a_relief_a_still_flange_camera_shows_the_reference_as_it_is(start, tiny_model):
    config = get_composite_config('composite_tiny')
    builder = GeometryBuilder(ArmRenderer(), config.view_height, config.view_width, 3)
    poses = builder.renderer.link_poses(np.stack([start.joint_position] * 2))
    relief = np.zeros((3, config.view_height, config.view_width), np.float32)
    relief[2, 10:20, 20:40] = 0.04  # an object in the wrist view
    geometry = builder.build(poses[0], poses[1:], start.gripper_position,
                             np.array([start.gripper_position]), start.calibration,
                             reference=poses[0], relief=relief)
    grid = np.stack(np.meshgrid(np.arange(config.view_width),
                                np.arange(config.view_height)), -1)
    assert np.abs(geometry.reference_static_source[0, 2] - grid).max() < 0.5
    assert not geometry.reference_static_bare[0, 2].any()
    assert geometry.reference_static_valid[0, 2].mean() > 0.99
    # the wrist's static candidate is the reference itself, the object included
    degraded = np.full_like(start.images, 77)
    model = tiny_model(reference_frame=True)
    pose = np.zeros((1, 2, 7))
    inputs = model.prepare(degraded[None], [geometry], degraded[None],
                           np.ones((1,) + degraded.shape[:3], bool), pose[:, 0], pose[:, 1:],
                           reference=start.images[None], reference_bare=degraded[None])
    static = unstack_views(inputs.static[0], 3)[0, 2]
    assert np.abs(static.astype(int) - start.images[2]).max() <= 1
