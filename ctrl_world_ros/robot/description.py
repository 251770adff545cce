"""The DROID arm: Franka FR3 or Panda joint names, limits and URDF (no rclpy).

DROID robots are a Franka Panda or FR3 arm with a Robotiq 2F-85 gripper. Both arms
share one kinematic chain (the URDF template ``robot/urdf/franka_arm.urdf``); they
differ in joint limits. Joint and link names carry a prefix: ``fr3_`` (franka_ros2
Jazzy) or ``panda_`` (older set-ups).
"""

from dataclasses import dataclass
import difflib
from importlib import resources
import math
from pathlib import Path
import re
import string
from types import MappingProxyType
from typing import Mapping, NamedTuple, Optional, Tuple, Union

import numpy as np

ARM_DOF = 7
"""Number of arm joints."""

DROID_CONTROL_HZ = 15.0
"""DROID control rate, Hz."""

DROID_RESET_POSE = np.array(
    [0.0, -math.pi / 5, 0.0, -4 * math.pi / 5, 0.0, 3 * math.pi / 5, 0.0])
"""DROID reset joint positions [7], rad (read-only)."""
DROID_RESET_POSE.setflags(write=False)

GRIPPER_FINGER_TRAVEL = 0.0425
"""Travel of one finger of the 2F-85 stand-in, m: ``finger_joint = (1 - g) * travel``."""

GRIPPER_FINGER_VELOCITY = 0.15
"""Nominal finger speed of the gripper stand-in, m/s."""

GRIPPER_FINGER_EFFORT = 235.0
"""Nominal grip force of the gripper stand-in (2F-85 maximum), N."""

_URDF_PACKAGE = 'ctrl_world_ros.robot'
_URDF_TEMPLATE = ('urdf', 'franka_arm.urdf')
_PREFIX_PATTERN = re.compile(r'[A-Za-z_][A-Za-z0-9_]*')


class _ArmLimits(NamedTuple):
    """Franka's published per-joint limits of one arm model (rad, rad/s, N m)."""

    position_lower: Tuple[float, ...]
    position_upper: Tuple[float, ...]
    velocity: Tuple[float, ...]
    effort: Tuple[float, ...]


_FRANKA_EFFORT = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)

_ARM_LIMITS: Mapping[str, _ArmLimits] = MappingProxyType({
    'fr3': _ArmLimits(
        position_lower=(-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159),
        position_upper=(2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159),
        velocity=(2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26),
        effort=_FRANKA_EFFORT),
    'panda': _ArmLimits(
        position_lower=(-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973),
        position_upper=(2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973),
        velocity=(2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61),
        effort=_FRANKA_EFFORT),
})

MODELS = tuple(sorted(_ARM_LIMITS))
"""Supported arm models."""

TCP_OFFSET = 0.145
"""Distance of the grasp point (middle of the finger pads) from the flange along z, m."""

FINGER_CLOSING_AXIS = (0.0, 1.0, 0.0)
"""Direction the fingers move along, in the flange frame (the URDF's finger joint axis)."""

FINGER_PAD_HALF_LENGTH = 0.01
"""Half the finger pads' length across the closing axis (flange x), m (the URDF's boxes)."""


def gripper_to_finger(gripper: Union[float, np.ndarray]) -> Union[float, np.ndarray]:
    """Map DROID gripper position (0 open .. 1 closed) to the finger joint, m.

    Values outside [0, 1] are clipped.
    """
    return (1.0 - np.clip(gripper, 0.0, 1.0)) * GRIPPER_FINGER_TRAVEL


def finger_to_gripper(finger: Union[float, np.ndarray]) -> Union[float, np.ndarray]:
    """Map the finger joint (m, 0 .. 0.0425) to DROID gripper position (0 open .. 1 closed).

    Values outside the joint range are clipped.
    """
    return 1.0 - np.clip(finger, 0.0, GRIPPER_FINGER_TRAVEL) / GRIPPER_FINGER_TRAVEL


def _read_urdf_template() -> str:
    resource = resources.files(_URDF_PACKAGE)
    for part in _URDF_TEMPLATE:
        resource = resource / part
    return resource.read_text(encoding='utf-8')


