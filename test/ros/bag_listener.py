"""A subscriber process for the bag-player tests: records what arrives, writes JSON, exits.

``--spec`` is a JSON list of subscriptions ``{"topic", "type", "reliability",
"durability", "depth"}``; the process prints ``ready`` once they exist, then spins until
every topic got its ``--expect`` count (JSON topic -> count) or ``--timeout`` passes, and
writes to ``--out``: per topic the received stamps (ns: ``header.stamp``, the value of a
``rosgraph_msgs/Clock``, or -1), the monotonic arrival times, the ``data`` of
``std_msgs/String`` messages and the QoS the topic's publishers offered (seen at the
first message).
"""

import argparse
import importlib
import json
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

RELIABILITY = {'reliable': ReliabilityPolicy.RELIABLE,
               'best_effort': ReliabilityPolicy.BEST_EFFORT}
DURABILITY = {'volatile': DurabilityPolicy.VOLATILE,
              'transient_local': DurabilityPolicy.TRANSIENT_LOCAL}


def _class(msg_type):
    package, _, name = msg_type.split('/')
    return getattr(importlib.import_module(f'{package}.msg'), name)


def _stamp(message):
    if hasattr(message, 'header'):
        stamp = message.header.stamp
    elif hasattr(message, 'clock'):
        stamp = message.clock
    else:
        return -1
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _policy_name(value):
    return value.name.lower()


class Listener(Node):
    """Subscribes as told and keeps what arrives."""

    def __init__(self, spec):
        super().__init__('bag_test_listener')
        self.received = {}
        for item in spec:
            topic = item['topic']
            self.received[topic] = {'stamps': [], 'arrivals': [], 'data': [], 'offered': None}
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=item.get('depth', 1000),
                             reliability=RELIABILITY[item.get('reliability', 'reliable')],
                             durability=DURABILITY[item.get('durability', 'volatile')])
            self.create_subscription(_class(item['type']), topic,
                                     lambda message, t=topic: self._on_message(t, message), qos)

    def _on_message(self, topic, message):
        store = self.received[topic]
        store['arrivals'].append(time.monotonic())
        store['stamps'].append(_stamp(message))
        if hasattr(message, 'data') and isinstance(message.data, str):
            store['data'].append(message.data)
        if store['offered'] is None:
            store['offered'] = [
                {'reliability': _policy_name(info.qos_profile.reliability),
                 'durability': _policy_name(info.qos_profile.durability),
                 'node': info.node_name}
                for info in self.get_publishers_info_by_topic(topic)]

    def done(self, expect):
        return all(len(self.received[topic]['stamps']) >= count
                   for topic, count in expect.items())


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument('--spec', required=True)
    parser.add_argument('--expect', required=True)
    parser.add_argument('--out', required=True)
    parser.add_argument('--timeout', type=float, default=60.0)
    parser.add_argument('--linger', type=float, default=0.5,
                        help='seconds to keep listening after the counts are reached')
    args = parser.parse_args()
    expect = json.loads(args.expect)
    rclpy.init()
    node = Listener(json.loads(args.spec))
    print('ready', flush=True)
    deadline = time.monotonic() + args.timeout
    try:
        while not node.done(expect) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        linger = time.monotonic() + args.linger  # anything extra (a duplicate) shows up
        while time.monotonic() < linger:
            rclpy.spin_once(node, timeout_sec=0.05)
        with open(args.out, 'w') as stream:
            json.dump(node.received, stream)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0 if node.done(expect) else 1


if __name__ == '__main__':
    sys.exit(main())
