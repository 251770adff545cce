"""Receive N messages on ``/smoke/chatter``, print (number, size) pairs as JSON, exit."""

import argparse
import json
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String


class SmokeListener(Node):
    """Collects the data of the messages it receives."""

    def __init__(self):
        super().__init__('smoke_listener')
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.received = []
        self.create_subscription(String, '/smoke/chatter', self._on_message, qos)

    def _on_message(self, message):
        number = int(message.data.split(' ', 2)[1])
        self.received.append([number, len(message.data)])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument('--count', type=int, default=20)
    parser.add_argument('--timeout', type=float, default=30.0)
    args = parser.parse_args()
    rclpy.init()
    node = SmokeListener()
    deadline = time.monotonic() + args.timeout
    try:
        while len(node.received) < args.count and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        print(json.dumps({'received': node.received}))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0 if len(node.received) >= args.count else 1


if __name__ == '__main__':
    sys.exit(main())
