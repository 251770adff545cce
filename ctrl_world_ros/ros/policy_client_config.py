"""Settings of the policy client node: one typed, frozen dataclass = the ROS parameters.

:class:`PolicyClientConfig` is the single source of truth for the parameter names,
defaults and descriptions of ``policy_client_node``: the node declares one ROS parameter
per field, ``config/policy_client_node.yaml`` and the parameter table of
``msg_docs/policy_client_node.md`` are generated from it (:meth:`parameters_yaml`,
:meth:`parameters_markdown`, in the robot nodes' format; a test keeps them equal). The
topic parameters take the robot nodes' presets (``topic_preset``: an empty name is the
preset's), so one client fits the simulator node, the world-model node and a real DROID
robot, switched by remapping. No rclpy here.

Also here: the camera calibration file the node reads (``calibration_file``), a JSON
object mapping view name -> ``CameraCalibration.to_dict()``.
"""

from dataclasses import dataclass
import difflib
import json
from pathlib import Path
from types import MappingProxyType
from typing import ClassVar, Dict, Mapping, Tuple, Union

from ctrl_world_ros.policies.base import CameraCalibration
from ctrl_world_ros.ros.node_config import (
    check_joint_prefix, check_ros_name, fail, resolve_joint_prefix, shared, SHARED_CHOICES,
    TOPIC_PRESETS, VIEWS)
from ctrl_world_ros.ros.parameter_table import coerce_parameters, param, ParameterTable

MODES = ('chunk', 'stream')
"""``mode`` values: one JointTrajectory per chunk (sim time), or one action per 15 Hz tick."""

RELIABILITIES = ('reliable', 'best_effort')
"""``image_reliability`` values."""

POLICY_CLIENT_CHOICES: Mapping[str, Tuple[str, ...]] = MappingProxyType({
    'mode': MODES, 'image_reliability': RELIABILITIES,
    'robot_model': SHARED_CHOICES['robot_model'],
    'topic_preset': SHARED_CHOICES['topic_preset']})
"""Allowed values of the node's fixed-set string parameters."""

_CLIENT_TOPICS = ('joint_states_topic', 'exterior_1_image_topic', 'exterior_2_image_topic',
                  'wrist_image_topic', 'action_topic', 'action_chunk_topic',
                  'instruction_topic')
"""Topic fields whose empty value takes the name of ``topic_preset``."""


@dataclass(frozen=True)
class ClientTopics:
    """The resolved topic names of the client (preset applied; before ROS remapping)."""

    joint_states: str
    images: Mapping[str, str]
    action: str
    action_chunk: str
    instruction: str
    status: str


