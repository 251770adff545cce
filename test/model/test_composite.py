"""The compositing world model: config, geometry, denoiser composition, checkpoints."""

import json

import numpy as np
import pytest
import torch

from ctrl_world_ros.model.cancellation import PredictionCancelled
from ctrl_world_ros.model.composite.checkpoint import (
    is_composite_folder, load_composite, save_composite)
from ctrl_world_ros.model.composite.config import (
    CompositeConfig, get_composite_config)
from ctrl_world_ros.model.composite.geometry import GeometryBuilder, plane_homography
from ctrl_world_ros.model.composite.images import unstack_views
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.loading import load_world_model
from ctrl_world_ros.model.shipped import SIM_START
from ctrl_world_ros.robot.arm_geometry import ArmRenderer
from ctrl_world_ros.robot.camera import CameraCalibration
from ctrl_world_ros.robot.description import DROID_RESET_POSE
from ctrl_world_ros.rollout.initial_observation import from_episode_bag


@pytest.fixture(scope='module')
def tiny():
    """Return a random tiny compositing model."""
    torch.manual_seed(0)
    return CompositeWorldModel.from_config('composite_tiny').eval()


@pytest.fixture(scope='module')
def start():
    """Return the shipped simulator start frame (with its calibration) at the tiny size."""
    config = get_composite_config('composite_tiny')
    return from_episode_bag(SIM_START).resized(config.view_height, config.view_width)


def _inputs(model, start, joints_future, gripper_future=None, calibrated=True):
    builder = GeometryBuilder(ArmRenderer(), model.config.view_height, model.config.view_width,
                              model.config.num_views)
    poses = builder.renderer.link_poses(np.concatenate([start.joint_position[None],
                                                        joints_future]))
    frames = joints_future.shape[0]
    grippers = (np.full(frames, start.gripper_position) if gripper_future is None
                else gripper_future)
    rig = start.calibration if calibrated else None
    geometry = builder.build(poses[0], poses[1:], start.gripper_position, grippers, rig)
    pose = np.zeros((1, frames + 1, 7))
    return model.prepare(start.images[None], [geometry], start.images[None],
                         np.ones((1,) + start.images.shape[:3], bool), pose[:, 0],
                         pose[:, 1:]), geometry


def test_config_validates_and_round_trips():
    config = CompositeConfig()
    assert CompositeConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    with pytest.raises(ValueError, match='stem_factor'):
        CompositeConfig(view_height=100)
    with pytest.raises(ValueError, match='widths'):
        CompositeConfig(widths=(8, 16))
    with pytest.raises(ValueError, match="did you mean 'default'"):
        get_composite_config('defualt')
    with pytest.raises(ValueError, match='unknown CompositeConfig keys'):
        CompositeConfig.from_dict({**config.to_dict(), 'bogus': 1})


def test_a_still_arm_changes_nothing_and_the_chunk_is_the_current_frame(tiny, start):
    still = np.repeat(start.joint_position[None], 5, axis=0)
    inputs, geometry = _inputs(tiny, start, still)
    assert geometry.calibrated and not geometry.change.any()
    frames = tiny.sample(inputs, 2, torch.Generator().manual_seed(0))
    images = unstack_views(frames[0], 3)
    assert np.array_equal(images, np.repeat(start.images[None], 5, axis=0))


def test_a_moving_arm_opens_the_gate_only_near_the_arm(tiny, start):
    moved = start.joint_position + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    inputs, geometry = _inputs(tiny, start, np.repeat(moved[None], 5, axis=0))
    exterior = geometry.change[:, :2]
    assert 0.0 < exterior.mean() < 0.6  # some of each exterior view, not all of it
    assert geometry.change[:, 2].all()  # the wrist camera moved: its whole view may change
    frames = tiny.sample(inputs, 2, torch.Generator().manual_seed(0))
    images = unstack_views(frames[0], 3)
    outside = ~geometry.change[0, :2].astype(bool)
    assert np.array_equal(images[0, :2][outside], start.images[:2][outside])


def test_without_calibration_every_pixel_may_change_and_it_still_runs(tiny, start):
    still = np.repeat(start.joint_position[None], 5, axis=0)
    inputs, geometry = _inputs(tiny, start, still, calibrated=False)
    assert not geometry.calibrated and geometry.change.all()
    assert float(inputs.calibrated[0]) == 0.0 and float(inputs.memory_valid.sum()) == 0.0
    frames = tiny.sample(inputs, 1, torch.Generator().manual_seed(0))
    assert frames.shape == (1, 5, 3, 96, 64) and torch.isfinite(frames).all()


def test_sampling_stops_between_steps_when_asked(tiny, start):
    moved = start.joint_position + 0.2
    inputs, _ = _inputs(tiny, start, np.repeat(moved[None], 5, axis=0))
    calls = []

    def stop_on_second():
        calls.append(1)
        return len(calls) >= 2

    with pytest.raises(PredictionCancelled):
        tiny.sample(inputs, 3, torch.Generator().manual_seed(0), stop_on_second)
    assert len(calls) == 2


