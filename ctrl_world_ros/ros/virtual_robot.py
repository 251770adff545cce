"""The processes of the virtual robot: a robot node and, optionally, a policy client.

:class:`VirtualRobotLaunch` holds the arguments of ``launch/virtual_robot.launch.py`` (for
users with a full ROS 2 install: ``ros2 launch ctrl_world_ros virtual_robot.launch.py
robot:=sim policy:=...``) and :func:`process_specs` turns them into the same processes for
``ctrl-world launch`` (PyPI wheels only). Both start

* the robot: ``world_model_node`` (``robot:=imagined``, the world model imagines the
  observations) or ``sim_robot_node`` (``robot:=sim``, the reference simulator), with its
  shipped parameters file (or the one given), ``model`` / ``task`` and ``record_folder``;
* with a non-empty ``policy``: ``policy_client_node`` (its parameters file, ``policy``,
  ``max_steps``, ``instruction`` (published for the world model, which takes it as an
  input), ``use_sim_time: true``), remapped onto the chosen robot: both robots have the
  same topics, only the reset service differs
  (``-r /world_model_node/reset:=/sim_robot_node/reset`` for the simulator).

No rclpy here; the nodes run as ``python -m ctrl_world_ros.ros.<node>`` with this
interpreter.
"""

from dataclasses import dataclass, field, fields
import os
from pathlib import Path
import sys
from types import MappingProxyType
from typing import Any, Dict, List, Mapping, Optional, Tuple

from ctrl_world_ros.launching.supervisor import ProcessSpec
from ctrl_world_ros.ros.node_config import DEFAULT_RECORD_FOLDER
from ctrl_world_ros.ros.parameter_table import param, yaml_value

PACKAGE = 'ctrl_world_ros'
ROBOTS = ('imagined', 'sim')
"""Values of ``robot``: the world model's imagined robot, or the simulator."""
ROBOT_NODES: Mapping[str, str] = MappingProxyType({
    'imagined': 'world_model_node', 'sim': 'sim_robot_node'})
"""Node (and executable) name of each robot."""
CLIENT_NODE = 'policy_client_node'
CLIENT_RESET_SERVICE = '/world_model_node/reset'
"""The client's default ``reset_service`` (the world-model node's)."""
EXTRA_CLIENT_PARAMETERS = ('use_sim_time',)
"""Parameters a node has besides its settings dataclass's fields."""


def reset_service(robot: str) -> str:
    """Return the reset service of ``robot``'s node."""
    return f'/{ROBOT_NODES[robot]}/reset'


def package_share() -> Path:
    """Return the folder holding ``config/`` and ``launch/`` of this package.

    The source tree when this package runs from one (an editable install), else
    ``<prefix>/share/ctrl_world_ros`` of the first ``AMENT_PREFIX_PATH`` entry or of
    ``sys.prefix`` (where a wheel installs its data files) that has it.
    """
    source = Path(__file__).resolve().parents[2]
    if (source / 'package.xml').is_file() and (source / 'config').is_dir():
        return source
    prefixes = [entry for entry in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
                if entry] + [sys.prefix]
    for prefix in prefixes:
        share = Path(prefix) / 'share' / PACKAGE
        if (share / 'config').is_dir():
            return share
    raise FileNotFoundError(f'no share/{PACKAGE}/config under {prefixes} (is the package '
                            'installed?)')


def default_params_file(node: str) -> str:
    """Return the shipped parameters file of ``node`` (``config/<node>.yaml``)."""
    return str(package_share() / 'config' / f'{node}.yaml')


def parameter_value(value: Any) -> str:
    """Return ``value`` as the YAML text of a ``-p name:=value`` argument (one line)."""
    return yaml_value(value, width=10_000)


def _node_parameter_names(node: str) -> Tuple[str, ...]:
    if node == 'world_model_node':
        from ctrl_world_ros.ros.node_config import WorldModelNodeConfig as config
    elif node == 'sim_robot_node':
        from ctrl_world_ros.ros.sim_robot_config import SimRobotNodeConfig as config
    else:
        from ctrl_world_ros.ros.policy_client_config import PolicyClientConfig as config
    return config.parameter_names() + EXTRA_CLIENT_PARAMETERS


argument = param
"""Return a dataclass field that is one launch argument: its default and description."""


