"""DROID action semantics: joint-velocity commands and gripper positions (numpy).

DROID's ``RobotEnv.step(action)`` with ``action_space='joint_velocity'`` and
``gripper_action_space='position'`` takes an 8-vector: 7 DROID-normalised joint
velocities followed by the absolute gripper position (0 open .. 1 closed). A velocity
vector whose largest element exceeds 1 in magnitude is rescaled so that it is 1, and
the arm's target for the next control step is the measured joint position plus
``MAX_JOINT_DELTA_RAD`` times the normalised velocity.

The real arm does not reach that target within a step: on the DROID samples the
measured joint change per 15 Hz step is about 0.048 x velocity, i.e. about 24 % of
the commanded 0.2 x velocity. The adapters in :mod:`ctrl_world_ros.robot.adapters`
model that lag.
"""

from typing import Tuple

import numpy as np

ARM_DOF = 7
"""Number of arm joints (joint-velocity elements of a DROID action)."""

ACTION_DIM = ARM_DOF + 1
"""Length of a DROID joint-velocity action: 7 velocities + 1 gripper position."""

MAX_JOINT_DELTA_RAD = 0.2
"""Joint-position offset of the target per unit of normalised velocity, rad per step."""

CONTROL_HZ = 15.0
"""DROID control rate, Hz (one action per 1/15 s step)."""

RAD_PER_S_PER_UNIT = MAX_JOINT_DELTA_RAD * CONTROL_HZ
"""Commanded target rate of one normalised velocity unit: 0.2 rad / (1/15 s) = 3 rad/s."""

NS_PER_S = 1_000_000_000
"""Nanoseconds per second (stamps and log times are integer ns)."""


def step_time_ns(start_ns: int, step: int) -> int:
    """Return the time of control step ``step`` of an episode starting at ``start_ns``, ns."""
    return int(start_ns) + int(round(step * NS_PER_S / CONTROL_HZ))


def _check_array(x: np.ndarray, name: str, last_dims: Tuple[int, ...]) -> np.ndarray:
    """Return ``x`` as float64 after checking its last dimension and finiteness."""
    array = np.asarray(x, dtype=np.float64)
    if array.ndim == 0 or array.shape[-1] not in last_dims:
        expected = ' or '.join(str(d) for d in last_dims)
        raise ValueError(f'{name} must have shape [..., {expected}], got shape '
                         f'{list(array.shape)}')
    _check_finite(array, name)
    return array


def _check_finite(array: np.ndarray, name: str) -> None:
    """Raise ValueError quoting the first index of a NaN or Inf in ``array``."""
    bad = ~np.isfinite(array)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f'{name} holds NaN or Inf at index {index} (shape '
                         f'{list(array.shape)})')


def normalize_joint_velocity(v: np.ndarray) -> np.ndarray:
    """Rescale DROID velocities [..., 7] (or the 7 of [..., 8]) as DROID does.

    Each vector whose largest |element| exceeds 1 is divided by that value; other
    vectors are unchanged. For an 8-vector action the gripper element is kept.

    Raises:
        ValueError: the last dimension is not 7 or 8, or ``v`` holds NaN or Inf.

    """
    array = _check_array(v, 'joint velocity', (ARM_DOF, ACTION_DIM))
    joints = array[..., :ARM_DOF]
    peak = np.max(np.abs(joints), axis=-1, keepdims=True)
    scale = np.where(peak > 1.0, peak, 1.0)
    out = array.copy()
    out[..., :ARM_DOF] = joints / scale
    return out


def joint_position_target(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Return the DROID joint target [..., 7], rad: q + 0.2 * normalize(v).

    Args:
        q: measured joint positions [..., 7], rad.
        v: DROID-normalised joint velocities [..., 7] (or actions [..., 8]); broadcast
            against ``q``.

    Raises:
        ValueError: a wrong last dimension, NaN or Inf, or shapes that do not broadcast.

    """
    q = _check_array(q, 'joint position', (ARM_DOF,))
    v = normalize_joint_velocity(v)[..., :ARM_DOF]
    try:
        return q + MAX_JOINT_DELTA_RAD * v
    except ValueError as error:
        raise ValueError(f'joint position shape {list(q.shape)} and joint velocity shape '
                         f'{list(v.shape)} do not broadcast') from error


def droid_to_rad_per_s(v: np.ndarray) -> np.ndarray:
    """Commanded target rate [..., 7], rad/s, of DROID velocities [..., 7].

    The target moves 0.2 rad per 1/15 s step per unit, i.e. 3 rad/s per unit, after
    DROID's normalisation. The real arm moves only about 24 % of that (see module doc).

    Raises:
        ValueError: the last dimension is not 7, or ``v`` holds NaN or Inf.

    """
    v = _check_array(v, 'joint velocity', (ARM_DOF,))
    return normalize_joint_velocity(v) * RAD_PER_S_PER_UNIT


def rad_per_s_to_droid(w: np.ndarray) -> np.ndarray:
    """DROID-normalised velocities [..., 7] whose target rate is ``w`` [..., 7], rad/s.

    The inverse of :func:`droid_to_rad_per_s`: w / 3 rad/s, then DROID's normalisation
    (a vector faster than 3 rad/s on some joint keeps its direction, not its speed).

    Raises:
        ValueError: the last dimension is not 7, or ``w`` holds NaN or Inf.

    """
    w = _check_array(w, 'joint rate', (ARM_DOF,))
    return normalize_joint_velocity(w / RAD_PER_S_PER_UNIT)


def split_droid_action(a: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Split DROID actions [..., 8] into velocities [..., 7] and gripper positions [...].

    Neither part is normalised or clipped here.

    Raises:
        ValueError: the last dimension is not 8, or ``a`` holds NaN or Inf.

    """
    a = _check_array(a, 'DROID action', (ACTION_DIM,))
    return a[..., :ARM_DOF].copy(), a[..., ARM_DOF].copy()


def clip_gripper_position(g: np.ndarray) -> np.ndarray:
    """Clip gripper positions [...] to [0, 1] (0 open .. 1 closed), float64.

    Raises:
        ValueError: ``g`` holds NaN or Inf.

    """
    g = np.asarray(g, dtype=np.float64)
    _check_finite(g, 'gripper position')
    return np.clip(g, 0.0, 1.0)
