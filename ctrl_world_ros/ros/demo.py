"""Demo: start the world-model node, drive it with a scripted client, export the episode.

Runs the node in a subprocess on a loopback-only ROS graph, sends a few chunks of a smooth
joint motion (closing the gripper in the last chunk) as DROID actions, one chunk at a time
as a policy would, waits for the imagined observations, stops the node, and exports the
recorded MCAP episode to an mp4 and a PNG contact sheet. Prints the three paths.

    python -m ctrl_world_ros.ros.demo [--model default] [--chunks 3] [--record-folder recordings]

The default model is the small one shipped in the package, trained on the reference
simulator (its model card: ``ctrl_world_ros/model/assets/default/MODEL_CARD.md``); the
episode starts from the shipped simulator start frame.
"""

import argparse
import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import List, Optional, Sequence

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from ctrl_world_ros.bag.export import export_contact_sheet, export_episode_video
from ctrl_world_ros.model.config import config_names
from ctrl_world_ros.model.shipped import shipped_checkpoint
from ctrl_world_ros.robot.actions import CONTROL_HZ, NS_PER_S
from ctrl_world_ros.ros.conversions import stamp_to_ns
from ctrl_world_ros.ros.world_model_setup import RANDOM_PREFIX

NODE_MODULE = 'ctrl_world_ros.ros.world_model_node'
RESET_SERVICE = '/world_model_node/reset'
CHUNK_STEPS = 15


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    """Parse the demo's command line."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--model', default='default',
                        help="world model: 'default' (the shipped trained model), a config "
                             "name, 'random:NAME' or a checkpoint folder")
    parser.add_argument('--device', default='cpu', help='torch device (default: cpu)')
    parser.add_argument('--steps', type=int, default=0,
                        help='sampler steps (default 0: the fast preset)')
    parser.add_argument('--adapter', default='',
                        help="joint-velocity adapter (default: the node's)")
    parser.add_argument('--torch-threads', type=int, default=0,
                        help='torch CPU threads of the node (default 0: torch default)')
    parser.add_argument('--chunks', type=int, default=3,
                        help='1-s chunks of imagined time to drive (default 3)')
    parser.add_argument('--record-folder', default='recordings',
                        help='where the episode and its exports go (default ./recordings)')
    parser.add_argument('--timeout', type=float, default=600.0,
                        help='seconds to wait for the node to start and for each chunk')
    args = parser.parse_args(argv)
    if args.chunks < 1:
        parser.error(f'--chunks must be >= 1, got {args.chunks}')
    return args


def scripted_actions(chunks: int) -> np.ndarray:
    """Return [chunks * 15, 8] DROID actions: a smooth joint sweep, the gripper closing last.

    Joints 1, 4 and 6 follow half a sine period each way over the episode (DROID-normalised
    velocities up to 0.6); the gripper closes linearly over the last chunk.
    """
    steps = chunks * CHUNK_STEPS
    phase = np.linspace(0.0, 2.0 * np.pi, steps, endpoint=False)
    actions = np.zeros((steps, 8))
    actions[:, 0] = 0.6 * np.sin(phase)
    actions[:, 3] = 0.4 * np.sin(phase + np.pi / 2)
    actions[:, 5] = -0.3 * np.sin(phase)
    actions[-CHUNK_STEPS:, 7] = np.linspace(0.0, 1.0, CHUNK_STEPS)
    return actions


def demo_environment() -> dict:
    """Return this process's environment restricted to loopback, on a ROS domain."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 90 + 10))
    env['PYTHONUNBUFFERED'] = '1'
    return env


def node_command(args: argparse.Namespace, record_folder: Path) -> List[str]:
    """Return the command line that starts the node for the demo."""
    parameters = {'model': args.model, 'device': args.device, 'steps': args.steps,
                  'torch_threads': args.torch_threads, 'record_folder': str(record_folder)}
    if args.adapter:
        parameters['adapter'] = args.adapter
    command = [sys.executable, '-m', NODE_MODULE, '--ros-args']
    for name, value in parameters.items():
        command += ['-p', f'{name}:={value}']
    return command


