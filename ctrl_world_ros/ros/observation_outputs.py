"""The observation publishers of a robot node, and the messages of one control step.

:class:`ObservationOutputs` creates the publishers every robot node has (the three views'
images and camera infos, the joint states, the flange pose and ``/clock``) and turns one
step's observation (images [3, H, W, 3] uint8, joints [7] rad, their rates rad/s, the
finger m and m/s, the flange pose [6] m / rad) into its messages, the images resized to
the published size. Publishing and recording them is the node's
(:class:`ctrl_world_ros.ros.robot_interface.RobotNode`).
"""

from typing import Any, Callable, List, Tuple

import cv2
from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node
from rclpy.publisher import Publisher
from rosgraph_msgs.msg import Clock as ClockMessage
from sensor_msgs.msg import CameraInfo, Image, JointState

from ctrl_world_ros.bag.qos import QosProfile
from ctrl_world_ros.bag.topics import TopicNames
from ctrl_world_ros.robot.camera import VIEWS
from ctrl_world_ros.robot.description import RobotDescription
from ctrl_world_ros.ros import conversions
from ctrl_world_ros.ros.episode_recorder import RecordedTopic
from ctrl_world_ros.ros.topic_qos import output_qos

Message = Any
"""A ROS message instance."""
CameraInfoSource = Callable[[int, int, str], CameraInfo]
"""(view index, time ns, frame id) -> the view's camera info message."""


class ObservationOutputs:
    """The observation publishers of a robot node (module doc), created on ``node``.

    ``depth`` is the publishers' keep-last queue depth, ``image_size`` (height, width) the
    published image size, px, and ``camera_info`` gives each view's camera info.
    """

    def __init__(self, node: Node, topics: TopicNames, depth: int,
                 image_size: Tuple[int, int], description: RobotDescription,
                 image_encoding: str, camera_info: CameraInfoSource):
        """Create the publishers of ``topics`` on ``node``."""
        qos = output_qos(depth)
        self._depth = depth
        self._image_size = tuple(image_size)
        self._description = description
        self._encoding = image_encoding
        self._camera_info = camera_info
        self.images = [node.create_publisher(Image, name, qos) for name in topics.images]
        self.camera_infos = [node.create_publisher(CameraInfo, name, qos)
                             for name in topics.camera_infos]
        self.joint_states = node.create_publisher(JointState, topics.joint_states, qos)
        self.pose = node.create_publisher(PoseStamped, topics.cartesian_pose, qos)
        self.clock = node.create_publisher(ClockMessage, topics.clock, qos)

    def recorded_topics(self) -> List[RecordedTopic]:
        """Return these publishers as the topics of the episode files (offered QoS)."""
        offered = QosProfile(depth=self._depth, reliability='reliable')
        outputs = [(pub.topic_name, 'sensor_msgs/msg/Image') for pub in self.images]
        outputs += [(pub.topic_name, 'sensor_msgs/msg/CameraInfo')
                    for pub in self.camera_infos]
        outputs += [(self.joint_states.topic_name, 'sensor_msgs/msg/JointState'),
                    (self.pose.topic_name, 'geometry_msgs/msg/PoseStamped'),
                    (self.clock.topic_name, 'rosgraph_msgs/msg/Clock')]
        return [RecordedTopic(name, msg_type, offered) for name, msg_type in outputs]

    def step_messages(self, views: np.ndarray, joints: np.ndarray, joint_rates: np.ndarray,
                      finger: float, finger_rate: float, pose: np.ndarray,
                      time_ns: int) -> List[Tuple[Publisher, Message]]:
        """Return one step's messages: each view's image and camera info, joints, pose."""
        messages = []
        for index, (view_name, view, publisher, info_publisher) in enumerate(zip(
                VIEWS, views, self.images, self.camera_infos)):
            frame = f'{view_name}_camera_optical_frame'
            image = conversions.image_message(self.resize(view), self._encoding, time_ns,
                                              frame)
            messages.append((publisher, image))
            messages.append((info_publisher, self._camera_info(index, time_ns, frame)))
        description = self._description
        names = list(description.joint_names) + [description.gripper_joint_name]
        messages.append((self.joint_states, conversions.joint_state_message(
            names, list(joints) + [finger], list(joint_rates) + [finger_rate], time_ns)))
        messages.append((self.pose, conversions.pose_message(
            pose, time_ns, description.base_link)))
        return messages

    def clock_message(self, time_ns: int) -> Tuple[Publisher, Message]:
        """Return the ``/clock`` message of sim time ``time_ns`` with its publisher."""
        return self.clock, conversions.clock_message(time_ns)

    def resize(self, view: np.ndarray) -> np.ndarray:
        """Return ``view`` [H, W, 3] at the published size (area filter when shrinking)."""
        height, width = self._image_size
        if view.shape[:2] == (height, width):
            return view
        shrink = height * width < view.shape[0] * view.shape[1]
        return cv2.resize(view, (width, height),
                          interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
