"""Settings of the simulator robot node: one typed, frozen dataclass = the ROS parameters.

:class:`SimRobotNodeConfig` is the single source of truth for the node's parameter names,
defaults and descriptions, built like the world-model node's
(:class:`ctrl_world_ros.ros.node_config.WorldModelNodeConfig`): the robot, command,
output, recording and topic parameters both nodes have are declared once, in their base
:class:`~ctrl_world_ros.ros.node_config.RobotNodeConfig`, so one parameters file or one
client fits either node. ``config/sim_robot_node.yaml`` and the table of
``msg_docs/sim_robot_node.md`` are generated from it (a test keeps them equal). No rclpy
here.

``task`` and ``seed`` are the node's only dynamic parameters: they choose the episodes
that ``~/reset`` starts from then on.
"""

from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar, Mapping, Tuple

from ctrl_world_ros.ros.node_config import fail, RobotNodeConfig, SHARED_CHOICES
from ctrl_world_ros.ros.parameter_table import param
from ctrl_world_ros.sim.env import DroidSimConfig
from ctrl_world_ros.sim.tasks import TASK_NAMES

NEXT_SEED = -1
"""``seed`` value meaning: one more than the previous episode's seed (0 for the first)."""

SIM_CHOICES: Mapping[str, Tuple[str, ...]] = MappingProxyType({
    **SHARED_CHOICES, 'task': TASK_NAMES})
"""Allowed values of the simulator node's fixed-set string parameters."""


@dataclass(frozen=True)
class SimRobotNodeConfig(RobotNodeConfig):
    """Every setting of the simulator robot node; each field is one ROS parameter.

    The parameters every robot node has (:class:`RobotNodeConfig`'s) come first.
    Validation happens on construction and raises ValueError quoting the bad value (an
    unknown task suggests the closest task name).
    """

    NODE_NAME: ClassVar[str] = 'sim_robot_node'
    TITLE: ClassVar[str] = 'simulator robot node'
    CHOICES: ClassVar[Mapping[str, Tuple[str, ...]]] = SIM_CHOICES
    DYNAMIC: ClassVar[Tuple[str, ...]] = ('task', 'seed')

    # episodes
    task: str = param(
        'pick_place', 'task of the episodes ~/reset starts (dynamic: read at every reset): '
        'one of ' + ', '.join(f"'{name}'" for name in TASK_NAMES))
    seed: int = param(
        NEXT_SEED, 'random seed of the episodes ~/reset starts (dynamic: read at every '
        "reset): an integer >= 0, or -1 = the previous episode's seed + 1 (0 for the first "
        'episode)')
    # simulator
    physics_substeps: int = param(
        32, 'MuJoCo physics steps per 1/15 s control step, 4 .. 256')
    calibration: str = param(
        '', "arm tracking calibration JSON ('' = the shipped one, fitted to the lag of the "
        'real DROID arm)')
    sim_step_delay_s: float = param(
        0.0, 'test / debug aid: wall-clock wait, s, before every simulated control step, '
        'making a chunk slow on purpose (SIGINT / SIGTERM still stop it at once; 0 = none)')
    reset_joint_noise: float = param(
        0.0, 'uniform noise on the reset joint positions, +- rad (0 .. 0.3), drawn from the '
        'episode seed')
    # commands
    chunk_steps: int = param(
        15, 'control steps per simulated chunk (15 = 1 s at 15 Hz): commands are buffered '
        'and a chunk is simulated, then published, as the world-model node does (1 = every '
        'command step is simulated when it arrives)')
    chunk_timeout_s: float = param(
        0.5, 'a partial chunk is simulated after this long (wall clock, s) without commands')
    max_queued_steps: int = param(
        150, 'bound on the command steps waiting to be simulated; further commands are '
        'refused with a warning')
    # outputs
    output_height: int = param(192, 'rendered (published) image height, px, 8 .. 4096')
    output_width: int = param(320, 'rendered (published) image width, px, 8 .. 4096')
    realtime_pacing: bool = param(
        False, "publish a chunk's steps 1/15 s apart in wall-clock time (false = as a "
        'burst as soon as the chunk is simulated)')
    # topics
    instruction_topic: str = param(
        '', "output std_msgs/String (transient local): the episode's instruction, "
        'published at every reset')
    success_topic: str = param(
        '~/success', 'output std_msgs/Bool (transient local): whether the task is '
        'fulfilled, every step')
    evaluation_topic: str = param(
        '~/evaluation', 'output std_msgs/String (transient local): JSON of the '
        'ground-truth checks, every step')

    def _check(self) -> None:
        if self.seed < NEXT_SEED:
            fail('seed', self.seed, f'an integer >= 0, or {NEXT_SEED} for the next seed')
        for name in ('output_height', 'output_width'):
            if not 8 <= getattr(self, name) <= 4096:
                fail(name, getattr(self, name), 'an image size in [8, 4096] px')
        if not 4 <= self.physics_substeps <= 256:
            fail('physics_substeps', self.physics_substeps, 'an integer in [4, 256]')
        if not self.sim_step_delay_s >= 0:
            fail('sim_step_delay_s', self.sim_step_delay_s, 'a delay >= 0 s')
        if not 0.0 <= self.reset_joint_noise <= 0.3:
            fail('reset_joint_noise', self.reset_joint_noise, 'in [0, 0.3] rad')
        for name in ('success_topic', 'evaluation_topic'):
            if not getattr(self, name):
                fail(name, getattr(self, name), "a topic name such as '~/success'")

    def _extra_topic_fields(self) -> Tuple[str, ...]:
        return ('success_topic', 'evaluation_topic')

    def sim_config(self) -> DroidSimConfig:
        """Return the simulator's configuration (its default task is ``task``)."""
        return DroidSimConfig(
            robot_model=self.robot_model, joint_prefix=self.resolved_joint_prefix,
            task=self.task, image_height=self.output_height, image_width=self.output_width,
            physics_substeps=self.physics_substeps, calibration=self.calibration or None,
            reset_joint_noise=self.reset_joint_noise)
