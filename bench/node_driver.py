"""Shared by the node benchmarks: the world-model node as a process, and a driving client.

The node runs in its own process on a loopback-only ROS domain; the client (an rclpy node
in the benchmark process, spun in a background thread) sends DROID actions or whole
chunks, subscribes to every output like a recorder (reliable, keep last 1000) and keeps
the node's /rosout lines. Imported by ``bench/node_overhead.py`` and ``bench/soak.py``
(a script's own folder is on ``sys.path``).
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
from typing import Dict, List, Optional, Sequence

import numpy as np
from rcl_interfaces.msg import Log
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

NODE_MODULE = 'ctrl_world_ros.ros.world_model_node'
RESET_SERVICE = '/world_model_node/reset'
IMAGE_TOPICS = ('/exterior_1/image', '/exterior_2/image', '/wrist/image')
INFO_TOPICS = ('/exterior_1/camera_info', '/exterior_2/camera_info', '/wrist/camera_info')
OUTPUTS = (*IMAGE_TOPICS, *INFO_TOPICS, '/joint_states', '/droid/cartesian_pose')
ARM_JOINTS = tuple(f'fr3_joint{i}' for i in range(1, 8))
STEP_NS = 1e9 / 15


def loopback_env(log_dir: Path, domain: Optional[int] = None) -> Dict[str, str]:
    """Return this process's environment on loopback only, on a ROS domain of its own."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain is not None:
        env['ROS_DOMAIN_ID'] = str(domain)
    env.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 90 + 10))
    env['ROS_LOG_DIR'] = str(log_dir)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def start_node(env: Dict[str, str], log_path: Path, parameters: Dict[str, object]):
    """Start the world-model node with ``-p name:=value`` overrides; output to ``log_path``."""
    command = [sys.executable, '-m', NODE_MODULE, '--ros-args']
    for name, value in parameters.items():
        command += ['-p', f'{name}:={value}']
    log = open(log_path, 'w')
    return subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)


def stop_node(process: subprocess.Popen, timeout: float = 120.0) -> int:
    """SIGINT the node and return its exit code (kill after ``timeout``)."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()


def rss_mib(pid: int) -> float:
    """Return the resident memory of process ``pid`` in MiB (Linux /proc)."""
    with open(f'/proc/{pid}/status') as stream:
        for line in stream:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f'no VmRSS for process {pid}')


def init_context(env: Dict[str, str]) -> Context:
    """Return a new rclpy context on ``env``'s domain (loopback discovery read from env)."""
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = env['ROS_DOMAIN_ID']
    context = Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    return context