def test_training_loss_is_finite_and_has_gradients(start):
    torch.manual_seed(1)
    model = CompositeWorldModel.from_config('composite_tiny').train()
    moved = start.joint_position + 0.2
    inputs, _ = _inputs(model, start, np.repeat(moved[None], 5, axis=0))
    target = inputs.static.clone()
    loss = model.training_loss(inputs, target, torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


def test_checkpoint_round_trips_weights_exactly(tiny, tmp_path, start):
    folder = save_composite(tiny, tmp_path / 'model', {'note': 'test'})
    assert is_composite_folder(folder)
    loaded = load_composite(folder)
    for (name, a), (_, b) in zip(tiny.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    moved = start.joint_position + 0.2
    inputs, _ = _inputs(tiny, start, np.repeat(moved[None], 5, axis=0))
    # Same weights, same inputs: outputs agree to float rounding of the kernels chosen.
    a = tiny.sample(inputs, 2, torch.Generator().manual_seed(3))
    b = loaded.sample(inputs, 2, torch.Generator().manual_seed(3))
    assert torch.allclose(a, b, atol=1e-5)
    spec = load_world_model(str(folder))
    assert isinstance(spec.model, CompositeWorldModel) and not spec.random_weights


def test_loading_rejects_weights_of_another_config(tiny, tmp_path):
    folder = save_composite(tiny, tmp_path / 'model')
    config = json.loads((folder / 'config.json').read_text())
    config['widths'] = [16, 16, 32]
    (folder / 'config.json').write_text(json.dumps(config))
    with pytest.raises(ValueError, match='do not match'):
        load_composite(folder)


def test_plane_homography_maps_a_table_point_between_two_cameras():
    def camera(x):
        pose = np.eye(4)
        pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
        pose[:3, 3] = [x, 0.0, 1.0]
        return CameraCalibration(64, 32, 40.0, 40.0, 31.5, 15.5, pose)

    target, current = camera(0.0), camera(0.1)
    point = np.array([0.05, 0.02, 0.0])

    def pixel(calibration):
        local = (point - calibration.pose[:3, 3]) @ calibration.pose[:3, :3]
        return calibration.matrix @ (local / local[2])

    mapped = plane_homography(target, current) @ pixel(target)
    assert np.allclose(mapped[:2] / mapped[2], pixel(current)[:2], atol=1e-9)


def test_reset_pose_masks_cover_the_flange_pixel(start):
    renderer = ArmRenderer()
    poses = renderer.link_poses(np.asarray(DROID_RESET_POSE)[None])[0]
    cameras = start.calibration.at(poses[renderer.flange_index])
    for view in range(2):
        bits = renderer.render(poses, cameras[view])
        u, v = np.round(renderer.tcp_pixel(poses[renderer.flange_index],
                                           cameras[view])).astype(int)
        if 0 <= u < bits.shape[1] and 0 <= v < bits.shape[0]:
            assert bits[v, u] != 0
        assert 0.0 < (bits > 0).mean() < 0.7


def test_a_config_written_before_the_arm_candidate_loads_without_it(tiny):
    data = tiny.config.to_dict()
    for key in ('use_arm_warp', 'inpaint_memory', 'grasp_memory', 'hard_mixture'):
        del data[key]
    legacy = CompositeConfig.from_dict(data)
    assert not (legacy.use_arm_warp or legacy.inpaint_memory or legacy.grasp_memory
                or legacy.hard_mixture)
    assert legacy.candidates == ('static', 'carried', 'memory', 'generated')
    assert tiny.config.candidates[-1] == 'arm'
    old = CompositeWorldModel(legacy)
    assert old.network.stem.in_channels == tiny.network.stem.in_channels - 4


def test_the_arm_candidate_takes_a_moving_link_from_where_it_is_now(start):
    renderer = ArmRenderer()
    moved = start.joint_position + np.array([0.25, 0.15, 0.0, 0.0, 0.0, 0.0, 0.0])
    poses = renderer.link_poses(np.stack([start.joint_position, moved]))
    flange = renderer.flange_index
    cameras = start.calibration.at(poses[0][flange])
    for view in range(2):
        motion = renderer.link_motion(flange, poses[0][flange], poses[1][flange],
                                      cameras[view], cameras[view])
        now = renderer.tcp_pixel(poses[0][flange], cameras[view])
        after = renderer.tcp_pixel(poses[1][flange], cameras[view])
        assert np.linalg.norm(after - now) > 1.0  # the hand moved in the image
        assert np.linalg.norm(motion[:, :2] @ after + motion[:, 2] - now) < 0.5
    config = get_composite_config('composite_tiny')
    builder = GeometryBuilder(renderer, config.view_height, config.view_width, 3)
    geometry = builder.build(poses[0], poses[1:], start.gripper_position,
                             np.array([start.gripper_position]), start.calibration)
    valid = geometry.arm_valid[0, :2] > 0
    assert valid.any() and np.all(geometry.arm_future[0, :2][valid] > 0)
    assert not geometry.arm_valid[0, 2].any()  # the wrist camera does not see the arm


def test_memory_the_arm_always_hid_is_inpainted_from_its_surroundings(tiny, start):
    moved = start.joint_position + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    builder = GeometryBuilder(ArmRenderer(), tiny.config.view_height, tiny.config.view_width,
                              3)
    poses = builder.renderer.link_poses(np.stack([start.joint_position, moved]))
    geometry = builder.build(poses[0], poses[1:], start.gripper_position,
                             np.array([start.gripper_position]), start.calibration)
    seen = ~geometry.occupied
    assert not seen[:2].all()
    memory = np.full_like(start.images, 90)
    pose = np.zeros((1, 2, 7))
    inputs = tiny.prepare(start.images[None], [geometry], memory[None], seen[None],
                          pose[:, 0], pose[:, 1:])
    assert float(inputs.memory_offered.min()) == 1.0
    assert float(inputs.memory_valid.mean()) < 1.0
    pixels = unstack_views(inputs.memory[0], 3)
    assert np.all(np.abs(pixels[~seen].astype(int) - 90) <= 6)  # Telea is within a few levels
    assert np.abs(start.images[~seen].astype(int) - 90).mean() > 10  # not the current frame
