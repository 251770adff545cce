"""Command messages to arrays: ``Float64MultiArray`` and chunk ``JointTrajectory`` (no rclpy).

The messages may be rclpy messages (the robot nodes) or messages decoded from an MCAP file
(the open-loop replay): only their fields are read.
"""

import math
from typing import Any, Optional, Sequence, Tuple

import numpy as np

from ctrl_world_ros.robot.description import finger_to_gripper

GRIPPER_PSEUDO_JOINT = 'gripper'
"""A ``JointTrajectory`` joint name whose positions are DROID gripper values (0 .. 1)."""


def float_array(message: Any) -> np.ndarray:
    """Return the values of a ``Float64MultiArray`` (after ``layout.data_offset``)."""
    return np.asarray(message.data, np.float64)[int(message.layout.data_offset):]


def trajectory_chunk(message: Any, arm_joints: Sequence[str],
                     finger_joint: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Return (velocities [N, 7], gripper [N] or None) of a chunk ``JointTrajectory``.

    Each point is one control step. The 7 arm velocities are taken by joint name from
    ``velocities`` (``joint_names`` must hold the 7 arm joints; an empty ``joint_names``
    means exactly the 7 arm joints in order). The gripper comes from ``positions`` of the
    finger joint (opening in m, as on /joint_states, converted with ``finger_to_gripper``)
    or of the pseudo-joint ``'gripper'`` (DROID 0 open .. 1 closed); None when neither is
    named.
    ``time_from_start`` is not used.

    Raises:
        ValueError: unknown or missing joints, wrong lengths, no points.

    """
    names = list(message.joint_names) or list(arm_joints)
    if len(set(names)) != len(names):
        raise ValueError(f'joint_names repeat a joint: {names}')
    missing = [name for name in arm_joints if name not in names]
    extra = [name for name in names if name not in arm_joints
             and name not in (finger_joint, GRIPPER_PSEUDO_JOINT)]
    if missing or extra:
        raise ValueError(f'joint_names must hold the arm joints {list(arm_joints)} and '
                         f'optionally {finger_joint!r} or {GRIPPER_PSEUDO_JOINT!r}; missing '
                         f'{missing}, unknown {extra}')
    gripper_names = [name for name in (finger_joint, GRIPPER_PSEUDO_JOINT) if name in names]
    if len(gripper_names) > 1:
        raise ValueError(f'name either {finger_joint!r} or {GRIPPER_PSEUDO_JOINT!r}, not both')
    if not message.points:
        raise ValueError('the trajectory has no points')
    columns = [names.index(name) for name in arm_joints]
    velocities, grippers = [], []
    for index, point in enumerate(message.points):
        if len(point.velocities) != len(names):
            raise ValueError(f'point {index} has {len(point.velocities)} velocities for '
                             f'{len(names)} joint names')
        velocities.append(np.asarray(point.velocities, np.float64)[columns])
        if gripper_names:
            if len(point.positions) != len(names):
                raise ValueError(f'point {index} has {len(point.positions)} positions for '
                                 f'{len(names)} joint names (the gripper needs positions)')
            value = float(point.positions[names.index(gripper_names[0])])
            if gripper_names[0] == finger_joint and math.isfinite(value):
                value = float(finger_to_gripper(value))
            grippers.append(value)
    return np.stack(velocities), (np.asarray(grippers) if gripper_names else None)