@dataclass(frozen=True)
class PolicyClientConfig(ParameterTable):
    """Every setting of the policy client node; each field is one ROS parameter.

    The field descriptions are the parameter descriptions. On construction the ROS
    parameter types are coerced (ints for doubles, empty lists) and every field is
    validated, raising ValueError quoting the bad value. ``use_sim_time`` is the standard
    ROS parameter and not a field.
    """

    NODE_NAME: ClassVar[str] = 'policy_client_node'
    TITLE: ClassVar[str] = 'policy client node'
    CHOICES: ClassVar[Mapping[str, Tuple[str, ...]]] = POLICY_CLIENT_CHOICES
    DYNAMIC: ClassVar[Tuple[str, ...]] = ()

    # policy
    policy: str = param(
        'hold', "policy spec: 'hold', 'joints:Q1,...,Q7[@STEPS]', 'scripted:NAME' or "
        "'openpi:HOST:PORT' (ctrl_world_ros.policies.registry)")
    seed: int = param(0, "random seed of the policy (make_policy's seed), >= 0")
    instruction: str = param(
        '', "language instruction given to the policy ('' = the latest message on "
        'instruction_topic, which the simulator node publishes at every reset)')
    publish_instruction: bool = param(
        False, 'publish instruction (latched) on instruction_topic before the reset, for '
        'robots that take it as an input (the world-model node conditions the new episode '
        'on it); needs a non-empty instruction')
    instruction_wait_s: float = param(
        2.0, "with instruction '', how long (wall clock, s) to wait for an instruction "
        "message of the new episode before using the latest one received (or '')")
    calibration_file: str = param(
        '', 'camera calibration JSON: view name -> {width, height, fx, fy, cx, cy, pose '
        "[4x4] in the robot base frame} ('' = an uncalibrated rig)")
    views: Tuple[str, ...] = param(
        VIEWS, 'camera views of the observation; the client waits for one image of each at '
        "the joint state's stamp ([] = joints only); of 'exterior_1', 'exterior_2', "
        "'wrist'")
    # execution
    mode: str = param(
        'chunk', "'chunk': each inferred chunk is one JointTrajectory on action_chunk_topic, "
        "then the client waits for the robot's observation after its last step (sim-time "
        "robots: the simulator and world-model nodes); 'stream': one Float64MultiArray [8] "
        'on action_topic per 15 Hz tick of the node clock (real robots, wall-clock drivers)')
    open_loop_horizon: int = param(
        0, 'actions executed of each inferred chunk before the next inference (0 = the '
        "whole chunk; openpi's DROID example uses 8)")
    chunk_points: int = param(
        15, "chunk mode: most points per JointTrajectory message (the robot's chunk_steps); "
        'longer chunks are sent as several messages')
    max_steps: int = param(
        0, 'control steps of the episode (the budget); the client stops sending actions '
        'after them (0 = unlimited)')
    exit_when_done: bool = param(
        False, 'shut the node down when the episode is done (exit status 0) or failed (exit '
        'status 1)')
    reset_robot: bool = param(
        True, 'call reset_service (std_srvs/Trigger) before the episode; false for robots '
        'without one (a real robot)')
    reset_service: str = param(
        '/world_model_node/reset', "the robot's reset service (the simulator node's: "
        '/sim_robot_node/reset; remapping the name works too)')
    timeout_s: float = param(
        120.0, 'wall-clock limit, s, of every wait for the robot: its command subscription, '
        'its reset, each observation (0 = wait forever)')
    sync_tolerance_s: float = param(
        0.03, 'an image belongs to a joint state when their stamps differ by at most this, '
        's (the robots of this package stamp both with the step time)')
    image_reliability: str = param(
        'reliable', "QoS reliability of the image subscriptions: 'reliable' (the robot "
        "nodes, the ZED wrapper) or 'best_effort' (for best-effort camera drivers)")
    # robot
    robot_model: str = param(
        'fr3', "arm model: 'fr3' or 'panda' (names the joints with joint_prefix 'auto')")
    joint_prefix: str = shared('joint_prefix')
    # topics
    topic_preset: str = shared('topic_preset')
    joint_states_topic: str = param(
        '', 'input sensor_msgs/JointState: the 7 arm joints (rad) and the finger joint (m)')
    exterior_1_image_topic: str = param('', 'input sensor_msgs/Image of view exterior_1')
    exterior_2_image_topic: str = param('', 'input sensor_msgs/Image of view exterior_2')
    wrist_image_topic: str = param('', 'input sensor_msgs/Image of the wrist view')
    action_topic: str = param(
        '', 'output std_msgs/Float64MultiArray [8] (stream mode): one DROID action')
    action_chunk_topic: str = param(
        '', 'output trajectory_msgs/JointTrajectory (chunk mode): one chunk of DROID actions')
    instruction_topic: str = param(
        '', 'std_msgs/String (transient local): the language instruction; an input, or '
        'the output of publish_instruction')
    status_topic: str = param(
        '~/status', 'output std_msgs/String (transient local): JSON of the client state, '
        'after every change')

    def __post_init__(self) -> None:
        """Coerce the ROS parameter types and validate every field."""
        coerce_parameters(self)
        if not self.policy.strip():
            fail('policy', self.policy, "a policy spec such as 'hold' or 'openpi:HOST:PORT'")
        for name in ('seed', 'open_loop_horizon', 'max_steps'):
            if getattr(self, name) < 0:
                fail(name, getattr(self, name), 'an integer >= 0')
        if self.chunk_points < 1:
            fail('chunk_points', self.chunk_points, 'an integer >= 1')
        for name in ('timeout_s', 'instruction_wait_s'):
            if getattr(self, name) < 0:
                fail(name, getattr(self, name), 'a number of seconds >= 0')
        if not 0.0 < self.sync_tolerance_s < 1.0:
            fail('sync_tolerance_s', self.sync_tolerance_s, 'a number of seconds in (0, 1)')
        unknown = [view for view in self.views if view not in VIEWS]
        if unknown or len(set(self.views)) != len(self.views):
            fail('views', self.views, f'distinct views of {VIEWS}')
        if self.publish_instruction and not self.instruction:
            fail('instruction', self.instruction,
                 'a non-empty instruction when publish_instruction is true')
        names = _CLIENT_TOPICS + ('status_topic',) + (
            ('reset_service',) if self.reset_robot else ())
        for name in names:
            check_ros_name(name, getattr(self, name), 'a ROS name', name in _CLIENT_TOPICS)
        check_joint_prefix(self.joint_prefix)

    @property
    def resolved_joint_prefix(self) -> str:
        """Return the joint prefix with 'auto' resolved to '<robot_model>_'."""
        return resolve_joint_prefix(self.robot_model, self.joint_prefix)

    def topics(self) -> ClientTopics:
        """Return every topic name, the preset filling the names left empty."""
        preset = TOPIC_PRESETS[self.topic_preset]

        def name(key: str) -> str:
            return getattr(self, key) or preset[key]

        return ClientTopics(
            joint_states=name('joint_states_topic'),
            images={view: name(f'{view}_image_topic') for view in self.views},
            action=name('action_topic'), action_chunk=name('action_chunk_topic'),
            instruction=name('instruction_topic'), status=self.status_topic)

    # the parameter table (the robot nodes' format: node_config.RobotNodeConfig)


