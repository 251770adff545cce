"""``launch/virtual_robot.launch.py``, checked statically, and ``ctrl-world launch --print``.

The launch file needs ``launch`` / ``launch_ros`` (a full ROS 2 install, not on PyPI), so
it is read with ``ast``: every executable it names is a console script of setup.py, every
parameters file is in config/, every parameter is one of its node's, its arguments are
those of ``ctrl-world launch``, and its remapping is the one ``ctrl-world launch`` uses.
"""

import ast
from distutils.core import run_setup
import os
from pathlib import Path
import re
import shlex

import pytest
import yaml

from ctrl_world_ros.cli.main import main
from ctrl_world_ros.ros.node_config import DEFAULT_RECORD_FOLDER, WorldModelNodeConfig
from ctrl_world_ros.ros.policy_client_config import PolicyClientConfig
from ctrl_world_ros.ros.sim_robot_config import SimRobotNodeConfig
from ctrl_world_ros.ros.virtual_robot import (
    CLIENT_NODE, CLIENT_RESET_SERVICE, EXTRA_CLIENT_PARAMETERS, process_specs, reset_service,
    ROBOT_NODES, VirtualRobotLaunch)

REPO_ROOT = Path(__file__).resolve().parents[2]
LAUNCH_FILE = REPO_ROOT / 'launch' / 'virtual_robot.launch.py'
CONFIGS = {config.NODE_NAME: config for config in (
    WorldModelNodeConfig, SimRobotNodeConfig, PolicyClientConfig)}


def _tree() -> ast.Module:
    return ast.parse(LAUNCH_FILE.read_text(), filename=str(LAUNCH_FILE))


def _calls(name: str):
    return [node for node in ast.walk(_tree()) if isinstance(node, ast.Call)
            and getattr(node.func, 'id', getattr(node.func, 'attr', None)) == name]


def _keyword(call: ast.Call, name: str):
    return next((k.value for k in call.keywords if k.arg == name), None)


def _console_scripts():
    cwd = os.getcwd()
    os.chdir(REPO_ROOT)
    try:
        distribution = run_setup('setup.py', stop_after='init')
    finally:
        os.chdir(cwd)
    scripts = {}
    for line in distribution.entry_points['console_scripts']:
        name, target = (part.strip() for part in line.split('='))
        scripts[name] = target
    return scripts, distribution.data_files


def test_every_executable_is_a_console_script_of_its_node_module():
    scripts, _ = _console_scripts()
    nodes = _calls('Node')
    assert len(nodes) == 3  # the two robots, and one client (made per robot)
    executables = set()
    for call in nodes:
        executable = _keyword(call, 'executable').value
        assert _keyword(call, 'package').id == 'PACKAGE'
        assert _keyword(call, 'name').value == executable  # the params files' top key
        assert scripts[executable] == f'ctrl_world_ros.ros.{executable}:main'
        executables.add(executable)
    assert executables == {*ROBOT_NODES.values(), CLIENT_NODE}


def test_every_parameter_named_is_one_of_its_node_s():
    for call in _calls('Node'):
        executable = _keyword(call, 'executable').value
        known = set(CONFIGS[executable].parameter_names()) | set(EXTRA_CLIENT_PARAMETERS)
        (overrides,) = [item for item in _keyword(call, 'parameters').elts
                        if isinstance(item, ast.Dict)]
        names = {key.value for key in overrides.keys}
        assert names and names <= known, (executable, names - known)


def test_every_parameters_file_exists_and_is_its_node_s():
    files = [call.args[0].value for call in _calls('_config')
             if call.args and isinstance(call.args[0], ast.Constant)]
    assert sorted(files) == ['policy_client_node.yaml', 'sim_robot_node.yaml',
                             'world_model_node.yaml']
    for name in files:
        loaded = yaml.safe_load((REPO_ROOT / 'config' / name).read_text())
        node = name[:-len('.yaml')]
        assert set(loaded[node]['ros__parameters']) == set(CONFIGS[node].parameter_names())
    assert '_config(name)' in LAUNCH_FILE.read_text().replace(' ', '')  # share/config/NAME


