"""The generated MJCF scene: kinematics equal the URDF / FK, inventory, validation."""

import math

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ctrl_world_ros.robot.description import GRIPPER_FINGER_TRAVEL, RobotDescription
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.sim.scene import build_scene_xml, compile_scene, parse_urdf, rpy_to_quat
from ctrl_world_ros.sim.vocabulary import (
    BLOCK_COLORS, BLOCK_SIZES, BlockSpec, NOVEL_BLOCK_COLORS, SceneSpec)


@pytest.mark.parametrize('model_name, prefix', [('fr3', None), ('panda', None),
                                                ('fr3', 'left_')])
def test_flange_pose_equals_forward_kinematics(model_name, prefix):
    description = RobotDescription(model_name, prefix)
    model, index = compile_scene(SceneSpec(description=description))
    data = mujoco.MjData(model)
    fk = ForwardKinematics(description)
    rng = np.random.default_rng(7)
    q = rng.uniform(description.position_lower, description.position_upper, size=(25, 7))
    poses = []
    for row in q:
        data.qpos[list(index.arm_qpos)] = row
        mujoco.mj_kinematics(model, data)
        rotation = data.xmat[index.flange_body].reshape(3, 3)
        poses.append(np.concatenate([data.xpos[index.flange_body],
                                     Rotation.from_matrix(rotation).as_euler('xyz')]))
    poses = np.array(poses)
    expected = fk.flange_pose_numpy(q)
    assert np.max(np.abs(poses[:, :3] - expected[:, :3])) < 1e-4
    relative = Rotation.from_euler('xyz', poses[:, 3:]) * Rotation.from_euler(
        'xyz', expected[:, 3:]).inv()
    assert np.max(relative.magnitude()) < 1e-4


def test_joint_limits_and_axes_come_from_the_urdf():
    description = RobotDescription('panda')
    model, index = compile_scene(SceneSpec(description=description))
    _, joints = parse_urdf(description.urdf())
    by_name = {joint.name: joint for joint in joints}
    for i, name in enumerate(description.joint_names):
        joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        np.testing.assert_allclose(model.jnt_range[joint_id],
                                   [description.position_lower[i],
                                    description.position_upper[i]])
        np.testing.assert_allclose(model.jnt_axis[joint_id], by_name[name].axis)
        assert model.jnt_type[joint_id] == mujoco.mjtJoint.mjJNT_HINGE
    finger = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT,
                               description.gripper_joint_name)
    np.testing.assert_allclose(model.jnt_range[finger], [0.0, GRIPPER_FINGER_TRAVEL])
    effort = model.actuator_ctrlrange[list(index.arm_actuators)]
    np.testing.assert_allclose(effort[:, 1], description.effort_limit)


def test_rpy_to_quat_matches_urdf_convention():
    rpy = (0.3, -0.4, 1.1)
    w, x, y, z = rpy_to_quat(rpy)
    expected = (Rotation.from_rotvec([0, 0, rpy[2]]) * Rotation.from_rotvec([0, rpy[1], 0])
                * Rotation.from_rotvec([rpy[0], 0, 0]))
    assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), expected.as_matrix())


def test_inventory_and_cameras():
    spec = SceneSpec()
    model, index = compile_scene(spec)
    colors = {block.color for block in spec.blocks}
    sizes = {block.size for block in spec.blocks}
    assert colors == set(BLOCK_COLORS) | set(NOVEL_BLOCK_COLORS)
    assert set(BLOCK_COLORS) >= {'red', 'green', 'blue', 'yellow'}
    assert sizes == set(BLOCK_SIZES.values())
    for name in [block.name for block in spec.blocks] + ['bowl', 'towel']:
        assert name in index.object_qpos
        assert model.body_mass[index.object_bodies[name]] > 0
    assert set(index.cameras) == {'exterior_1', 'exterior_2', 'wrist'}
    assert all(camera >= 0 for camera in index.cameras.values())
    assert index.region_mocap >= 0
    # The wrist camera rides on the hand.
    wrist = index.cameras['wrist']
    hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, 'fr3_hand')
    assert model.cam_bodyid[wrist] == hand
    assert math.isclose(model.opt.timestep * 15 * spec.physics_substeps, 1.0)


def test_the_scene_is_valid_mjcf_with_positive_inertias():
    xml = build_scene_xml(SceneSpec(physics_substeps=16))
    model = mujoco.MjModel.from_xml_string(xml)
    arm = model.body_mass[1:12]
    assert np.all(arm > 0)
    assert np.all(model.body_inertia[1:] >= 0)
    assert np.all(model.dof_armature[:7] > 0)


@pytest.mark.parametrize('kwargs, message', [
    ({'physics_substeps': 2}, 'physics_substeps'),
    ({'bowl_inner_radius': 1.0}, 'bowl_inner_radius'),
    ({'render_width': 3}, 'render_width'),
    ({'exterior_fovy': 200.0}, 'exterior_fovy'),
    ({'blocks': (BlockSpec('a', 'red', 0.04), BlockSpec('a', 'blue', 0.04))}, 'unique'),
])
def test_scene_spec_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SceneSpec(**kwargs)


def test_block_spec_validation():
    with pytest.raises(ValueError, match='colour'):
        BlockSpec('x', 'mauve', 0.04)
    with pytest.raises(ValueError, match='size'):
        BlockSpec('x', 'red', 0.5)


def test_parse_urdf_rejects_unsupported_joints():
    urdf = ('<robot name="r"><link name="a"/><link name="b"/>'
            '<joint name="j" type="continuous"><parent link="a"/><child link="b"/></joint>'
            '</robot>')
    with pytest.raises(ValueError, match='continuous'):
        parse_urdf(urdf)
