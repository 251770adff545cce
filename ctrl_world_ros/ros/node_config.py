"""Settings of the robot nodes: typed, frozen dataclasses = the ROS parameters (no rclpy).

:class:`RobotNodeConfig` is the base of every robot node's settings: it declares the
parameters the robot nodes share (robot, commands, outputs, recording, topics), coerces the
ROS parameter types and validates the shared settings; as a
:class:`~ctrl_world_ros.ros.parameter_table.ParameterTable` it derives from the dataclass
fields the parameter names, defaults, descriptions, the ROS parameters YAML file and the
Markdown parameter table of the node's doc.
:class:`WorldModelNodeConfig` is the world-model node's: the single source of truth for its
parameter names, defaults and descriptions: the node declares one ROS parameter per field
(with the field's description), ``config/world_model_node.yaml`` lists every field, and
``msg_docs/world_model_node.md`` documents every field (a test checks all three agree). The
simulator robot node's settings (``sim_robot_config.SimRobotNodeConfig``) are built the same
way. No rclpy here: the dataclasses are usable from scripts and tests without a ROS graph.
The imagination fields (model, sampler, adapter, seed, arm, chunk length) are those of
``ctrl_world_ros.rollout.settings.ImaginationSettings`` (``WorldModelNodeConfig.imagination``).

Topic names: every name is a parameter; an empty name takes the name of the selected
``topic_preset`` ('droid': the DROID interface names, 'zed': the ZED ROS 2 wrapper's
camera names for the three views; ``ctrl_world_ros.bag.topics.TOPIC_PRESETS``).
Camera-info topics default to the ``camera_info`` sibling of their image topic.
"""

from dataclasses import dataclass, fields
import math
import os
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, Dict, Mapping, Optional, Tuple

from ctrl_world_ros.bag.topics import (  # noqa: F401 (part of this module's interface)
    camera_info_sibling, resolve_topics, TOPIC_FIELDS, TOPIC_PRESETS, TopicNames)
from ctrl_world_ros.robot.camera import VIEWS  # noqa: F401 (as above)
from ctrl_world_ros.rollout.settings import (  # noqa: F401 (as above)
    AUTO_PREFIX, check_choice, check_joint_prefix, fail, IMAGINATION_CHOICES,
    ImaginationSettings, resolve_joint_prefix, SetupError)
from ctrl_world_ros.ros.parameter_table import coerce_parameters, param, ParameterTable


_fail = fail

MODEL_CONFIG_NAMES = ('default', 'latent_default', 'svd', 'tiny')
"""World-model configuration names accepted by ``model`` (ctrl_world_ros.model.config)."""

SHARED_CHOICES: Mapping[str, Tuple[str, ...]] = MappingProxyType({
    'velocity_units': ('droid', 'rad_s'),
    'robot_model': IMAGINATION_CHOICES['robot_model'],
    'image_encoding': ('rgb8', 'bgra8'),
    'topic_preset': ('droid', 'zed'),
})
"""Allowed values of the fixed-set string parameters every robot node has."""

CHOICES: Mapping[str, Tuple[str, ...]] = MappingProxyType({
    **{name: IMAGINATION_CHOICES[name] for name in ('sampler_preset', 'history_mode',
                                                    'frame_fill')},
    **SHARED_CHOICES,
})
"""Allowed values of the world-model node's string parameters that take one of a fixed set."""


DEFAULT_RECORD_FOLDER = '$ROS_HOME/ctrl_world_ros/episodes'
"""Default ``record_folder``: beside the ROS logs ($ROS_HOME defaults to ~/.ros)."""
ROS_HOME_VARIABLES = ('${ROS_HOME}', '$ROS_HOME')
"""How ``record_folder`` may name the ROS home folder."""


def ros_home(environ: Optional[Mapping[str, str]] = None) -> Path:
    """Return the ROS home folder: ``$ROS_HOME``, or ``~/.ros`` when it is unset or empty."""
    environ = os.environ if environ is None else environ
    value = environ.get('ROS_HOME', '')
    return Path(value).expanduser() if value else Path('~/.ros').expanduser()