class DemoClient:
    """The scripted client: follows the sim time of /clock and /joint_states, sends chunks.

    A chunk is done when a joint state stamped at its last step has arrived: counting
    messages instead would end a chunk early whenever the initial observation arrives late.
    """

    def __init__(self, context: Context):
        """Create the client node on ``context``."""
        self.node = Node('world_model_demo_client', context=context)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.publisher = self.node.create_publisher(Float64MultiArray, '/droid/action', qos)
        self.clock_ns: Optional[int] = None
        self.state_ns: Optional[int] = None
        self.node.create_subscription(JointState, '/joint_states', self._on_state, qos)
        self.node.create_subscription(Clock, '/clock', self._on_clock, qos)
        self.reset_client = self.node.create_client(Trigger, RESET_SERVICE)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)

    def _on_state(self, message: JointState) -> None:
        stamp = stamp_to_ns(message.header.stamp)
        self.state_ns = stamp if self.state_ns is None else max(self.state_ns, stamp)

    def _on_clock(self, message: Clock) -> None:
        stamp = stamp_to_ns(message.clock)
        self.clock_ns = stamp if self.clock_ns is None else max(self.clock_ns, stamp)

    def spin_until(self, done, timeout: float, what: str, node: subprocess.Popen) -> None:
        """Spin until ``done()``; fail if ``timeout`` passes or the node process ends."""
        deadline = time.monotonic() + timeout
        while not done():
            if node.poll() is not None:
                raise RuntimeError(f'the node exited with {node.returncode} while waiting for '
                                   f'{what}')
            if time.monotonic() > deadline:
                raise TimeoutError(f'no {what} within {timeout:.0f} s')
            self.executor.spin_once(timeout_sec=0.1)

    def close(self) -> None:
        """Destroy the client node."""
        self.executor.shutdown()
        self.node.destroy_node()


def _drive(client: DemoClient, node: subprocess.Popen, args: argparse.Namespace) -> None:
    client.spin_until(lambda: client.reset_client.service_is_ready(), args.timeout,
                      'world-model node (its ~/reset service)', node)
    client.spin_until(lambda: client.publisher.get_subscription_count() > 0, args.timeout,
                      'subscription of /droid/action', node)
    client.spin_until(lambda: client.clock_ns is not None, args.timeout,
                      "the node's /clock", node)
    start_ns = client.clock_ns
    step_ns = NS_PER_S / CONTROL_HZ
    actions = scripted_actions(args.chunks)
    for index in range(args.chunks):
        # The chunk's last step, less half a step for the stamps' rounding to whole ns.
        target = start_ns + ((index + 1) * CHUNK_STEPS - 0.5) * step_ns
        started = time.monotonic()
        for action in actions[index * CHUNK_STEPS:(index + 1) * CHUNK_STEPS]:
            client.publisher.publish(Float64MultiArray(data=[float(v) for v in action]))
        client.spin_until(lambda: client.state_ns is not None and client.state_ns >= target,
                          args.timeout, f'imagined observations of chunk {index + 1}', node)
        elapsed = time.monotonic() - started
        print(f'chunk {index + 1}/{args.chunks}: {CHUNK_STEPS / CONTROL_HZ:.0f} s imagined in '
              f'{elapsed:.2f} s of wall-clock time', file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run the demo; return the exit status."""
    record_folder = Path(args.record_folder).expanduser().resolve()
    record_folder.mkdir(parents=True, exist_ok=True)
    name = args.model[len(RANDOM_PREFIX):] if args.model.startswith(RANDOM_PREFIX) else None
    if name in config_names() or (args.model in config_names()
                                  and shipped_checkpoint(args.model) is None):
        print(f'WARNING: model {args.model!r} has RANDOM, UNTRAINED weights and imagines '
              'noise. Use --model default (the shipped trained model) or a checkpoint '
              'folder for real predictions.', file=sys.stderr)
    env = demo_environment()
    for name in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID'):
        os.environ[name] = env[name]  # this process's client joins the same graph
    before = set(record_folder.glob('*.mcap'))
    node = subprocess.Popen(node_command(args, record_folder), env=env, stdout=sys.stderr,
                            stderr=sys.stderr)
    context = Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    client = DemoClient(context)
    try:
        _drive(client, node, args)
    except (RuntimeError, TimeoutError) as error:
        print(f'demo failed: {error}', file=sys.stderr)
        return 1
    finally:
        client.close()
        rclpy.try_shutdown(context=context)
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
        try:
            code = node.wait(timeout=120)
        except subprocess.TimeoutExpired:
            node.kill()
            code = node.wait()
    if code != 0:
        print(f'the node exited with {code}', file=sys.stderr)
        return 1
    episodes = sorted(set(record_folder.glob('*.mcap')) - before)
    if len(episodes) != 1:
        print(f'expected one new episode file in {record_folder}, found {episodes}',
              file=sys.stderr)
        return 1
    episode = episodes[0]
    video = export_episode_video(episode, episode.with_suffix('.mp4'))
    sheet = export_contact_sheet(episode, episode.with_name(episode.stem + '_sheet.png'))
    print(f'episode: {episode}')
    print(f'video: {video.path}')
    print(f'contact sheet: {sheet.path}')
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the demo from the command line."""
    return run(parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