@dataclass(frozen=True)
class VirtualRobotLaunch:
    """The launch arguments (the launch file's, same names and defaults) and overrides.

    ``robot_parameters`` and ``client_parameters`` are further ``-p`` overrides of the
    robot node and the client (``ctrl-world launch`` only; with ``ros2 launch`` put them in
    a parameters file). Validated on construction (ValueError quoting the bad value).
    """

    robot: str = argument('imagined', "the robot: 'imagined' (world_model_node) or 'sim' "
                          '(sim_robot_node)')
    policy: str = argument('', "policy spec of the policy client ('' = no client), e.g. "
                           "'scripted:picker_expert' or 'openpi:HOST:PORT'")
    instruction: str = argument(
        '', "the client's language instruction ('' = the robot's: the simulator publishes "
        "its task's; with robot:=imagined the client also publishes it, and the world model "
        'conditions the episode on it)')
    model: str = argument('default', "world model of robot:=imagined (the node's model "
                          'parameter)')
    task: str = argument('pick_place', "task of robot:=sim (the node's task parameter)")
    record_folder: str = argument(DEFAULT_RECORD_FOLDER, "the robot's record_folder ('' = "
                                  'no recording)')
    max_steps: int = argument(0, "the client's max_steps: control steps of its episode (0 = "
                              'unlimited)')
    world_model_params_file: str = argument(
        '', "parameters file of world_model_node ('' = the shipped config/world_model_node"
        '.yaml)')
    sim_params_file: str = argument(
        '', "parameters file of sim_robot_node ('' = the shipped config/sim_robot_node.yaml)")
    client_params_file: str = argument(
        '', "parameters file of policy_client_node ('' = the shipped "
        'config/policy_client_node.yaml)')
    robot_parameters: Mapping[str, Any] = field(default_factory=dict)
    client_parameters: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        """Check the robot, the policy and the parameter names."""
        if self.robot not in ROBOTS:
            raise ValueError(f'robot must be one of {ROBOTS}, got {self.robot!r}')
        if not isinstance(self.max_steps, int) or isinstance(self.max_steps, bool) \
                or self.max_steps < 0:
            raise ValueError(f'max_steps must be an integer >= 0, got {self.max_steps!r}')
        for name in ('policy', 'instruction', 'model', 'task', 'record_folder',
                     'world_model_params_file', 'sim_params_file', 'client_params_file'):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f'{name} must be a string, got {getattr(self, name)!r}')
        for name in ('world_model_params_file', 'sim_params_file', 'client_params_file'):
            path = getattr(self, name)
            if path and not Path(path).expanduser().is_file():
                raise ValueError(f'{name}: no parameters file at {path!r}')
        checks = (('robot_parameters', self.robot_node, self.robot_parameters),
                  ('client_parameters', CLIENT_NODE, self.client_parameters))
        for label, node, overrides in checks:
            if not isinstance(overrides, Mapping):
                raise ValueError(f'{label} must be a mapping of parameter names to values, '
                                 f'got {overrides!r}')
            unknown = sorted(set(overrides) - set(_node_parameter_names(node)))
            if unknown:
                raise ValueError(f'{label}: {node} has no parameters {unknown}')
        if self.client_parameters and not self.policy:
            raise ValueError("client_parameters given but policy is '' (no client)")

    @classmethod
    def argument_names(cls) -> Tuple[str, ...]:
        """Return the launch arguments' names (the launch file declares the same)."""
        return tuple(item.name for item in fields(cls) if 'description' in item.metadata)

    @classmethod
    def argument_descriptions(cls) -> Dict[str, str]:
        """Return launch argument name -> description."""
        return {item.name: item.metadata['description'] for item in fields(cls)
                if 'description' in item.metadata}

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> 'VirtualRobotLaunch':
        """Build from a mapping (a YAML file's): the arguments and the two override maps."""
        known = set(cls.argument_names()) | {'robot_parameters', 'client_parameters'}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f'unknown launch settings {unknown}; known: {sorted(known)}')
        values = dict(values)
        for name in ('robot_parameters', 'client_parameters'):
            if values.get(name) is None:
                values.pop(name, None)
        return cls(**values)

    @property
    def robot_node(self) -> str:
        """Return the robot's node name."""
        return ROBOT_NODES[self.robot]

    def robot_command(self) -> List[str]:
        """Return the robot node's command line."""
        if self.robot == 'imagined':
            params_file = self.world_model_params_file or default_params_file(self.robot_node)
            own = {'model': self.model}
        else:
            params_file = self.sim_params_file or default_params_file(self.robot_node)
            own = {'task': self.task}
        parameters = {**own, 'record_folder': self.record_folder, **self.robot_parameters}
        return _node_command(self.robot_node, params_file, parameters, {})

    def client_command(self) -> Optional[List[str]]:
        """Return the policy client's command line (None without a policy)."""
        if not self.policy:
            return None
        params_file = self.client_params_file or default_params_file(CLIENT_NODE)
        parameters = {'policy': self.policy, 'max_steps': self.max_steps,
                      'instruction': self.instruction,
                      'publish_instruction': bool(self.instruction) and self.robot == 'imagined',
                      'use_sim_time': True, **self.client_parameters}
        remaps = ({} if reset_service(self.robot) == CLIENT_RESET_SERVICE
                  else {CLIENT_RESET_SERVICE: reset_service(self.robot)})
        return _node_command(CLIENT_NODE, params_file, parameters, remaps)


def _node_command(node: str, params_file: str, parameters: Mapping[str, Any],
                  remaps: Mapping[str, str]) -> List[str]:
    command = [sys.executable, '-m', f'{PACKAGE}.ros.{node}', '--ros-args',
               '--params-file', str(Path(params_file).expanduser())]
    for name, value in parameters.items():
        command += ['-p', f'{name}:={parameter_value(value)}']
    for source, target in remaps.items():
        command += ['-r', f'{source}:={target}']
    return command


def process_specs(launch: VirtualRobotLaunch,
                  env: Optional[Mapping[str, str]] = None) -> List[ProcessSpec]:
    """Return the processes of ``launch``: the robot, then the client (if any)."""
    base = dict(os.environ if env is None else env)
    base.setdefault('PYTHONUNBUFFERED', '1')  # lines reach the prefixed output at once
    specs = [ProcessSpec(launch.robot_node, launch.robot_command(), base)]
    client = launch.client_command()
    if client is not None:
        specs.append(ProcessSpec(CLIENT_NODE, client, base))
    return specs