def load_calibration_file(path: Union[str, Path]) -> Dict[str, CameraCalibration]:
    """Read a calibration JSON file: view name -> ``CameraCalibration.to_dict()``.

    Raises:
        ValueError: the file cannot be read, is not JSON, names an unknown view, or an
            entry is not a valid calibration (the message names the file and the view).

    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding='utf-8'))
    except OSError as error:
        raise ValueError(f'cannot read the calibration file {str(path)!r}: '
                         f'{error.strerror or error}') from None
    except ValueError as error:
        raise ValueError(f'calibration file {str(path)!r} is not JSON: {error}') from None
    if not isinstance(data, dict) or not data:
        raise ValueError(f'calibration file {str(path)!r} must hold a JSON object view name '
                         f'-> calibration (views {VIEWS}), got {type(data).__name__} '
                         f'{data!r:.60}')
    calibrations = {}
    for view, entry in data.items():
        if view not in VIEWS:
            close = difflib.get_close_matches(str(view), VIEWS, n=1)
            hint = f'; did you mean {close[0]!r}?' if close else ''
            raise ValueError(f'calibration file {str(path)!r}: unknown view {view!r}{hint} '
                             f'(views {VIEWS})')
        try:
            if not isinstance(entry, dict):
                raise ValueError(f'expected an object, got {entry!r:.60}')
            calibration = CameraCalibration.from_dict(entry)
        except (ValueError, TypeError) as error:
            raise ValueError(f'calibration file {str(path)!r}, view {view!r}: {error}') from None
        calibrations[view] = calibration
    return calibrations


def save_calibration_file(path: Union[str, Path],
                          calibrations: Mapping[str, CameraCalibration]) -> Path:
    """Write ``calibrations`` (view name -> calibration) as a calibration JSON file."""
    path = Path(path)
    path.write_text(json.dumps({view: calibration.to_dict()
                                for view, calibration in calibrations.items()}, indent=2)
                    + '\n', encoding='utf-8')
    return path
