"""A DROID policy-client stand-in: one script that drives any robot node of the package.

It is written for the world-model node's names: ``/world_model_node/reset``, the DROID
command topics and the observation topics. To drive another robot node, remap on the
command line only, e.g. ``--ros-args -r /world_model_node/reset:=/sim_robot_node/reset``.
It resets the robot, sends one chunk of DROID actions on ``/droid/action`` (one message per
control step) and one ``JointTrajectory`` chunk on ``/droid/action_chunk``, waits for the
observations of both, and prints a JSON summary of what it received on its last line.
"""

import argparse
import json
import re
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

IMAGES = ('/exterior_1/image', '/exterior_2/image', '/wrist/image')
INFOS = ('/exterior_1/camera_info', '/exterior_2/camera_info', '/wrist/camera_info')
ARM = [f'fr3_joint{index}' for index in range(1, 8)]


def _stamp(message) -> int:
    time_ = message.clock if isinstance(message, Clock) else message.header.stamp
    return time_.sec * 1_000_000_000 + time_.nanosec


def main() -> int:
    """Drive the robot for two chunks; print the summary; return 0 (1 on a timeout)."""
    rclpy.init(args=sys.argv)
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--timeout', type=float, default=60.0)
    options = parser.parse_args(remove_ros_args(sys.argv)[1:])
    node = Node('robot_test_client')
    reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    commands = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    received = {}
    topics = [(Image, name) for name in IMAGES] + [(CameraInfo, name) for name in INFOS]
    topics += [(JointState, '/joint_states'), (Clock, '/clock')]
    for msg_type, name in topics:
        received[name] = []
        node.create_subscription(msg_type, name, received[name].append, reliable)
    actions = node.create_publisher(Float64MultiArray, '/droid/action', commands)
    chunks = node.create_publisher(JointTrajectory, '/droid/action_chunk', commands)
    reset = node.create_client(Trigger, '/world_model_node/reset')
    deadline = time.monotonic() + options.timeout

    def spin_until(condition) -> None:
        while not condition():
            if time.monotonic() > deadline:
                raise TimeoutError(f'timed out; received {_counts(received)}')
            rclpy.spin_once(node, timeout_sec=0.05)

    try:
        if not reset.wait_for_service(timeout_sec=options.timeout):
            raise TimeoutError(f'no service {reset.srv_name}')
        spin_until(lambda: actions.get_subscription_count() and chunks.get_subscription_count()
                   and all(node.count_publishers(name) for _, name in topics))
        observed = [name for name in received if name != '/clock']
        future = reset.call_async(Trigger.Request())
        spin_until(future.done)
        if not future.result().success:
            raise RuntimeError(future.result().message)
        # The reset response of every robot node of the package gives the episode's start:
        # the messages of the new episode are those stamped from then on.
        seconds = re.search(r'started at sim time ([0-9.]+) s', future.result().message)
        start = round(float(seconds.group(1)) * 1e9) - 1_000_000  # 6 decimals: 1 ms margin

        def episode(name: str) -> list:
            return [message for message in received[name] if _stamp(message) >= start]

        def arrived(count: int) -> bool:  # steps received on every topic in the episode
            return all(len(episode(name)) >= count for name in observed)

        spin_until(lambda: arrived(1))  # step 0 of the new episode
        for _ in range(15):
            actions.publish(Float64MultiArray(data=[0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
        spin_until(lambda: arrived(16))
        chunk = JointTrajectory(joint_names=ARM + ['gripper'])
        for _ in range(15):
            chunk.points.append(JointTrajectoryPoint(velocities=[0.0, -0.2] + [0.0] * 6,
                                                     positions=[0.0] * 7 + [1.0]))
        chunks.publish(chunk)
        spin_until(lambda: arrived(31))
        for _ in range(10):  # the last /clock of the chunk
            rclpy.spin_once(node, timeout_sec=0.05)
    except (TimeoutError, RuntimeError) as error:
        print(f'robot client failed: {error}', flush=True)
        return 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    states = episode('/joint_states')
    stamps = [_stamp(state) for state in states]
    steps = [later - earlier for earlier, later in zip(stamps, stamps[1:])]
    clocks = [_stamp(clock) for clock in episode('/clock')]
    summary = {
        'reset_message': future.result().message,
        'states': len(states),
        'joint_names': list(states[0].name),
        'step_ns': [min(steps), max(steps)],
        'clock_span_ns': max(clocks) - stamps[0],
        'images': sorted({(name, m.encoding, m.height, m.width)
                          for name in IMAGES for m in episode(name)}),
        'counts': {name: len(episode(name)) for name in observed},
        'first_joints': list(states[0].position),
        'last_joints': list(states[-1].position),
    }
    print(json.dumps(summary), flush=True)
    return 0


def _counts(received) -> dict:
    return {name: len(messages) for name, messages in received.items()}


if __name__ == '__main__':
    sys.exit(main())
