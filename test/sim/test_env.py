"""DroidSimEnv: configuration, observations, DROID stepping, determinism, cameras."""

import math

import mujoco
import numpy as np
import pytest

from ctrl_world_ros.robot.description import DROID_RESET_POSE
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.sim.cameras import (
    backproject, CameraIntrinsics, CameraPose, CameraRandomization, project,
    sample_exterior_poses, VIEWS)
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.vocabulary import COLORS

SMALL = {'image_height': 48, 'image_width': 80}


def _can_render() -> bool:
    try:
        model = mujoco.MjModel.from_xml_string(
            '<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
        renderer = mujoco.Renderer(model, 8, 8)
        renderer.close()
        return True
    except Exception:  # noqa: B902 - any OpenGL failure means no rendering here
        return False


needs_gl = pytest.mark.skipif(not _can_render(),
                              reason='no OpenGL for offscreen rendering (set MUJOCO_GL)')


@pytest.fixture(scope='module')
def env():
    with DroidSimEnv(DroidSimConfig(render=False)) as sim:
        yield sim


@pytest.mark.parametrize('kwargs, message', [
    ({'robot_model': 'fr4'}, "did you mean 'fr3'"),
    ({'task': 'pick_plac'}, "did you mean 'pick_place'"),
    ({'image_width': 3}, 'width'),
    ({'views': ('exterior_1', 'top')}, 'views'),
    ({'seed': -1}, 'seed'),
    ({'physics_substeps': 1}, 'physics_substeps'),
    ({'reset_joint_noise': 1.0}, 'reset_joint_noise'),
    ({'joint_prefix': '1x'}, 'joint_prefix'),
])
def test_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DroidSimConfig(**kwargs)


def test_reset_observation(env):
    obs = env.reset(seed=4)
    assert obs.images == {}
    np.testing.assert_allclose(obs.joint_position, DROID_RESET_POSE, atol=1e-9)
    assert obs.joint_velocity.shape == (7,) and np.all(obs.joint_velocity == 0)
    assert obs.gripper_position == pytest.approx(0.0, abs=1e-6)
    expected = ForwardKinematics(env.description).flange_pose_numpy(obs.joint_position)
    np.testing.assert_allclose(obs.flange_pose, expected, atol=1e-6)
    assert obs.instruction == env.episode.instruction and obs.instruction
    assert obs.sim_time == 0.0 and obs.step == 0
    with pytest.raises(ValueError):
        obs.joint_position[0] = 1.0
    assert not env.success() and not env.instruction_followed()


def test_step_advances_exactly_one_fifteenth(env):
    env.reset(seed=0)
    for k in range(1, 4):
        obs = env.step(np.r_[np.full(7, 0.3), 0.0])
        assert obs.sim_time == k / 15 and obs.step == k
    assert np.all(np.abs(obs.joint_position - DROID_RESET_POSE) > 1e-3)
    # Velocity commands of magnitude > 1 are rescaled like DROID's.
    env.reset(seed=0)
    fast = env.step(np.r_[np.full(7, 3.0), 0.0]).joint_position
    env.reset(seed=0)
    unit = env.step(np.r_[np.full(7, 1.0), 0.0]).joint_position
    np.testing.assert_array_equal(fast, unit)


@pytest.mark.parametrize('action, message', [
    (np.zeros(7), 'shape'), (np.zeros((2, 8)), 'shape'),
    (np.r_[np.zeros(7), np.nan], 'NaN'), (np.r_[np.inf, np.zeros(7)], 'Inf'),
    ('forward', 'numbers'),
])
def test_bad_actions_raise(env, action, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_step_before_reset_raises():
    with DroidSimEnv(DroidSimConfig(render=False)) as fresh:
        with pytest.raises(RuntimeError, match='reset'):
            fresh.step(np.zeros(8))


def test_reset_task_and_unseeded_resets():
    with DroidSimEnv(DroidSimConfig(render=False, seed=9)) as sim:
        sim.reset(task='stack')
        assert sim.episode.task == 'stack' and sim.episode_seed == (9, 0)
        assert sim.episode == sim.task.sample(np.random.default_rng((9, 0)))
        first = sim.episode
        sim.reset(task='stack')
        assert sim.episode_seed == (9, 1) and sim.episode != first
        sim.reset(task='stack', seed=5)
        assert sim.episode == sim.task.sample(np.random.default_rng(5))
        with pytest.raises(ValueError, match='seed'):
            sim.reset(seed=-3)
        with pytest.raises(ValueError, match='did you mean'):
            sim.reset(task='stacking')


@needs_gl
def test_same_seed_same_actions_are_bit_identical():
    actions = np.random.default_rng(5).uniform(-0.5, 0.5, (6, 8))
    actions[:, 7] = np.linspace(0, 1, 6)
    runs = []
    for _ in range(2):
        with DroidSimEnv(DroidSimConfig(seed=3, **SMALL)) as sim:
            obs = [sim.reset(task='pick_place', seed=11)]
            obs += [sim.step(action) for action in actions]
            runs.append(obs)
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a.joint_position, b.joint_position)
        np.testing.assert_array_equal(a.joint_velocity, b.joint_velocity)
        for view in VIEWS:
            np.testing.assert_array_equal(a.images[view], b.images[view])
    last = runs[0][-1]
    assert all(last.images[v].shape == (48, 80, 3) and last.images[v].dtype == np.uint8
               for v in VIEWS)
    assert not np.array_equal(runs[0][0].images['wrist'], last.images['wrist'])


@needs_gl
def test_projection_hits_the_target_block():
    with DroidSimEnv(DroidSimConfig(image_height=96, image_width=160)) as sim:
        obs = sim.reset(task='pick_place', seed=2)
        target = sim.episode.target
        color = np.array(COLORS[target.split('_')[0]][:3]) * 255
        centre = sim.state().objects[target][:3]
        for view in ('exterior_1', 'exterior_2'):
            pose = sim.camera_pose(view)
            u, v, depth = project(centre, sim.intrinsics(view), pose)
            assert 0.3 < depth < 2.0
            patch = obs.images[view][int(round(v)) - 1:int(round(v)) + 2,
                                     int(round(u)) - 1:int(round(u)) + 2].reshape(-1, 3)
            distance = np.min(np.linalg.norm(patch - color, axis=1))
            assert distance < 90, (view, patch, color)
            np.testing.assert_allclose(
                backproject([u, v], depth, sim.intrinsics(view), pose), centre, atol=1e-9)


def test_camera_poses_in_range_and_camera_info():
    randomization = CameraRandomization()
    for seed in range(10):
        poses = sample_exterior_poses(np.random.default_rng(seed), randomization)
        left, right = poses['exterior_1'], poses['exterior_2']
        assert left.position[1] > 0 > right.position[1]
        for pose in (left, right):
            distance = np.linalg.norm(np.subtract(pose.position, pose.look_at))
            assert 0.6 - 1e-9 <= distance <= 1.2 + 1e-9
            rotation = pose.optical_rotation()
            np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
            forward = np.subtract(pose.look_at, pose.position) / distance
            np.testing.assert_allclose(rotation[:, 2], forward, atol=1e-12)
            assert rotation[2, 1] < 0  # image down points down in the world
    intrinsics = CameraIntrinsics.from_fovy(60.0, 320, 192)
    assert intrinsics.fy == pytest.approx(96 / math.tan(math.radians(30)))
    info = intrinsics.camera_info()
    assert info['distortion_model'] == 'plumb_bob'
    assert (info['width'], info['height']) == (320, 192)
    assert len(info['k']) == 9 and len(info['p']) == 12 and len(info['d']) == 5
    assert info['k'][2] == pytest.approx(159.5) and info['p'][3] == 0.0
    with pytest.raises(ValueError, match='itself'):
        CameraPose((0.0, 0.0, 1.0), (0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match='distance'):
        CameraRandomization(distance=(1.0, 0.5))


def test_camera_pose_of_env_follows_the_wrist(env):
    env.reset(seed=1)
    before = env.camera_pose('wrist')
    exterior = env.camera_pose('exterior_1')
    for _ in range(5):
        env.step(np.r_[np.full(7, 0.5), 0.0])
    assert np.linalg.norm(env.camera_pose('wrist')[:3, 3] - before[:3, 3]) > 0.01
    np.testing.assert_array_equal(env.camera_pose('exterior_1'), exterior)
    with pytest.raises(ValueError, match='view'):
        env.camera_pose('top')
