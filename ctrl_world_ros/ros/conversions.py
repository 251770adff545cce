"""ROS message <-> numpy conversions of the robot nodes (no node logic).

Outputs: camera images (rgb8 / bgra8), a pinhole ``CameraInfo`` (stand-in or given K),
``JointState``, ``PoseStamped`` from xyz + scipy euler 'xyz', ``Clock``, stamps.
Inputs: ``Float64MultiArray`` and ``JointTrajectory`` commands to float64 arrays
(``ctrl_world_ros.rollout.command_messages``, plain Python so that the replay of recorded
messages uses them too; shape checks are left to the command buffer, which refuses wrong
lengths and NaN / Inf with a reason).
"""

from typing import Optional, Sequence

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
import numpy as np
from rosgraph_msgs.msg import Clock
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header

from ctrl_world_ros.robot.actions import NS_PER_S
from ctrl_world_ros.robot.camera import (  # noqa: F401 (part of this module's interface)
    HORIZONTAL_FOV_DEG, pinhole_intrinsics)
from ctrl_world_ros.rollout.command_messages import (  # noqa: F401 (as above)
    float_array, GRIPPER_PSEUDO_JOINT, trajectory_chunk)

ENCODINGS = ('rgb8', 'bgra8')
"""Image encodings the node publishes."""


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