def test_the_arguments_are_those_of_ctrl_world_launch_with_the_same_defaults():
    declared = {}
    for call in _calls('DeclareLaunchArgument'):
        default = _keyword(call, 'default_value')
        declared[call.args[0].value] = (default.value if isinstance(default, ast.Constant)
                                        else None)  # a shipped parameters file
    assert tuple(declared) == VirtualRobotLaunch.argument_names()
    defaults = VirtualRobotLaunch()
    for name, value in declared.items():
        if value is not None:
            assert value == str(getattr(defaults, name)), name
    assert declared['record_folder'] == DEFAULT_RECORD_FOLDER
    (choices,) = [_keyword(c, 'choices') for c in _calls('DeclareLaunchArgument')
                  if c.args[0].value == 'robot']
    assert [item.value for item in choices.elts] == list(ROBOT_NODES)


def test_the_client_is_remapped_onto_each_robot_as_ctrl_world_launch_does():
    assert PolicyClientConfig().reset_service == CLIENT_RESET_SERVICE
    clients = {call.args[0].value: call.args[1].value for call in _calls('_client')}
    assert clients == {robot: reset_service(robot) for robot in ROBOT_NODES}
    for robot, service in clients.items():
        (client,) = [spec for spec in process_specs(
            VirtualRobotLaunch(robot=robot, policy='hold')) if spec.name == CLIENT_NODE]
        remaps = [client.command[i + 1] for i, word in enumerate(client.command)
                  if word == '-r']
        assert remaps == ([] if service == CLIENT_RESET_SERVICE
                          else [f'{CLIENT_RESET_SERVICE}:={service}'])


def test_setup_installs_the_launch_file():
    _, data_files = _console_scripts()
    installed = dict(data_files)
    assert installed['share/ctrl_world_ros/launch'] == ['launch/virtual_robot.launch.py']


def test_ctrl_world_launch_prints_the_processes_of_its_arguments(tmp_path, capsys):
    config = tmp_path / 'robot.yaml'
    config.write_text(yaml.safe_dump({
        'robot': 'sim', 'policy': 'joints:0,0,0,-2,0,2,0@30', 'max_steps': 60,
        'robot_parameters': {'output_height': 48, 'output_width': 64},
        'client_parameters': {'exit_when_done': True}}))
    assert main(['launch', '--config', str(config), 'max_steps:=30', 'record_folder:=',
                 '--robot-param', 'seed:=3', '--print']) == 0
    lines = dict(line.split(': ', 1) for line in capsys.readouterr().out.splitlines())
    robot = shlex.split(lines['sim_robot_node'])
    client = shlex.split(lines['policy_client_node'])
    assert robot[1:4] == ['-m', 'ctrl_world_ros.ros.sim_robot_node', '--ros-args']
    assert robot[robot.index('--params-file') + 1] == str(REPO_ROOT / 'config' /
                                                          'sim_robot_node.yaml')
    assert {'task:=pick_place', "record_folder:=''", 'output_height:=48',
            'seed:=3'} <= set(robot)
    assert {'policy:=joints:0,0,0,-2,0,2,0@30', 'max_steps:=30', 'use_sim_time:=true',
            'exit_when_done:=true', '/world_model_node/reset:=/sim_robot_node/reset'} <= set(
        client)


@pytest.mark.parametrize('argv, message', [
    (['robot:=real'], "robot must be one of ('imagined', 'sim'), got 'real'"),
    (['robots:=sim'], "unknown launch argument 'robots'"),
    (['max_steps:=many'], "max_steps must be an integer, got 'many'"),
    (['--robot-param', 'no_such:=1'], 'robot_parameters: world_model_node has no parameters '
                                      "['no_such']"),
    (['--client-param', 'max_steps:=1'], "client_parameters given but policy is ''"),
    (['robot'], "a launch argument must be NAME:=VALUE, got 'robot'"),
    (['world_model_params_file:=/no/such.yaml'], 'no parameters file at'),
])
def test_bad_launch_arguments_exit_2_with_a_message(argv, message, capsys):
    assert main(['launch', *argv, '--print']) == 2
    assert message in capsys.readouterr().err


def test_the_doc_lists_every_argument():
    doc = (REPO_ROOT / 'msg_docs' / 'launch.md').read_text()
    section = doc.split('\n## Arguments', 1)[1].split('\n## ', 1)[0]
    documented = re.findall(r'^\| `([a-z_]+)` \|', section, flags=re.MULTILINE)
    assert tuple(documented) == VirtualRobotLaunch.argument_names()