def resolve_record_folder(value: str,
                          environ: Optional[Mapping[str, str]] = None) -> Optional[Path]:
    """Return the folder ``record_folder`` names (None: '' = no recording).

    ``$ROS_HOME`` (or ``${ROS_HOME}``) is replaced by :func:`ros_home` and a leading ``~``
    by the home folder; nothing else is expanded.
    """
    if not value:
        return None
    for variable in ROS_HOME_VARIABLES:
        value = value.replace(variable, str(ros_home(environ)))
    return Path(value).expanduser()


def check_ros_name(name: str, value: str, kind: str = 'a ROS topic name',
                   preset: bool = True) -> None:
    """Refuse a malformed ROS name (white space, a trailing '/', '//') in parameter ``name``.

    With ``preset`` an empty name is allowed (the topic preset's name is taken), else
    refused. The message reads '<kind> such as '/joint_states'[, or '' for the preset]'.
    """
    if (not value and not preset) or (value and (
            any(c.isspace() for c in value) or value.endswith('/') or '//' in value)):
        _fail(name, value, f"{kind} such as '/joint_states'"
              + (", or '' for the preset" if preset else ''))


@dataclass(frozen=True)
class RobotNodeConfig(ParameterTable):
    """Base of the robot nodes' settings; each field of it and of a subclass is one ROS parameter.

    Its fields are the parameters every robot node has, with one name, default and
    description. A subclass is a frozen dataclass whose own fields are made with
    :func:`param`; the field descriptions are the parameter descriptions. It must have
    ``chunk_steps``, ``chunk_timeout_s``, ``max_queued_steps``, ``realtime_pacing``,
    ``output_height``, ``output_width`` and ``instruction_topic``, whose descriptions differ
    between the nodes. On construction the ROS parameter types are coerced (ints for
    doubles, empty lists) and every field is validated (:meth:`_check` is the subclass's
    part), raising ValueError quoting the bad value.
    """

    CHOICES: ClassVar[Mapping[str, Tuple[str, ...]]] = SHARED_CHOICES

    # robot
    robot_model: str = param('fr3', "arm model: 'fr3' or 'panda' (joint limits)")
    joint_prefix: str = param(
        AUTO_PREFIX, "joint and link name prefix; 'auto' = '<robot_model>_' (e.g. 'fr3_'), "
        "'' = no prefix")
    # commands
    velocity_units: str = param(
        'droid', "joint velocity units of the commands: 'droid' (normalised, [-1, 1], "
        "0.2 rad per step per unit) or 'rad_s'")
    max_episode_steps: int = param(
        0, 'control steps after which the episode stops accepting commands until '
        '~/reset (0 = no limit)')
    # outputs
    image_encoding: str = param(
        'rgb8', "encoding of the published images: 'rgb8' or 'bgra8' (what the ZED wrapper "
        'publishes)')
    sim_epoch_s: float = param(
        0.0, "simulated time of the first episode's step 0, s (sim time never goes back)")
    idle_clock_period_s: float = param(
        0.1, 'wall-clock period, s, at which /clock repeats the current sim time while no '
        'chunk is published (for late-joining use_sim_time clients; 0 = off)')
    record_folder: str = param(
        DEFAULT_RECORD_FOLDER, 'folder of the per-episode MCAP files, created if needed; '
        "$ROS_HOME is the ROS_HOME environment variable ('~/.ros' when unset, as for ROS "
        "logs) and ~ the home folder ('' = no recording)")
    recover_episodes: bool = param(
        True, 'at start-up, recover in place the unclosed episode files (of a killed node) '
        'found in record_folder and log what was kept and dropped; files that a running '
        'node is recording are left alone')
    # topics
    topic_preset: str = param(
        'droid', "names of the topics left empty: 'droid' or 'zed' (ZED-wrapper camera "
        'names)')
    joint_velocity_topic: str = param(
        '', 'input std_msgs/Float64MultiArray [7]: one step of joint velocities')
    gripper_topic: str = param(
        '', 'input std_msgs/Float64MultiArray [1]: gripper position, 0 open .. 1 closed')
    action_topic: str = param(
        '', 'input std_msgs/Float64MultiArray [8]: DROID action (7 velocities + gripper)')
    action_chunk_topic: str = param(
        '', 'input trajectory_msgs/JointTrajectory: a whole chunk of <= chunk_steps steps')
    exterior_1_image_topic: str = param('', 'output sensor_msgs/Image of view exterior_1')
    exterior_2_image_topic: str = param('', 'output sensor_msgs/Image of view exterior_2')
    wrist_image_topic: str = param('', 'output sensor_msgs/Image of the wrist view')
    exterior_1_camera_info_topic: str = param(
        '', "output sensor_msgs/CameraInfo of exterior_1 ('' = camera_info beside the image)")
    exterior_2_camera_info_topic: str = param(
        '', "output sensor_msgs/CameraInfo of exterior_2 ('' = camera_info beside the image)")
    wrist_camera_info_topic: str = param(
        '', "output sensor_msgs/CameraInfo of the wrist view ('' = camera_info beside the "
        'image)')
    joint_states_topic: str = param(
        '', 'output sensor_msgs/JointState: 7 arm joints + the finger joint')
    cartesian_pose_topic: str = param(
        '', 'output geometry_msgs/PoseStamped: the flange pose in the base frame')
    clock_topic: str = param('', 'output rosgraph_msgs/Clock: the simulated time')

    def __post_init__(self):
        """Coerce the ROS parameter types and validate every field."""
        coerce_parameters(self)
        if self.chunk_steps < 1:
            _fail('chunk_steps', self.chunk_steps, 'an integer >= 1')
        if self.max_queued_steps < self.chunk_steps:
            _fail('max_queued_steps', self.max_queued_steps,
                  f'at least chunk_steps ({self.chunk_steps})')
        if not self.chunk_timeout_s > 0:
            _fail('chunk_timeout_s', self.chunk_timeout_s, 'a number of seconds > 0')
        if self.max_episode_steps < 0:
            _fail('max_episode_steps', self.max_episode_steps, 'an integer >= 0')
        if self.sim_epoch_s < 0:
            _fail('sim_epoch_s', self.sim_epoch_s, 'a time >= 0 s')
        if self.idle_clock_period_s < 0:
            _fail('idle_clock_period_s', self.idle_clock_period_s, 'a period >= 0 s')
        self._check()
        for name in TOPIC_FIELDS + self._extra_topic_fields():
            check_ros_name(name, getattr(self, name))
        check_joint_prefix(self.joint_prefix)

    def _check(self) -> None:
        """Validate the subclass's own fields (raise with :func:`fail`)."""

    def _extra_topic_fields(self) -> Tuple[str, ...]:
        """Return the names of the subclass's topic fields outside TOPIC_FIELDS."""
        return ()

    @property
    def resolved_joint_prefix(self) -> str:
        """Return the joint prefix with 'auto' resolved to '<robot_model>_'."""
        return resolve_joint_prefix(self.robot_model, self.joint_prefix)

    def topics(self) -> TopicNames:
        """Return every topic name, the preset filling the names left empty."""
        return resolve_topics(self.topic_preset, {name: getattr(self, name)
                                                  for name in TOPIC_FIELDS})


