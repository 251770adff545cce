"""Default topics of a recorded episode: names, message types and offered QoS.

These are the defaults of the ROS interface (DESIGN section 3; every name is a parameter
of the node, so a recorder takes the names it is given and uses these only as defaults).
"""

from dataclasses import dataclass
from typing import Tuple

from ctrl_world_ros.bag.msg_definitions import split_type_name
from ctrl_world_ros.bag.qos import qos_preset

EXTERIOR_1_IMAGE = '/exterior_1/image'
EXTERIOR_2_IMAGE = '/exterior_2/image'
WRIST_IMAGE = '/wrist/image'
EXTERIOR_1_CAMERA_INFO = '/exterior_1/camera_info'
EXTERIOR_2_CAMERA_INFO = '/exterior_2/camera_info'
WRIST_CAMERA_INFO = '/wrist/camera_info'
JOINT_STATES = '/joint_states'
CARTESIAN_POSE = '/droid/cartesian_pose'
CLOCK = '/clock'
INSTRUCTION = '/droid/instruction'
JOINT_VELOCITY_COMMANDS = '/joint_velocity_controller/commands'
GRIPPER_COMMANDS = '/gripper_controller/commands'
ACTION = '/droid/action'
ACTION_CHUNK = '/droid/action_chunk'

IMAGE_TOPICS = (EXTERIOR_1_IMAGE, EXTERIOR_2_IMAGE, WRIST_IMAGE)
CAMERA_INFO_TOPICS = (EXTERIOR_1_CAMERA_INFO, EXTERIOR_2_CAMERA_INFO, WRIST_CAMERA_INFO)

IMAGE_TYPE = 'sensor_msgs/msg/Image'
CAMERA_INFO_TYPE = 'sensor_msgs/msg/CameraInfo'
JOINT_STATE_TYPE = 'sensor_msgs/msg/JointState'
POSE_STAMPED_TYPE = 'geometry_msgs/msg/PoseStamped'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
STRING_TYPE = 'std_msgs/msg/String'
FLOAT64_MULTI_ARRAY_TYPE = 'std_msgs/msg/Float64MultiArray'
JOINT_TRAJECTORY_TYPE = 'trajectory_msgs/msg/JointTrajectory'


@dataclass(frozen=True)
class TopicSpec:
    """One topic of an episode.

    Attributes:
        name: absolute topic name, e.g. '/joint_states'.
        msg_type: message type, 'pkg/msg/Type'.
        qos: name of the offered QoS preset (see ``ctrl_world_ros.bag.qos.qos_preset``).

    """

    name: str
    msg_type: str
    qos: str = 'reliable'

    def __post_init__(self):
        if not self.name.startswith('/') or self.name.endswith('/') or '//' in self.name:
            raise ValueError(f'topic name must be absolute, like /joint_states, got {self.name!r}')
        split_type_name(self.msg_type)
        qos_preset(self.qos)


def default_topics() -> Tuple[TopicSpec, ...]:
    """Return every default topic of an episode, outputs first, then commands."""
    return (
        TopicSpec(EXTERIOR_1_IMAGE, IMAGE_TYPE, 'sensor_data'),
        TopicSpec(EXTERIOR_2_IMAGE, IMAGE_TYPE, 'sensor_data'),
        TopicSpec(WRIST_IMAGE, IMAGE_TYPE, 'sensor_data'),
        TopicSpec(EXTERIOR_1_CAMERA_INFO, CAMERA_INFO_TYPE, 'sensor_data'),
        TopicSpec(EXTERIOR_2_CAMERA_INFO, CAMERA_INFO_TYPE, 'sensor_data'),
        TopicSpec(WRIST_CAMERA_INFO, CAMERA_INFO_TYPE, 'sensor_data'),
        TopicSpec(JOINT_STATES, JOINT_STATE_TYPE, 'reliable'),
        TopicSpec(CARTESIAN_POSE, POSE_STAMPED_TYPE, 'reliable'),
        TopicSpec(CLOCK, CLOCK_TYPE, 'clock'),
        TopicSpec(INSTRUCTION, STRING_TYPE, 'transient_local'),
        TopicSpec(JOINT_VELOCITY_COMMANDS, FLOAT64_MULTI_ARRAY_TYPE, 'reliable'),
        TopicSpec(GRIPPER_COMMANDS, FLOAT64_MULTI_ARRAY_TYPE, 'reliable'),
        TopicSpec(ACTION, FLOAT64_MULTI_ARRAY_TYPE, 'reliable'),
        TopicSpec(ACTION_CHUNK, JOINT_TRAJECTORY_TYPE, 'reliable'),
    )


def default_topic(name: str) -> TopicSpec:
    """Return the default spec of topic ``name``."""
    for spec in default_topics():
        if spec.name == name:
            return spec
    known = ', '.join(spec.name for spec in default_topics())
    raise KeyError(f'{name!r} is not a default episode topic; known: {known}')