def stamp_ns(stamp) -> int:
    """Return a builtin_interfaces/Time in ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class Driver:
    """Drives the node and records its outputs (see the module docstring)."""

    def __init__(self, context: Context):
        """Create the client node, its publishers and recorder-like subscriptions; spin."""
        self.node = Node('bench_driver', context=context)
        self._condition = threading.Condition()
        self.stamps: Dict[str, List[int]] = {topic: [] for topic in OUTPUTS}
        self.arrivals: Dict[str, List[float]] = {topic: [] for topic in OUTPUTS}
        recorder = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        types = {**{t: Image for t in IMAGE_TOPICS}, **{t: CameraInfo for t in INFO_TOPICS},
                 '/joint_states': JointState}
        from geometry_msgs.msg import PoseStamped
        types['/droid/cartesian_pose'] = PoseStamped
        for topic in OUTPUTS:
            self.node.create_subscription(types[topic], topic,
                                          lambda m, t=topic: self._store(t, m), recorder)
        self.logs: List[Log] = []
        self.node.create_subscription(
            Log, '/rosout', self._on_log,
            QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        commands = QoSProfile(history=HistoryPolicy.KEEP_ALL,
                              reliability=ReliabilityPolicy.RELIABLE)
        self.action = self.node.create_publisher(Float64MultiArray, '/droid/action', commands)
        self.chunk = self.node.create_publisher(JointTrajectory, '/droid/action_chunk',
                                                commands)
        self.reset_client = self.node.create_client(Trigger, RESET_SERVICE)
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def _store(self, topic: str, message) -> None:
        arrival = time.time()
        with self._condition:
            self.stamps[topic].append(stamp_ns(message.header.stamp))
            self.arrivals[topic].append(arrival)
            self._condition.notify_all()

    def _on_log(self, message: Log) -> None:
        if message.name != 'world_model_node':
            return
        with self._condition:
            self.logs.append(message)
            self._condition.notify_all()

    def close(self) -> None:
        """Stop spinning (joined) and destroy the node."""
        self._executor.shutdown()
        self._thread.join(timeout=10)
        self.node.destroy_node()

    def wait_until(self, predicate, timeout: float, what: str) -> None:
        """Wait until ``predicate()`` holds (checked on every message) or raise."""
        deadline = time.monotonic() + timeout
        with self._condition:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f'no {what} within {timeout:.0f} s')
                self._condition.wait(timeout=min(left, 0.5))

    def counts(self) -> Dict[str, int]:
        """Return the messages received per output topic."""
        with self._condition:
            return {topic: len(stamps) for topic, stamps in self.stamps.items()}

    def wait_for_node(self, timeout: float) -> None:
        """Wait until the node serves ~/reset and subscribes to the command topics."""
        if not self.reset_client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'{RESET_SERVICE} not available within {timeout:.0f} s')
        for publisher in (self.action, self.chunk):
            self.wait_until(lambda p=publisher: p.get_subscription_count() > 0, timeout,
                            f'subscription of {publisher.topic_name}')
        self.wait_until(lambda: all(self.node.count_publishers(t) for t in OUTPUTS),
                        timeout, 'node publishers')

    def reset(self, timeout: float) -> str:
        """Call ~/reset, wait for the response and the new episode's step 0 on every output."""
        mark = self.counts()
        future = self.reset_client.call_async(Trigger.Request())
        self.wait_until(future.done, timeout, 'the ~/reset response')
        response = future.result()
        if not response.success:
            raise RuntimeError(f'reset failed: {response.message}')
        self.wait_for_new(mark, 1, timeout)
        return response.message

    def wait_for_new(self, mark: Dict[str, int], count: int, timeout: float,
                     topics: Sequence[str] = OUTPUTS) -> None:
        """Wait until each of ``topics`` got ``count`` messages after ``mark``."""
        self.wait_until(lambda: all(len(self.stamps[t]) - mark[t] >= count for t in topics),
                        timeout, f'{count} new messages on every output')

    def send_actions(self, actions: np.ndarray) -> None:
        """Publish each row as one DROID action."""
        for row in actions:
            self.action.publish(Float64MultiArray(data=[float(v) for v in row]))

    def send_chunk(self, velocities: np.ndarray, gripper: np.ndarray) -> None:
        """Publish one JointTrajectory chunk (gripper as the 'gripper' pseudo-joint)."""
        message = JointTrajectory(joint_names=list(ARM_JOINTS) + ['gripper'])
        for row, value in zip(velocities, gripper):
            message.points.append(JointTrajectoryPoint(
                velocities=[float(v) for v in row] + [0.0],
                positions=[0.0] * 7 + [float(value)]))
        self.chunk.publish(message)

    def log_lines(self, start: int = 0) -> List[Log]:
        """Return the node's /rosout lines from index ``start``."""
        with self._condition:
            return list(self.logs[start:])


def chunk_actions(chunk: int, steps: int = 15) -> np.ndarray:
    """Return [steps, 8] DROID actions of a smooth back-and-forth sweep (chunk ``chunk``)."""
    phase = 2 * np.pi * (chunk * steps + np.arange(steps)) / (8 * steps)
    actions = np.zeros((steps, 8))
    actions[:, 0] = 0.5 * np.sin(phase)
    actions[:, 3] = 0.3 * np.cos(phase)
    actions[:, 5] = -0.3 * np.sin(phase)
    actions[:, 7] = 0.5 + 0.5 * np.sin(phase / 2)
    return actions


def median(values: Sequence[float]) -> float:
    """Return the middle value of ``values`` (NaN for none)."""
    return float(np.median(values)) if len(values) else float('nan')


def percentile(values: Sequence[float], q: float) -> float:
    """Return the ``q``-th percentile of ``values`` (NaN for none)."""
    return float(np.percentile(values, q)) if len(values) else float('nan')