def shared(name: str) -> Any:
    """Return a new field with the default and description of robot-node parameter ``name``.

    For a node that has some of :class:`RobotNodeConfig`'s parameters without being one.
    """
    item = next(item for item in fields(RobotNodeConfig) if item.name == name)
    return param(item.default, item.metadata['description'])


@dataclass(frozen=True)
class WorldModelNodeConfig(RobotNodeConfig):
    """Every setting of the world-model node; each field is one ROS parameter.

    The parameters every robot node has (:class:`RobotNodeConfig`'s) come first. The field
    descriptions (``dataclasses.fields(...)[i].metadata['description']``) are the
    parameter descriptions. Validation happens on construction and raises ValueError
    quoting the bad value.
    """

    NODE_NAME: ClassVar[str] = 'world_model_node'
    TITLE: ClassVar[str] = 'world-model node'
    CHOICES: ClassVar[Mapping[str, Tuple[str, ...]]] = CHOICES

    # model and sampling
    model: str = param(
        'default',
        "world model: 'default' (the trained model shipped in the package), another "
        "config name or 'random:NAME' (RANDOM untrained weights, logged as an error on "
        'every reset), or a checkpoint folder (config.json + model.safetensors)')
    device: str = param('cpu', "torch device of the model: 'cpu', 'cuda', 'cuda:1', ...")
    torch_threads: int = param(0, 'torch CPU threads (0 = torch default)')
    sampler_preset: str = param(
        'fast', 'diffusion sampler preset of latent models (the compositing default has its '
        "own few-step sampler): 'fast' (8 Euler steps), 'official' (50 Euler steps, as "
        "Ctrl-World), 'accurate' (25 Heun steps) or 'fidelity' (4 Euler steps, "
        "latent_default's best open-loop PSNR)")
    steps: int = param(0, "sampler steps (0 = the preset's; the compositing default: 1)")
    guidance: float = param(
        0.0, 'classifier-free guidance weight of the last future frame, >= 1 (0 = the '
        "preset's; 1 = no guidance)")
    history_mode: str = param(
        'stride', "history frames: 'stride' (fixed indices into the frame memory, as the "
        "reference code) or 'pose' (retrieval by pose, as the paper)")
    frame_fill: str = param(
        'hold', "images of the control steps between predicted 5 Hz frames: 'hold' or "
        "'interpolate'")
    adapter: str = param(
        'impedance_history', "joint-velocity -> joint-position adapter: 'impedance_history' "
        "(the default: the fitted physical model of the arm under DROID's impedance control "
        'given the last 10 commands the node ran and the joints it reported, fewer before 10 '
        "have run, none in an episode's first chunk), 'impedance' (that model without the "
        'history), '
        "'tracking' (fitted lag model), 'naive' (DROID target integration), 'mlp', "
        "'impedance:PATH', 'impedance_history:PATH', 'tracking:PATH', 'mlp:PATH' or "
        "'official:PATH' (the official Ctrl-World adapter weights)")
    seed: int = param(0, 'random seed; episode k (1, 2, ...) uses seed + k - 1')
    sampler_step_delay_s: float = param(
        0.0, 'test / debug aid: wall-clock wait, s, before every sampler step, making a '
        'prediction slow on purpose (SIGINT / SIGTERM still stop it at once; 0 = none)')
    # commands
    chunk_steps: int = param(15, 'control steps per predicted chunk (15 = 1 s at 15 Hz)')
    chunk_timeout_s: float = param(
        0.5, 'a partial chunk is predicted after this long (wall clock, s) without commands')
    max_queued_steps: int = param(
        150, 'bound on the command steps waiting for prediction; further commands are '
        'refused with a warning')
    # initial observation
    initial_observation: str = param(
        '', 'where episodes start: a DROID-format annotation JSON (frame initial_frame), '
        "an MCAP episode (its first images and joint state), 'neutral' (a grey scene at "
        "initial_joints, with a warning) or '' (initial_images if set, else the shipped "
        'simulator start frame)')
    initial_frame: int = param(0, 'video frame of the DROID annotation to start from')
    initial_images: Tuple[str, ...] = param(
        (), 'three image files (exterior_1, exterior_2, wrist) to start from, with '
        'initial_joints and initial_gripper')
    initial_joints: Tuple[float, ...] = param(
        (), 'initial joint positions [7], rad, for initial_images or the neutral scene '
        '(empty = the DROID reset pose)')
    initial_gripper: float = param(
        0.0, 'initial gripper position, 0 open .. 1 closed, for initial_images or the '
        'neutral scene')
    instruction: str = param(
        '', 'language instruction of the first episode (the latest message on '
        'instruction_topic replaces it from the next reset on)')
    # outputs
    output_height: int = param(
        0, "published image height, px (0 = the model's view height; set both or neither)")
    output_width: int = param(
        0, "published image width, px (0 = the model's view width; set both or neither)")
    realtime_pacing: bool = param(
        False, "publish a chunk's steps 1/15 s apart in wall-clock time (false = as a "
        'burst as soon as the chunk is predicted)')
    # topics
    instruction_topic: str = param(
        '', 'input std_msgs/String (transient local): the language instruction')

    def _check(self) -> None:
        self.imagination()  # validates the model, sampler, adapter and seed fields
        if self.initial_frame < 0:
            _fail('initial_frame', self.initial_frame, 'an integer >= 0')
        if not self.sampler_step_delay_s >= 0:
            _fail('sampler_step_delay_s', self.sampler_step_delay_s, 'a delay >= 0 s')
        self._check_images()
        self._check_initial_observation()

    def imagination(self) -> ImaginationSettings:
        """Return the imagination settings of these parameters (the same fields)."""
        return ImaginationSettings(**{item.name: getattr(self, item.name)
                                      for item in fields(ImaginationSettings)})

    def _check_images(self) -> None:
        sizes = (self.output_height, self.output_width)
        if (0 in sizes and sizes != (0, 0)) or min(sizes) < 0 or 0 < min(sizes) < 8:
            _fail('output_height/output_width', sizes,
                  "both 0 (the model's view size) or both >= 8 px")

    def _check_initial_observation(self) -> None:
        source = self.initial_observation
        if source and source != 'neutral' and not source.lower().endswith(('.json', '.mcap')):
            _fail('initial_observation', source,
                  "'', 'neutral' or the path of a DROID annotation '.json' or an MCAP "
                  "episode '.mcap'")
        if self.initial_images and len(self.initial_images) != len(VIEWS):
            _fail('initial_images', self.initial_images,
                  f'{len(VIEWS)} image files ({", ".join(VIEWS)}) or none')
        if source and self.initial_images:
            _fail('initial_images', self.initial_images,
                  f'empty when initial_observation is set ({source!r}): choose one source')
        if self.initial_joints and (len(self.initial_joints) != 7 or not all(
                math.isfinite(value) for value in self.initial_joints)):
            _fail('initial_joints', self.initial_joints, '7 finite joint positions (rad) or none')
        if not 0.0 <= self.initial_gripper <= 1.0:
            _fail('initial_gripper', self.initial_gripper, 'in [0, 1] (0 open, 1 closed)')


def parameter_names() -> Tuple[str, ...]:
    """Return every world-model node parameter name, in declaration order."""
    return WorldModelNodeConfig.parameter_names()


def parameter_descriptions() -> Dict[str, str]:
    """Return world-model node parameter name -> description."""
    return WorldModelNodeConfig.parameter_descriptions()


def parameter_defaults() -> Dict[str, Any]:
    """Return world-model node parameter name -> default value (tuples as lists)."""
    return WorldModelNodeConfig.parameter_defaults()


def parameter_choices(name: str) -> Optional[Tuple[str, ...]]:
    """Return the allowed values of world-model node parameter ``name`` (None: free-form)."""
    return WorldModelNodeConfig.parameter_choices(name)


def parameters_yaml() -> str:
    """Return ``config/world_model_node.yaml``: the defaults with their descriptions."""
    return WorldModelNodeConfig.parameters_yaml()


def parameters_markdown() -> str:
    """Return the parameter table of ``msg_docs/world_model_node.md``."""
    return WorldModelNodeConfig.parameters_markdown()