@dataclass(frozen=True)
class RobotDescription:
    """The DROID arm: a Franka model and the prefix of its joint and link names.

    Attributes:
        model: 'fr3' or 'panda' (same kinematics, different joint limits).
        joint_prefix: prefix of every joint and link name; None means f'{model}_'.
            Letters, digits and underscores, or '' for no prefix.

    """

    model: str = 'fr3'
    joint_prefix: Optional[str] = None

    def __post_init__(self) -> None:
        """Validate the fields and resolve the default prefix."""
        if not isinstance(self.model, str) or self.model not in _ARM_LIMITS:
            hint = ''
            if isinstance(self.model, str):
                close = difflib.get_close_matches(self.model.lower(), MODELS, n=1)
                hint = f'; did you mean {close[0]!r}?' if close else ''
            raise ValueError(
                f'unknown robot model {self.model!r}{hint} (choices: '
                f'{", ".join(repr(m) for m in MODELS)})')
        if self.joint_prefix is None:
            object.__setattr__(self, 'joint_prefix', f'{self.model}_')
        elif not isinstance(self.joint_prefix, str) or (
                self.joint_prefix and not _PREFIX_PATTERN.fullmatch(self.joint_prefix)):
            raise ValueError(
                f'invalid joint_prefix {self.joint_prefix!r}: use letters, digits and '
                "underscores, not starting with a digit (e.g. 'fr3_' or 'panda_'), or ''")

    @property
    def _limits(self) -> _ArmLimits:
        return _ARM_LIMITS[self.model]

    @property
    def joint_names(self) -> Tuple[str, ...]:
        """Names of the 7 arm joints, base to flange, e.g. ('fr3_joint1', ...)."""
        return tuple(f'{self.joint_prefix}joint{i}' for i in range(1, ARM_DOF + 1))

    @property
    def gripper_joint_name(self) -> str:
        """Name of the prismatic finger joint (m, 0 closed .. 0.0425 open)."""
        return f'{self.joint_prefix}finger_joint'

    @property
    def base_link(self) -> str:
        """Name of the robot base link, the frame of DROID's cartesian_position."""
        return f'{self.joint_prefix}link0'

    @property
    def flange_link(self) -> str:
        """Name of the flange link, whose pose is DROID's cartesian_position."""
        return f'{self.joint_prefix}link8'

    @property
    def hand_link(self) -> str:
        """Name of the gripper body link (fixed to the flange)."""
        return f'{self.joint_prefix}hand'

    @property
    def position_lower(self) -> np.ndarray:
        """Lower joint position limits [7], rad (a new float64 array)."""
        return np.array(self._limits.position_lower, dtype=np.float64)

    @property
    def position_upper(self) -> np.ndarray:
        """Upper joint position limits [7], rad (a new float64 array)."""
        return np.array(self._limits.position_upper, dtype=np.float64)

    @property
    def velocity_limit(self) -> np.ndarray:
        """Joint speed limits [7], rad/s (a new float64 array)."""
        return np.array(self._limits.velocity, dtype=np.float64)

    @property
    def effort_limit(self) -> np.ndarray:
        """Joint torque limits [7], N m (a new float64 array)."""
        return np.array(self._limits.effort, dtype=np.float64)

    def urdf(self) -> str:
        """Return the URDF text with this prefix and model's limits filled in."""
        limits = self._limits
        values = {
            'robot_name': f'droid_{self.model}',
            'prefix': self.joint_prefix,
            'finger_upper': repr(GRIPPER_FINGER_TRAVEL),
            'finger_velocity': repr(GRIPPER_FINGER_VELOCITY),
            'finger_effort': repr(GRIPPER_FINGER_EFFORT),
        }
        for i in range(ARM_DOF):
            values[f'joint{i + 1}_lower'] = repr(limits.position_lower[i])
            values[f'joint{i + 1}_upper'] = repr(limits.position_upper[i])
            values[f'joint{i + 1}_velocity'] = repr(limits.velocity[i])
            values[f'joint{i + 1}_effort'] = repr(limits.effort[i])
        return string.Template(_read_urdf_template()).substitute(values)

    def write_urdf(self, path: Union[str, Path]) -> Path:
        """Write :meth:`urdf` to ``path`` (UTF-8) and return the path."""
        path = Path(path)
        path.write_text(self.urdf(), encoding='utf-8')
        return path
