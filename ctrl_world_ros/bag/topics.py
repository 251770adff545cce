"""Default topics of a recorded episode: names, message types and offered QoS.

These are the defaults of the ROS interface (DESIGN section 3; every name is a parameter
of the node, so a recorder takes the names it is given and uses these only as defaults),
and the topic presets of the robot nodes ('droid': the DROID interface names, 'zed': the
ZED ROS 2 wrapper's camera names for the three views), resolved by :func:`resolve_topics`.
"""

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping, Tuple

from ctrl_world_ros.bag.msg_definitions import split_type_name
from ctrl_world_ros.bag.qos import qos_preset
from ctrl_world_ros.robot.camera import VIEWS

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


TOPIC_FIELDS = (
    'joint_velocity_topic', 'gripper_topic', 'action_topic', 'action_chunk_topic',
    'instruction_topic', 'exterior_1_image_topic', 'exterior_2_image_topic',
    'wrist_image_topic', 'exterior_1_camera_info_topic', 'exterior_2_camera_info_topic',
    'wrist_camera_info_topic', 'joint_states_topic', 'cartesian_pose_topic', 'clock_topic',
)
"""The topic-name fields (each '' = from ``topic_preset``)."""

_DROID_TOPICS = MappingProxyType({
    'joint_velocity_topic': '/joint_velocity_controller/commands',
    'gripper_topic': '/gripper_controller/commands',
    'action_topic': '/droid/action',
    'action_chunk_topic': '/droid/action_chunk',
    'instruction_topic': '/droid/instruction',
    'exterior_1_image_topic': '/exterior_1/image',
    'exterior_2_image_topic': '/exterior_2/image',
    'wrist_image_topic': '/wrist/image',
    'joint_states_topic': '/joint_states',
    'cartesian_pose_topic': '/droid/cartesian_pose',
    'clock_topic': '/clock',
})

TOPIC_PRESETS: Mapping[str, Mapping[str, str]] = MappingProxyType({
    'droid': _DROID_TOPICS,
    # ZED ROS 2 wrapper (zed_wrapper 4.x) names, one camera per view with camera_name =
    # the view name: /<camera_name>/zed_node/left/image_rect_color (DROID uses the left
    # image of every ZED). The non-camera topics keep their DROID names.
    'zed': MappingProxyType({
        **_DROID_TOPICS,
        'exterior_1_image_topic': '/exterior_1/zed_node/left/image_rect_color',
        'exterior_2_image_topic': '/exterior_2/zed_node/left/image_rect_color',
        'wrist_image_topic': '/wrist/zed_node/left/image_rect_color',
    }),
})
"""Topic names of each preset (camera-info topics are siblings of the image topics)."""


def camera_info_sibling(image_topic: str) -> str:
    """Return the ``camera_info`` topic beside an image topic (its last name replaced)."""
    head, _, _ = image_topic.rpartition('/')
    return f'{head}/camera_info' if head or image_topic.startswith('/') else 'camera_info'


@dataclass(frozen=True)
class TopicNames:
    """The resolved topic names of a robot node (presets and overrides applied)."""

    joint_velocity: str
    gripper: str
    action: str
    action_chunk: str
    instruction: str
    images: Tuple[str, str, str]
    camera_infos: Tuple[str, str, str]
    joint_states: str
    cartesian_pose: str
    clock: str


def resolve_topics(preset: str, names: Mapping[str, str]) -> TopicNames:
    """Return every topic name: ``names`` (TOPIC_FIELDS -> name) with '' from ``preset``.

    Camera-info topics left empty are the ``camera_info`` siblings of their image topics.
    """
    defaults = TOPIC_PRESETS[preset]

    def name(key: str) -> str:
        return names.get(key, '') or defaults[key]

    images = tuple(name(f'{view}_image_topic') for view in VIEWS)
    infos = tuple(names.get(f'{view}_camera_info_topic', '') or camera_info_sibling(image)
                  for view, image in zip(VIEWS, images))
    return TopicNames(
        joint_velocity=name('joint_velocity_topic'), gripper=name('gripper_topic'),
        action=name('action_topic'), action_chunk=name('action_chunk_topic'),
        instruction=name('instruction_topic'), images=images, camera_infos=infos,
        joint_states=name('joint_states_topic'),
        cartesian_pose=name('cartesian_pose_topic'), clock=name('clock_topic'))
