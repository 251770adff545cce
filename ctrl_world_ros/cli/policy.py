"""``ctrl-world policy``: serve the package's policies to openpi / RoboArena DROID clients.

``ctrl-world policy serve --policy SPEC [--host H] [--port P]`` serves a policy spec
(``policies/registry.py``: hold, joints:..., scripted:NAME) over openpi's websocket
protocol (``msg_docs/openpi_bridge.md``) until SIGINT / SIGTERM, so an unmodified openpi
DROID client (a real robot, or ``policy_client_node`` with ``policy:=openpi:H:P``) can
drive the robot with it.
"""

import argparse

from ctrl_world_ros.cli.arguments import add_command_group
from ctrl_world_ros.policies.openpi_protocol import DEFAULT_PORT
from ctrl_world_ros.policies.policy_server import serve
from ctrl_world_ros.policies.registry import make_policy


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``policy`` command group to the ``ctrl-world`` subparsers."""
    parser, commands = add_command_group(
        subparsers, 'policy', 'serve policies over the openpi websocket protocol', __doc__)
    command = commands.add_parser('serve', help='serve a policy spec to openpi clients')
    command.add_argument('--policy', required=True, metavar='SPEC',
                         help='policy spec: hold, joints:Q1,...,Q7[@STEPS], scripted:NAME')
    command.add_argument('--seed', type=int, default=0, help='seed of the policy')
    command.add_argument('--host', default='127.0.0.1',
                         help='interface to listen on (default: loopback only)')
    command.add_argument('--port', type=int, default=DEFAULT_PORT,
                         help=f'port (default {DEFAULT_PORT}, 0 = any free port)')
    command.set_defaults(handler=run_serve)
    return parser


def run_serve(args: argparse.Namespace) -> int:
    """Serve until a signal stops the server."""
    if args.policy.startswith('openpi:'):
        raise ValueError('serving an openpi client policy would only relay another server; '
                         'give a local policy spec')
    serve(make_policy(args.policy, args.seed), host=args.host, port=args.port)
    return 0
