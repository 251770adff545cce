"""RobotDescription: names, limits, validation and the URDF it produces."""

import dataclasses
from importlib import resources
import math
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import pytorch_kinematics as pk

from ctrl_world_ros.robot.description import (
    ARM_DOF, DROID_CONTROL_HZ, DROID_RESET_POSE, finger_to_gripper, GRIPPER_FINGER_TRAVEL,
    gripper_to_finger, MODELS, RobotDescription)

# Franka's published limits, transcribed independently of the module under test.
PUBLISHED_LIMITS = {
    'panda': (
        [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973],
        [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973],
        [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]),
    'fr3': (
        [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159],
        [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159],
        [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
}

# Franka's published joint origins (xyz m, rpy rad) of joint1..joint8.
HALF_PI = math.pi / 2
PUBLISHED_ORIGINS = [
    ((0, 0, 0.333), (0, 0, 0)),
    ((0, 0, 0), (-HALF_PI, 0, 0)),
    ((0, -0.316, 0), (HALF_PI, 0, 0)),
    ((0.0825, 0, 0), (HALF_PI, 0, 0)),
    ((-0.0825, 0.384, 0), (-HALF_PI, 0, 0)),
    ((0, 0, 0), (HALF_PI, 0, 0)),
    ((0.088, 0, 0), (HALF_PI, 0, 0)),
    ((0, 0, 0.107), (0, 0, 0)),
]


def _floats(text):
    return [float(v) for v in text.split()]


def _joints(root):
    return {joint.get('name'): joint for joint in root.iter('joint')}


def test_constants():
    assert ARM_DOF == 7
    assert DROID_CONTROL_HZ == 15.0
    np.testing.assert_allclose(
        DROID_RESET_POSE, [0, -math.pi / 5, 0, -4 * math.pi / 5, 0, 3 * math.pi / 5, 0])
    assert DROID_RESET_POSE.dtype == np.float64
    with pytest.raises(ValueError):
        DROID_RESET_POSE[0] = 1.0
    assert MODELS == ('fr3', 'panda')


def test_default_is_fr3_with_fr3_prefix():
    description = RobotDescription()
    assert description.model == 'fr3'
    assert description.joint_prefix == 'fr3_'
    assert description.joint_names == tuple(f'fr3_joint{i}' for i in range(1, 8))
    assert description.gripper_joint_name == 'fr3_finger_joint'
    assert description.flange_link == 'fr3_link8'
    assert description.base_link == 'fr3_link0'
    assert description == RobotDescription('fr3', 'fr3_')


@pytest.mark.parametrize('kwargs', [{'model': 'panda'}, {'joint_prefix': 'panda_'}])
def test_panda_joint_names(kwargs):
    description = RobotDescription(**kwargs)
    assert description.joint_names == tuple(f'panda_joint{i}' for i in range(1, 8))
    assert description.flange_link == 'panda_link8'


def test_prefix_is_independent_of_limits():
    description = RobotDescription('fr3', joint_prefix='panda_')
    np.testing.assert_array_equal(description.position_upper, PUBLISHED_LIMITS['fr3'][1])
    assert RobotDescription('panda', '').joint_names[0] == 'joint1'
    assert RobotDescription('panda', '').flange_link == 'link8'


@pytest.mark.parametrize('model', ['fr3', 'panda'])
def test_limits_match_published_table(model):
    description = RobotDescription(model)
    lower, upper, velocity = PUBLISHED_LIMITS[model]
    for array, expected in ((description.position_lower, lower),
                            (description.position_upper, upper),
                            (description.velocity_limit, velocity)):
        assert array.dtype == np.float64 and array.shape == (7,)
        np.testing.assert_array_equal(array, expected)
    assert np.all(description.position_lower < description.position_upper)
    assert description.effort_limit.shape == (7,) and np.all(description.effort_limit > 0)


def test_limit_arrays_are_copies():
    description = RobotDescription()
    description.position_lower[0] = 99.0
    assert description.position_lower[0] == PUBLISHED_LIMITS['fr3'][0][0]


@pytest.mark.parametrize('model', ['fr3', 'panda'])
def test_reset_pose_within_limits(model):
    description = RobotDescription(model)
    assert np.all(DROID_RESET_POSE > description.position_lower)
    assert np.all(DROID_RESET_POSE < description.position_upper)


def test_models_differ_in_limits():
    assert not np.array_equal(RobotDescription('fr3').position_lower,
                              RobotDescription('panda').position_lower)


@pytest.mark.parametrize('model, suggestion', [('fr4', 'fr3'), ('FR3', 'fr3'),
                                               ('pandas', 'panda'), ('Panda', 'panda')])
def test_model_typo_suggests_closest(model, suggestion):
    with pytest.raises(ValueError, match=f"'{model}'.*did you mean '{suggestion}'"):
        RobotDescription(model)


@pytest.mark.parametrize('model', ['ur5', 3, None])
def test_bad_model_is_quoted(model):
    with pytest.raises(ValueError, match=f'unknown robot model {model!r}'):
        RobotDescription(model)


@pytest.mark.parametrize('prefix', ['fr3 ', 'a<b', '1arm_', 'fr3-', 'x"y', 5])
def test_bad_prefix_is_quoted(prefix):
    with pytest.raises(ValueError, match='invalid joint_prefix ' + re.escape(repr(prefix))):
        RobotDescription(joint_prefix=prefix)


def test_frozen():
    description = RobotDescription()
    with pytest.raises(dataclasses.FrozenInstanceError):
        description.model = 'panda'


def test_template_ships_in_the_package():
    template = resources.files('ctrl_world_ros.robot') / 'urdf' / 'franka_arm.urdf'
    assert template.is_file()
    assert '${prefix}joint1' in template.read_text(encoding='utf-8')


@pytest.mark.parametrize('model, prefix', [('fr3', None), ('panda', None), ('fr3', 'left_'),
                                           ('panda', '')])
def test_urdf_is_a_complete_tree(model, prefix):
    description = RobotDescription(model, prefix)
    text = description.urdf()
    assert '$' not in text
    root = ET.fromstring(text)
    assert root.tag == 'robot' and root.get('name') == f'droid_{model}'
    p = description.joint_prefix
    links = {link.get('name') for link in root.iter('link')}
    expected_links = {f'{p}link{i}' for i in range(9)} | {
        f'{p}hand', f'{p}left_finger', f'{p}right_finger'}
    assert links == expected_links
    children = [joint.find('child').get('link') for joint in root.iter('joint')]
    parents = {joint.find('parent').get('link') for joint in root.iter('joint')}
    assert sorted(children) == sorted(links - {description.base_link})  # one parent each
    assert parents <= links
    for link in root.iter('link'):
        for tag in ('visual', 'collision'):
            geometry = link.find(f'{tag}/geometry')
            assert geometry is not None, f'{link.get("name")} has no {tag} geometry'
            assert [child.tag for child in geometry] in (['cylinder'], ['box'], ['sphere'])


@pytest.mark.parametrize('model', ['fr3', 'panda'])
def test_urdf_arm_joints(model):
    description = RobotDescription(model)
    joints = _joints(ET.fromstring(description.urdf()))
    p = description.joint_prefix
    for i, name in enumerate(description.joint_names):
        joint = joints[name]
        assert joint.get('type') == 'revolute'
        assert joint.find('parent').get('link') == f'{p}link{i}'
        assert joint.find('child').get('link') == f'{p}link{i + 1}'
        assert _floats(joint.find('axis').get('xyz')) == [0, 0, 1]
        limit = joint.find('limit')
        assert float(limit.get('lower')) == description.position_lower[i]
        assert float(limit.get('upper')) == description.position_upper[i]
        assert float(limit.get('velocity')) == description.velocity_limit[i]
        assert float(limit.get('effort')) == description.effort_limit[i]
    flange = joints[f'{p}joint8']
    assert flange.get('type') == 'fixed'
    assert flange.find('child').get('link') == description.flange_link
    for i, (xyz, rpy) in enumerate(PUBLISHED_ORIGINS):
        origin = joints[f'{p}joint{i + 1}'].find('origin')
        np.testing.assert_allclose(_floats(origin.get('xyz')), xyz, atol=1e-12)
        np.testing.assert_allclose(_floats(origin.get('rpy')), rpy, atol=1e-12)


def test_urdf_gripper_joint():
    description = RobotDescription()
    joints = _joints(ET.fromstring(description.urdf()))
    finger = joints[description.gripper_joint_name]
    assert finger.get('type') == 'prismatic'
    assert float(finger.find('limit').get('lower')) == 0.0
    assert float(finger.find('limit').get('upper')) == GRIPPER_FINGER_TRAVEL == 0.0425
    mimics = [j for j in joints.values() if j.find('mimic') is not None]
    assert [j.find('mimic').get('joint') for j in mimics] == [description.gripper_joint_name]
    hand = joints['fr3_hand_joint']
    assert hand.get('type') == 'fixed'
    assert hand.find('parent').get('link') == description.flange_link


def test_pytorch_kinematics_loads_the_urdf():
    description = RobotDescription('panda')
    data = description.urdf().encode('utf-8')
    names = pk.build_chain_from_urdf(data).get_joint_parameter_names()
    assert set(description.joint_names) | {description.gripper_joint_name} <= set(names)
    serial = pk.build_serial_chain_from_urdf(data, description.flange_link)
    assert tuple(serial.get_joint_parameter_names()) == description.joint_names
    lower, upper = serial.get_joint_limits()
    np.testing.assert_allclose(lower, description.position_lower)
    np.testing.assert_allclose(upper, description.position_upper)


def test_write_urdf(tmp_path):
    description = RobotDescription('panda')
    path = description.write_urdf(tmp_path / 'droid.urdf')
    assert path == tmp_path / 'droid.urdf'
    assert path.read_text(encoding='utf-8') == description.urdf()


def test_gripper_mapping():
    np.testing.assert_allclose(gripper_to_finger(np.array([0.0, 0.5, 1.0, -1.0, 2.0])),
                               [0.0425, 0.02125, 0.0, 0.0425, 0.0])
    np.testing.assert_allclose(finger_to_gripper(np.array([0.0425, 0.0, 0.1])), [0, 1, 0])
    g = np.linspace(0, 1, 11)
    np.testing.assert_allclose(finger_to_gripper(gripper_to_finger(g)), g, atol=1e-12)
