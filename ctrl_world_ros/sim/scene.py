"""MJCF of the reference DROID scene: the arm from the package URDF, a table and objects.

The arm's kinematics (joint origins, axes, limits) are parsed from
:meth:`RobotDescription.urdf` so that the simulator and the URDF / forward kinematics
cannot drift apart; its geometry is the URDF's primitive collision shapes. Masses are
rounded published Franka link masses with inertias computed by MuJoCo from the shapes
(plausible, not identified). Joint damping and friction are zero in the model: the
calibrated tracking controller (:mod:`ctrl_world_ros.sim.controller`) reproduces the
real arm's joint response, friction included.

The gripper is a parallel-jaw stand-in for the Robotiq 2F-85: two fingers on prismatic
joints coupled by an equality constraint and driven by one position actuator (finger
opening 0 .. 0.0425 m, i.e. DROID gripper 1 closed .. 0 open, see
:func:`gripper_to_finger`).

The scene's inventory (:class:`~ctrl_world_ros.sim.vocabulary.SceneSpec`), its colours
and the table geometry are pure data in :mod:`ctrl_world_ros.sim.vocabulary` (no MuJoCo).

World frame = robot base frame (``<prefix>link0``); the table top is the plane z = 0.
Units: metres, radians, kilograms, seconds.
"""

from dataclasses import dataclass
import math
from types import MappingProxyType
from typing import Dict, Tuple
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ctrl_world_ros.robot.description import ARM_DOF, GRIPPER_FINGER_TRAVEL, TCP_OFFSET
from ctrl_world_ros.robot.urdf_parser import parse_urdf, UrdfJoint, UrdfShape  # noqa: F401
from ctrl_world_ros.sim.vocabulary import COLORS, FLOOR_Z, SceneSpec, TABLE_EXTENT, TABLE_TOP_Z

# Rounded published link masses of the Franka arm (kg); the hand is the 2F-85's mass.
_LINK_MASSES = MappingProxyType({
    'link0': 2.8, 'link1': 4.97, 'link2': 0.65, 'link3': 3.23, 'link4': 3.59,
    'link5': 1.23, 'link6': 1.67, 'link7': 0.74, 'link8': 0.05, 'hand': 0.92,
    'left_finger': 0.05, 'right_finger': 0.05,
})
# Reflected rotor inertia of the Franka joints, kg m^2 (plausible round values).
_ARMATURE = (0.2, 0.2, 0.15, 0.15, 0.08, 0.08, 0.08)
_ROBOT_RGBA = '0.93 0.93 0.92 1'
_JOINT_RGBA = '0.25 0.25 0.27 1'
_FINGER_RGBA = '0.15 0.15 0.15 1'

_WRIST_CAMERA_POS = (-0.09, 0.0, 0.08)
_WRIST_TILT_DEG = 28.0
_FINGER_KP = 1500.0
_FINGER_KV = 40.0
_FINGER_FORCE = 70.0


