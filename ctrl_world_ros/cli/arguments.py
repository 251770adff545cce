"""Command-line options that several ``ctrl-world`` commands share, with one help text.

A command group (``improve``, ``evaluate``, ``sim``, ``bag``), the progress switch
(``--quiet``), the human labels switch (``--no-human-labels``), the simulator's image size
(``--height`` / ``--width``) and the world model of the imagined episodes (``--model``,
``--sampler``, ``--device``, ``--adapter``; both parsed back by :func:`scene_settings`).
"""

import argparse
from typing import Any, Dict, Tuple

from ctrl_world_ros.model.sampler import SAMPLER_PRESETS
from ctrl_world_ros.rollout.settings import SIMULATOR_ADAPTER


def add_command_group(subparsers: argparse._SubParsersAction, name: str, summary: str,
                      description: str
                      ) -> Tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """Add a command group (its module docstring as description); return it and its commands."""
    parser = subparsers.add_parser(name, help=summary, description=description,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    return parser, parser.add_subparsers(dest='command', required=True, metavar='COMMAND')


def add_quiet(parser: argparse.ArgumentParser, help_text: str = 'no progress bar') -> None:
    """Add ``--quiet``."""
    parser.add_argument('--quiet', action='store_true', help=help_text)


def add_no_human_labels(parser: argparse.ArgumentParser) -> None:
    """Add ``--no-human-labels``."""
    parser.add_argument('--no-human-labels', action='store_true',
                        help='ignore human labels in the episode files')


def add_image_size(parser: argparse.ArgumentParser) -> None:
    """Add ``--height`` and ``--width``, the simulator's image size."""
    parser.add_argument('--height', type=int, default=192, help='simulator image height')
    parser.add_argument('--width', type=int, default=320, help='simulator image width')


def add_world_model(parser: argparse.ArgumentParser) -> None:
    """Add ``--model``, ``--sampler``, ``--device`` and ``--adapter``: what imagines."""
    parser.add_argument('--model', default='default', help='world model')
    parser.add_argument('--sampler', default='fast', choices=sorted(SAMPLER_PRESETS),
                        help='sampler preset of the world model')
    parser.add_argument('--device', default='cpu', help='torch device of the world model')
    parser.add_argument('--adapter', default=SIMULATOR_ADAPTER,
                        help='joint-velocity adapter of the imagined robot (default: '
                        f'{SIMULATOR_ADAPTER}: the simulator arm model; e.g. impedance, '
                        'the fit to DROID)')


def scene_settings(args: argparse.Namespace) -> Dict[str, Any]:
    """Return the ``ImaginedSceneSettings`` fields of the image-size and world-model options."""
    return {'image_height': args.height, 'image_width': args.width, 'model': args.model,
            'sampler_preset': args.sampler, 'device': args.device, 'adapter': args.adapter}
