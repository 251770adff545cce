"""ROS message <-> numpy conversions of the robot nodes (no node logic).

Outputs: camera images (rgb8 / bgra8), a pinhole ``CameraInfo`` (stand-in or given K),
``JointState``, ``PoseStamped`` from xyz + scipy euler 'xyz', ``Clock``, stamps.
Inputs: ``Float64MultiArray`` and ``JointTrajectory`` commands to float64 arrays
(shape checks are left to the command buffer, which refuses wrong lengths and NaN / Inf
with a reason).
"""

import math
from typing import Optional, Sequence, Tuple

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
import numpy as np
from rosgraph_msgs.msg import Clock
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64MultiArray, Header
from trajectory_msgs.msg import JointTrajectory

from ctrl_world_ros.robot.description import finger_to_gripper

ENCODINGS = ('rgb8', 'bgra8')
"""Image encodings the node publishes."""

HORIZONTAL_FOV_DEG = 100.0
"""Horizontal field of view of the published pinhole model: about a ZED 2 at HD720.

A world model has no camera calibration; this is a plausible stand-in so that tools that
need a ``CameraInfo`` work. Do not use it for metric reconstruction.
"""

GRIPPER_PSEUDO_JOINT = 'gripper'
"""A ``JointTrajectory`` joint name whose positions are DROID gripper values (0 .. 1)."""

NS_PER_S = 1_000_000_000


def stamp(time_ns: int) -> Time:
    """Return a ``builtin_interfaces/Time`` for ``time_ns`` nanoseconds (>= 0)."""
    seconds, nanoseconds = divmod(int(time_ns), NS_PER_S)
    return Time(sec=seconds, nanosec=nanoseconds)


def stamp_to_ns(time: Time) -> int:
    """Return a ``builtin_interfaces/Time`` as integer nanoseconds."""
    return int(time.sec) * NS_PER_S + int(time.nanosec)


def header(time_ns: int, frame_id: str) -> Header:
    """Return a ``std_msgs/Header`` with this stamp and frame."""
    return Header(stamp=stamp(time_ns), frame_id=frame_id)


def image_message(view: np.ndarray, encoding: str, time_ns: int, frame_id: str) -> Image:
    """Encode one [H, W, 3] uint8 RGB view as a ``sensor_msgs/Image`` (rgb8 or bgra8)."""
    view = np.asarray(view)
    if view.ndim != 3 or view.shape[2] != 3 or view.dtype != np.uint8:
        raise ValueError(f'a view must be uint8 [H, W, 3] RGB, got {view.dtype} {view.shape}')
    if encoding == 'rgb8':
        pixels = np.ascontiguousarray(view)
    elif encoding == 'bgra8':
        pixels = np.empty(view.shape[:2] + (4,), np.uint8)
        pixels[..., :3] = view[..., ::-1]
        pixels[..., 3] = 255
    else:
        raise ValueError(f'encoding must be one of {ENCODINGS}, got {encoding!r}')
    height, width, channels = pixels.shape
    message = Image(header=header(time_ns, frame_id), height=height, width=width,
                    encoding=encoding, is_bigendian=0, step=width * channels)
    message.data = pixels.tobytes()
    return message


def image_to_rgb(message: Image) -> np.ndarray:
    """Decode an rgb8 or bgra8 ``sensor_msgs/Image`` to [H, W, 3] uint8 RGB."""
    channels = {'rgb8': 3, 'bgra8': 4}.get(message.encoding)
    if channels is None:
        raise ValueError(f'encoding must be one of {ENCODINGS}, got {message.encoding!r}')
    rows = np.frombuffer(bytes(message.data), np.uint8).reshape(message.height, message.step)
    pixels = rows[:, :message.width * channels].reshape(message.height, message.width,
                                                        channels)
    return np.ascontiguousarray(pixels[..., :3] if channels == 3 else pixels[..., 2::-1])


def pinhole_intrinsics(height: int, width: int,
                       horizontal_fov_deg: float = HORIZONTAL_FOV_DEG) -> np.ndarray:
    """Return the 3x3 camera matrix K of a square-pixel pinhole with its centre mid-image."""
    focal = (width / 2.0) / math.tan(math.radians(horizontal_fov_deg) / 2.0)
    return np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])


def camera_info_message(height: int, width: int, time_ns: int, frame_id: str,
                        k: Optional[np.ndarray] = None) -> CameraInfo:
    """Return the ``CameraInfo`` of a rectified pinhole view (no distortion, R = I).

    ``k`` is the 3x3 camera matrix (a simulator's true one); None gives the stand-in of
    ``HORIZONTAL_FOV_DEG`` (a world model has no calibration).
    """
    k = pinhole_intrinsics(height, width) if k is None else np.asarray(k, np.float64)
    if k.shape != (3, 3):
        raise ValueError(f'k must be a 3x3 camera matrix, got shape {k.shape}')
    projection = np.zeros((3, 4))
    projection[:, :3] = k
    return CameraInfo(header=header(time_ns, frame_id), height=height, width=width,
                      distortion_model='plumb_bob', d=[0.0] * 5, k=k.reshape(-1).tolist(),
                      r=np.eye(3).reshape(-1).tolist(), p=projection.reshape(-1).tolist())


def joint_state_message(names: Sequence[str], positions: Sequence[float],
                        velocities: Sequence[float], time_ns: int) -> JointState:
    """Return a ``JointState`` (positions rad or m, velocities rad/s or m/s; no efforts)."""
    if not len(names) == len(positions) == len(velocities):
        raise ValueError(f'{len(names)} names, {len(positions)} positions and '
                         f'{len(velocities)} velocities')
    return JointState(header=header(time_ns, ''), name=list(names),
                      position=[float(v) for v in positions],
                      velocity=[float(v) for v in velocities])


def quaternion_from_euler_xyz(euler_xyz: Sequence[float]) -> np.ndarray:
    """Return the unit quaternion (x, y, z, w) of scipy euler 'xyz' angles (rad)."""
    return Rotation.from_euler('xyz', np.asarray(euler_xyz, np.float64)).as_quat()


def pose_message(pose: Sequence[float], time_ns: int, frame_id: str) -> PoseStamped:
    """Return a ``PoseStamped`` from [>= 6] xyz (m) + euler 'xyz' (rad) (+ ignored extras)."""
    pose = np.asarray(pose, np.float64)
    message = PoseStamped(header=header(time_ns, frame_id))
    message.pose.position.x, message.pose.position.y, message.pose.position.z = (
        float(v) for v in pose[:3])
    x, y, z, w = (float(v) for v in quaternion_from_euler_xyz(pose[3:6]))
    message.pose.orientation.x, message.pose.orientation.y = x, y
    message.pose.orientation.z, message.pose.orientation.w = z, w
    return message


def clock_message(time_ns: int) -> Clock:
    """Return a ``rosgraph_msgs/Clock`` at ``time_ns``."""
    return Clock(clock=stamp(time_ns))


def float_array(message: Float64MultiArray) -> np.ndarray:
    """Return the values of a ``Float64MultiArray`` (after ``layout.data_offset``)."""
    return np.asarray(message.data, np.float64)[int(message.layout.data_offset):]


def trajectory_chunk(message: JointTrajectory, arm_joints: Sequence[str],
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