def rpy_to_quat(rpy: Tuple[float, float, float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z), rad, to a MuJoCo quaternion [4] (w, x, y, z)."""
    x, y, z, w = Rotation.from_euler('xyz', rpy).as_quat()
    return np.array([w, x, y, z])


def _vec(values) -> str:
    return ' '.join(repr(float(v)) for v in values)


def _pose(element: ET.Element, xyz, rpy) -> None:
    if any(xyz):
        element.set('pos', _vec(xyz))
    if any(rpy):
        element.set('quat', _vec(rpy_to_quat(rpy)))


def _link_suffix(name: str, prefix: str) -> str:
    return name[len(prefix):] if name.startswith(prefix) else name


def _add_link_geoms(body: ET.Element, link: str, shapes: Tuple[UrdfShape, ...],
                    prefix: str) -> None:
    suffix = _link_suffix(link, prefix)
    mass = _LINK_MASSES.get(suffix, 0.1)
    finger = suffix.endswith('finger')
    for index, shape in enumerate(shapes):
        geom = ET.SubElement(body, 'geom', name=f'{link}_geom{index}', type=shape.kind,
                             size=_vec(shape.size), mass=repr(mass / len(shapes)))
        _pose(geom, shape.xyz, shape.rpy)
        geom.set('class', 'finger' if finger else 'robot')
        if suffix in ('link1', 'link3', 'link5', 'link7'):
            geom.set('rgba', _JOINT_RGBA)


def _arm_xml(worldbody: ET.Element, spec: SceneSpec) -> Dict[str, str]:
    """Add the arm's body tree; return {mimicking joint: mimicked joint}."""
    description = spec.description
    shapes, joints = parse_urdf(description.urdf())
    prefix = description.joint_prefix
    children: Dict[str, list] = {}
    for joint in joints:
        children.setdefault(joint.parent, []).append(joint)
    root_link = description.base_link
    base = ET.SubElement(worldbody, 'body', name=root_link)
    _add_link_geoms(base, root_link, shapes.get(root_link, ()), prefix)
    mimics = {}
    stack = [(base, root_link)]
    arm_names = set(description.joint_names)
    while stack:
        parent_body, parent_link = stack.pop()
        for joint in children.get(parent_link, []):
            body = ET.SubElement(parent_body, 'body', name=joint.child)
            _pose(body, joint.xyz, joint.rpy)
            if joint.kind != 'fixed':
                mj_joint = ET.SubElement(
                    body, 'joint', name=joint.name,
                    type='hinge' if joint.kind == 'revolute' else 'slide',
                    axis=_vec(joint.axis), range=_vec((joint.lower, joint.upper)))
                if joint.name in arm_names:
                    index = description.joint_names.index(joint.name)
                    mj_joint.set('armature', repr(_ARMATURE[index]))
                else:
                    mj_joint.set('class', 'finger_joint')
                if joint.mimic is not None:
                    mimics[joint.name] = joint.mimic
            _add_link_geoms(body, joint.child, shapes.get(joint.child, ()), prefix)
            if joint.child == description.hand_link:
                _add_hand_extras(body, spec)
            stack.append((body, joint.child))
    return mimics


def _add_hand_extras(hand: ET.Element, spec: SceneSpec) -> None:
    prefix = spec.description.joint_prefix
    ET.SubElement(hand, 'site', name=f'{prefix}tcp', pos=_vec((0, 0, TCP_OFFSET)),
                  size='0.005', rgba='1 0 0 0', group='4')
    # Wrist camera: on the side of the gripper towards the arm, looking along the
    # gripper's approach axis (+z) and tilted towards the fingers, which
    # appear at the bottom of the image; image right = hand -y.
    tilt = math.radians(_WRIST_TILT_DEG)
    ET.SubElement(hand, 'camera', name='wrist', mode='fixed', pos=_vec(_WRIST_CAMERA_POS),
                  xyaxes=_vec((0, -1, 0, -math.cos(tilt), 0, math.sin(tilt))),
                  fovy=repr(spec.wrist_fovy))
    # A camera mount block (visual).
    ET.SubElement(hand, 'geom', name=f'{prefix}wrist_camera_geom', type='box',
                  size='0.015 0.045 0.015', pos=_vec((_WRIST_CAMERA_POS[0] - 0.015, 0.0,
                                                      _WRIST_CAMERA_POS[2] - 0.01)),
                  rgba='0.1 0.1 0.1 1',
                  contype='0', conaffinity='0', mass='0.05')


def _bowl(worldbody: ET.Element, spec: SceneSpec) -> None:
    body = ET.SubElement(worldbody, 'body', name='bowl', pos=_vec((0.5, 0.3, 0.0)))
    ET.SubElement(body, 'freejoint', name='bowl_joint')
    rgba = _vec(COLORS['white'])
    radius, height, wall = spec.bowl_inner_radius, spec.bowl_height, 0.008
    # Visual round base; a square collision base (box-box contacts keep it steady).
    ET.SubElement(body, 'geom', name='bowl_base', type='cylinder',
                  size=_vec((radius + wall, 0.005)), pos='0 0 0.005', rgba=rgba,
                  contype='0', conaffinity='0', mass='0.0')
    side = (radius + wall) * math.sqrt(0.5)
    ET.SubElement(body, 'geom', name='bowl_base_collision', type='box',
                  size=_vec((side, side, 0.005)), pos='0 0 0.005', rgba=rgba, group='3',
                  mass='0.12', **{'class': 'object'})
    segments = 16
    half_width = (radius + wall) * math.tan(math.pi / segments) + 0.002
    for index in range(segments):
        angle = 2 * math.pi * index / segments
        centre = (radius + wall / 2) * np.array([math.cos(angle), math.sin(angle)])
        # The walls stand on the base, clear of the table (fewer contacts).
        ET.SubElement(body, 'geom', name=f'bowl_wall{index}', type='box',
                      size=_vec((wall / 2, half_width, (height - 0.004) / 2)),
                      pos=_vec((centre[0], centre[1], 0.004 + (height - 0.004) / 2)),
                      euler=_vec((0, 0, angle)), rgba=rgba, mass=repr(0.2 / segments),
                      **{'class': 'object'})


def _towel(worldbody: ET.Element, spec: SceneSpec) -> None:
    body = ET.SubElement(worldbody, 'body', name='towel', pos=_vec((0.5, -0.3, 0.0)))
    ET.SubElement(body, 'freejoint', name='towel_joint')
    ET.SubElement(body, 'geom', name='towel_geom', type='box',
                  size=_vec((spec.towel_size[0] / 2, spec.towel_size[1] / 2, 0.002)),
                  pos='0 0 0.002', rgba=_vec(COLORS['purple']), mass='0.05',
                  friction='1.2 0.01 0.001', **{'class': 'object'})


def build_scene_xml(spec: SceneSpec = SceneSpec()) -> str:
    """Return the MJCF text of the scene described by ``spec``.

    Bodies: the arm (URDF link names), ``table``, one free body per block (its
    BlockSpec name), ``bowl``, ``towel`` and the visual-only mocap marker ``region``.
    Cameras: ``exterior_1``, ``exterior_2`` (placed per episode by
    :mod:`ctrl_world_ros.sim.cameras`) and ``wrist`` (on the hand).
    Actuators: one torque motor per arm joint (named like the joint, +- the Franka
    effort limit, N m) and ``gripper`` (finger opening position servo, m).
    """
    description = spec.description
    prefix = description.joint_prefix
    mujoco = ET.Element('mujoco', model=f'droid_sim_{description.model}')
    ET.SubElement(mujoco, 'compiler', angle='radian', inertiafromgeom='true',
                  autolimits='true')
    ET.SubElement(mujoco, 'option', timestep=repr(spec.timestep), integrator='implicitfast',
                  cone='elliptic', impratio='10')
    visual = ET.SubElement(mujoco, 'visual')
    ET.SubElement(visual, 'global', offwidth=str(spec.render_width),
                  offheight=str(spec.render_height))
    ET.SubElement(visual, 'quality', shadowsize='0', offsamples='0', numslices='16',
                  numstacks='4', numquads='1')
    ET.SubElement(visual, 'map', znear='0.01', zfar='20')
    ET.SubElement(visual, 'headlight', ambient='0.35 0.35 0.35', diffuse='0.45 0.45 0.45',
                  specular='0.05 0.05 0.05')

    asset = ET.SubElement(mujoco, 'asset')
    ET.SubElement(asset, 'texture', name='floor_tex', type='2d', builtin='checker',
                  rgb1='0.35 0.35 0.37', rgb2='0.30 0.30 0.32', width='64', height='64')
    ET.SubElement(asset, 'material', name='floor_mat', texture='floor_tex',
                  texrepeat='8 8')

    default = ET.SubElement(mujoco, 'default')
    # Collision groups: robot geoms (contype 2) touch the table and objects but not
    # each other; objects and the table (contype 1, conaffinity 3) touch everything.
    robot = ET.SubElement(default, 'default', **{'class': 'robot'})
    ET.SubElement(robot, 'geom', contype='2', conaffinity='0', rgba=_ROBOT_RGBA,
                  condim='3', friction='0.8 0.005 0.0001')
    finger = ET.SubElement(default, 'default', **{'class': 'finger'})
    ET.SubElement(finger, 'geom', contype='2', conaffinity='0', rgba=_FINGER_RGBA,
                  condim='4', friction='1.5 0.02 0.001', solref='0.004 1',
                  solimp='0.95 0.99 0.001')
    finger_joint = ET.SubElement(default, 'default', **{'class': 'finger_joint'})
    ET.SubElement(finger_joint, 'joint', damping='2', armature='0.01')
    obj = ET.SubElement(default, 'default', **{'class': 'object'})
    ET.SubElement(obj, 'geom', contype='1', conaffinity='3', condim='4',
                  friction='1.0 0.01 0.001', solref='0.004 1', solimp='0.95 0.99 0.001')

    worldbody = ET.SubElement(mujoco, 'worldbody')
    ET.SubElement(worldbody, 'light', name='key', directional='true', castshadow='false',
                  pos='0.5 0.5 3', dir='-0.2 -0.2 -1', diffuse='0.55 0.55 0.55')
    ET.SubElement(worldbody, 'geom', name='floor', type='plane', size='4 4 1',
                  pos=_vec((0, 0, FLOOR_Z)), material='floor_mat', contype='1',
                  conaffinity='1')
    (x0, x1), (y0, y1) = TABLE_EXTENT
    ET.SubElement(worldbody, 'geom', name='table', type='box',
                  size=_vec(((x1 - x0) / 2, (y1 - y0) / 2, 0.02)),
                  pos=_vec(((x0 + x1) / 2, (y0 + y1) / 2, TABLE_TOP_Z - 0.02)),
                  rgba='0.62 0.50 0.38 1', contype='1', conaffinity='3',
                  friction='0.8 0.005 0.0001')
    for name in ('exterior_1', 'exterior_2'):
        ET.SubElement(worldbody, 'camera', name=name, mode='fixed', pos='1 0 0.5',
                      xyaxes='0 1 0 -0.5 0 1', fovy=repr(spec.exterior_fovy))

    mimics = _arm_xml(worldbody, spec)

    for block in spec.blocks:
        body = ET.SubElement(worldbody, 'body', name=block.name, pos='0.5 0 0.1')
        ET.SubElement(body, 'freejoint', name=f'{block.name}_joint')
        ET.SubElement(body, 'geom', name=f'{block.name}_geom', type='box',
                      size=_vec([block.size / 2] * 3), rgba=_vec(COLORS[block.color]),
                      mass=repr(block.mass), **{'class': 'object'})
    _bowl(worldbody, spec)
    _towel(worldbody, spec)
    region = ET.SubElement(worldbody, 'body', name='region', mocap='true',
                           pos=_vec((0.5, 0.0, TABLE_TOP_Z)))
    ET.SubElement(region, 'geom', name='region_geom', type='box',
                  size=_vec((spec.region_size / 2, spec.region_size / 2, 0.0005)),
                  pos='0 0 0.0005', rgba=_vec(COLORS['orange']), contype='0',
                  conaffinity='0')

    equality = ET.SubElement(mujoco, 'equality')
    for follower, leader in sorted(mimics.items()):
        ET.SubElement(equality, 'joint', name=f'{follower}_coupling', joint1=follower,
                      joint2=leader, polycoef='0 1 0 0 0', solref='0.004 1',
                      solimp='0.95 0.99 0.001')

    actuator = ET.SubElement(mujoco, 'actuator')
    effort = description.effort_limit
    for index, name in enumerate(description.joint_names):
        ET.SubElement(actuator, 'motor', name=name, joint=name, gear='1',
                      ctrlrange=_vec((-effort[index], effort[index])))
    ET.SubElement(actuator, 'position', name='gripper',
                  joint=description.gripper_joint_name, kp=repr(_FINGER_KP),
                  kv=repr(_FINGER_KV), ctrlrange=_vec((0.0, GRIPPER_FINGER_TRAVEL)),
                  forcerange=_vec((-_FINGER_FORCE, _FINGER_FORCE)))
    contact = ET.SubElement(mujoco, 'contact')
    ET.SubElement(contact, 'exclude', body1=f'{prefix}left_finger',
                  body2=f'{prefix}right_finger')
    ET.indent(mujoco)
    return ET.tostring(mujoco, encoding='unicode')


@dataclass(frozen=True)
class SceneIndex:
    """Indices into a compiled scene's model (all read-only ints or int tuples).

    Attributes:
        arm_qpos: qpos addresses of the 7 arm joints.
        arm_dof: dof (qvel) addresses of the 7 arm joints.
        arm_actuators: actuator ids of the 7 arm motors.
        finger_qpos: qpos address of the driven finger joint.
        finger_dof: dof addresses of both finger joints.
        gripper_actuator: actuator id of the gripper servo.
        flange_body: body id of the flange (link8).
        tcp_site: site id of the grasp point.
        finger_geoms: geom ids of the (left, right) finger pads.
        object_bodies: body id of every free object, by name.
        object_qpos: qpos address of every free object's free joint, by name.
        object_geoms: geom ids of every free object, by name.
        region_mocap: mocap index of the region marker.
        cameras: camera id by name.

    """

    arm_qpos: Tuple[int, ...]
    arm_dof: Tuple[int, ...]
    arm_actuators: Tuple[int, ...]
    finger_qpos: int
    finger_dof: Tuple[int, ...]
    gripper_actuator: int
    flange_body: int
    tcp_site: int
    finger_geoms: Tuple[Tuple[int, ...], Tuple[int, ...]]
    object_bodies: Dict[str, int]
    object_qpos: Dict[str, int]
    object_geoms: Dict[str, Tuple[int, ...]]
    region_mocap: int
    cameras: Dict[str, int]


def index_scene(model, spec: SceneSpec) -> SceneIndex:
    """Look up the ids and addresses of a model compiled from :func:`build_scene_xml`."""
    description = spec.description
    prefix = description.joint_prefix

    def joint(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def body(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)

    arm_joints = [joint(name) for name in description.joint_names]
    finger_joints = [joint(description.gripper_joint_name),
                     joint(f'{description.gripper_joint_name}_mimic')]
    objects = [block.name for block in spec.blocks] + ['bowl', 'towel']
    object_bodies = {name: body(name) for name in objects}

    def body_geoms(body_id: int) -> Tuple[int, ...]:
        return tuple(int(g) for g in np.flatnonzero(model.geom_bodyid == body_id))

    return SceneIndex(
        arm_qpos=tuple(int(model.jnt_qposadr[j]) for j in arm_joints),
        arm_dof=tuple(int(model.jnt_dofadr[j]) for j in arm_joints),
        arm_actuators=tuple(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            for name in description.joint_names),
        finger_qpos=int(model.jnt_qposadr[finger_joints[0]]),
        finger_dof=tuple(int(model.jnt_dofadr[j]) for j in finger_joints),
        gripper_actuator=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, 'gripper'),
        flange_body=body(description.flange_link),
        tcp_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f'{prefix}tcp'),
        finger_geoms=(body_geoms(body(f'{prefix}left_finger')),
                      body_geoms(body(f'{prefix}right_finger'))),
        object_bodies=object_bodies,
        object_qpos={name: int(model.jnt_qposadr[model.body_jntadr[object_bodies[name]]])
                     for name in objects},
        object_geoms={name: body_geoms(object_bodies[name]) for name in objects},
        region_mocap=int(model.body_mocapid[body('region')]),
        cameras={name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
                 for name in ('exterior_1', 'exterior_2', 'wrist')},
    )


def compile_scene(spec: SceneSpec = SceneSpec()):
    """Compile the scene; return (mujoco.MjModel, SceneIndex)."""
    model = mujoco.MjModel.from_xml_string(build_scene_xml(spec))
    index = index_scene(model, spec)
    if len(index.arm_dof) != ARM_DOF or min(index.arm_dof) < 0:
        raise RuntimeError('the generated scene lacks an arm joint')
    return model, index
