"""``ctrl-world launch``: the virtual robot and a policy client with one command.

For users with only the PyPI wheels (no ``ros2 launch``): the same processes as
``launch/virtual_robot.launch.py``, from the same arguments given as ``NAME:=VALUE``, from
a YAML file (``--config``), or both (the command line wins)::

    ctrl-world launch                                  # the imagined robot alone
    ctrl-world launch robot:=sim policy:=scripted:picker_expert max_steps:=150
    ctrl-world launch --config my_robot.yaml --robot-param torch_threads:=1

Every output line is prefixed with its process's name; Ctrl-C (SIGINT) and SIGTERM are
forwarded to every process; when one process fails the others are stopped; the exit
status is that of the process that failed (0 after a clean Ctrl-C). See
``msg_docs/launch.md``.
"""

import argparse
from pathlib import Path
import shlex
import sys
from typing import Any, Dict, List, Sequence

import yaml

from ctrl_world_ros.launching.supervisor import STOP_TIMEOUT_S, Supervisor
from ctrl_world_ros.ros.process_exit import exit_now
from ctrl_world_ros.ros.virtual_robot import (
    process_specs, ROBOTS, VirtualRobotLaunch)

_INTEGER_ARGUMENTS = ('max_steps',)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``launch`` command to the ``ctrl-world`` subparsers."""
    arguments = VirtualRobotLaunch.argument_descriptions()
    defaults = VirtualRobotLaunch()
    lines = '\n'.join(f'  {name}:={getattr(defaults, name)!r}  {text}'
                      for name, text in arguments.items())
    parser = subparsers.add_parser(
        'launch', help='start the virtual robot (and a policy client) with one command',
        description=__doc__.split('\n\n', 1)[0] + '\n\nLaunch arguments (NAME:=VALUE, '
        f'defaults shown):\n{lines}', formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('arguments', nargs='*', metavar='NAME:=VALUE',
                        help=f'launch arguments, e.g. robot:=sim (robot is one of {ROBOTS})')
    parser.add_argument('--config', default=None, metavar='FILE',
                        help='YAML file of launch arguments, plus robot_parameters and '
                             'client_parameters mappings (parameter overrides)')
    parser.add_argument('--robot-param', action='append', default=[], metavar='NAME:=VALUE',
                        help='a parameter override of the robot node (repeatable; the value '
                             'in YAML syntax, as ros2 -p)')
    parser.add_argument('--client-param', action='append', default=[], metavar='NAME:=VALUE',
                        help='a parameter override of the policy client (repeatable)')
    parser.add_argument('--stop-timeout', type=float, default=STOP_TIMEOUT_S, metavar='S',
                        help='seconds from SIGINT to SIGTERM and from SIGTERM to SIGKILL when '
                             f'stopping (default {STOP_TIMEOUT_S:g})')
    parser.add_argument('--print', action='store_true', dest='print_only',
                        help='print the processes (one command line each) and exit')
    parser.set_defaults(handler=run_launch)
    return parser


def _split(text: str, what: str) -> List[str]:
    name, separator, value = text.partition(':=')
    if not separator or not name:
        raise ValueError(f'{what} must be NAME:=VALUE, got {text!r}')
    return [name, value]


def parse_assignments(items: Sequence[str], what: str) -> Dict[str, Any]:
    """Return ``NAME:=VALUE`` parameter assignments, the values parsed as YAML (as ros2 -p)."""
    values = {}
    for item in items:
        name, text = _split(item, what)
        try:
            values[name] = yaml.safe_load(text) if text else ''
        except yaml.YAMLError as error:
            raise ValueError(f'{what} {item!r}: not a YAML value: {error}') from None
        if values[name] is None:
            values[name] = ''
    return values


def launch_settings(args: argparse.Namespace) -> VirtualRobotLaunch:
    """Return the launch of ``--config``, then the command line's arguments and overrides."""
    values: Dict[str, Any] = {}
    if args.config:
        path = Path(args.config).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f'no launch configuration file at {path}')
        try:
            loaded = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as error:
            raise ValueError(f'{path} is not YAML: {error}') from None
        if not isinstance(loaded, dict):
            raise ValueError(f'{path} must hold a mapping of launch settings, got '
                             f'{type(loaded).__name__}')
        values.update(loaded)
    known = VirtualRobotLaunch.argument_names()
    for item in args.arguments:
        name, text = _split(item, 'a launch argument')
        if name not in known:
            raise ValueError(f'unknown launch argument {name!r}; known: {list(known)}')
        if name in _INTEGER_ARGUMENTS:
            try:
                values[name] = int(text)
            except ValueError:
                raise ValueError(f'{name} must be an integer, got {text!r}') from None
        else:
            values[name] = text  # as ros2 launch: the text as given ('' from NAME:=)
    for key, items, what in (('robot_parameters', args.robot_param, '--robot-param'),
                             ('client_parameters', args.client_param, '--client-param')):
        if items:
            values[key] = {**(values.get(key) or {}), **parse_assignments(items, what)}
    return VirtualRobotLaunch.from_mapping(values)


def run_launch(args: argparse.Namespace) -> int:
    """Handle ``launch``: run the processes until they end, then end this process.

    The process ends with the exit status (:func:`ctrl_world_ros.ros.process_exit
    .exit_now`: the ``ctrl-world`` command has torch loaded, whose teardown took seconds);
    ``--print`` returns 0.
    """
    launch = launch_settings(args)
    specs = process_specs(launch)
    if args.print_only:
        for spec in specs:
            print(f'{spec.name}: {shlex.join(spec.command)}')
        return 0
    supervisor = Supervisor(specs, out=sys.stdout, stop_timeout_s=args.stop_timeout)
    exit_now(supervisor.run())
