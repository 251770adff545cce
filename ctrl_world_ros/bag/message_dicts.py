"""Episode messages as plain dicts, for writers that run without rclpy.

:class:`ctrl_world_ros.bag.EpisodeWriter` encodes these dicts to CDR with the installed
``.msg`` definitions, so a process that never imports rclpy (the dataset generator, the
bag tools) writes the same bytes the ROS nodes publish. Units follow the node: joint
positions rad (finger m), velocities rad/s, poses xyz m + quaternion, times in ns of sim
time.
"""

from typing import Dict, Mapping, Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ctrl_world_ros.robot.actions import NS_PER_S


def stamp(time_ns: int) -> Dict[str, int]:
    """Return a ``builtin_interfaces/Time`` dict for ``time_ns`` >= 0."""
    if time_ns < 0:
        raise ValueError(f'time must be >= 0 ns, got {time_ns}')
    seconds, nanoseconds = divmod(int(time_ns), NS_PER_S)
    return {'sec': seconds, 'nanosec': nanoseconds}


def header(time_ns: int, frame_id: str = '') -> Dict:
    """Return a ``std_msgs/Header`` dict."""
    return {'stamp': stamp(time_ns), 'frame_id': frame_id}


def image(rgb: np.ndarray, time_ns: int, frame_id: str) -> Dict:
    """Return an rgb8 ``sensor_msgs/Image`` dict of one [H, W, 3] uint8 view."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f'a view must be uint8 [H, W, 3] RGB, got {rgb.dtype} {rgb.shape}')
    height, width = rgb.shape[:2]
    return {'header': header(time_ns, frame_id), 'height': height, 'width': width,
            'encoding': 'rgb8', 'is_bigendian': 0, 'step': 3 * width,
            'data': np.ascontiguousarray(rgb).reshape(-1)}


def camera_info(fields: Mapping, time_ns: int, frame_id: str) -> Dict:
    """Return a ``sensor_msgs/CameraInfo`` dict from K/D/R/P fields (see sim cameras)."""
    message = {key: fields[key] for key in ('width', 'height', 'distortion_model', 'd', 'k',
                                            'r', 'p')}
    message['header'] = header(time_ns, frame_id)
    return message


def joint_state(names: Sequence[str], positions: Sequence[float],
                velocities: Sequence[float], time_ns: int) -> Dict:
    """Return a ``sensor_msgs/JointState`` dict (no efforts)."""
    if not len(names) == len(positions) == len(velocities):
        raise ValueError(f'{len(names)} names, {len(positions)} positions and '
                         f'{len(velocities)} velocities')
    return {'header': header(time_ns), 'name': list(names),
            'position': np.asarray(positions, np.float64),
            'velocity': np.asarray(velocities, np.float64), 'effort': np.zeros(0)}


def pose(pose_xyz_euler: Sequence[float], time_ns: int, frame_id: str) -> Dict:
    """Return a ``geometry_msgs/PoseStamped`` dict from xyz (m) + euler 'xyz' (rad)."""
    values = np.asarray(pose_xyz_euler, np.float64)
    x, y, z, w = Rotation.from_euler('xyz', values[3:6]).as_quat()
    return {'header': header(time_ns, frame_id),
            'pose': {'position': {'x': values[0], 'y': values[1], 'z': values[2]},
                     'orientation': {'x': x, 'y': y, 'z': z, 'w': w}}}


def clock(time_ns: int) -> Dict:
    """Return a ``rosgraph_msgs/Clock`` dict."""
    return {'clock': stamp(time_ns)}


def string(text: str) -> Dict:
    """Return a ``std_msgs/String`` dict."""
    return {'data': str(text)}


def float_array(values: Sequence[float], label: Optional[str] = None) -> Dict:
    """Return a ``std_msgs/Float64MultiArray`` dict (one dimension, labelled if given)."""
    values = np.asarray(values, np.float64).reshape(-1)
    dims = [] if label is None else [{'label': label, 'size': values.size,
                                      'stride': values.size}]
    return {'layout': {'dim': dims, 'data_offset': 0}, 'data': values}
