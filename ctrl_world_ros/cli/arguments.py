"""Command-line options that several ``ctrl-world`` commands share, with one help text.

A command (:func:`add_command`: ``train``) or a command group (``adapter``, ``improve``,
``evaluate``, ``sim``, ``bag``), the progress switch (``--quiet``), the human labels switch
(``--no-human-labels``), the simulator's image size (``--height`` / ``--width``) and the
world model of the imagined episodes (``--model``, ``--sampler``, ``--device``,
``--adapter``; both parsed back by :func:`scene_settings`), and the imagined rollouts'
options of ``improve run`` and ``improve experiment`` (:func:`add_rollout_arguments`:
perturbations, step budget, image size, world model; parsed back by
:func:`rollout_settings`).
"""

import argparse
from typing import Any, Dict, Tuple

from ctrl_world_ros.improvement.loop import IMAGINATIONS
from ctrl_world_ros.improvement.perturbations import ParaphraseConfig
from ctrl_world_ros.model.sampler import SAMPLER_PRESETS
from ctrl_world_ros.rollout.settings import SIMULATOR_ADAPTER


def add_command(subparsers: argparse._SubParsersAction, name: str, summary: str,
                description: str) -> argparse.ArgumentParser:
    """Add a ``ctrl-world`` command whose description (its module docstring) keeps its lines."""
    return subparsers.add_parser(name, help=summary, description=description,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)


def add_command_group(subparsers: argparse._SubParsersAction, name: str, summary: str,
                      description: str
                      ) -> Tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """Add a command group (its module docstring as description); return it and its commands."""
    parser = add_command(subparsers, name, summary, description)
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


def add_rollout_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the rollout, perturbation, image-size and world-model options to ``parser``."""
    parser.add_argument('--rollouts', type=int, default=8,
                        help='imagined rollouts per scene (rollout 0 unperturbed)')
    parser.add_argument('--max-steps', type=int, default=225,
                        help="the policy's step budget per episode (15 = 1 s)")
    parser.add_argument('--paraphrase-fraction', type=float, default=0.5,
                        help='chance that a perturbed rollout tells a paraphrase')
    parser.add_argument('--arm-fraction', type=float, default=0.5,
                        help='chance that a perturbed rollout starts from a random arm state')
    parser.add_argument('--arm-offset', type=float, default=0.25, metavar='RAD',
                        help='largest per-joint offset of a random arm state, rad')
    parser.add_argument('--prelude-steps', type=int, default=30,
                        help='steps of the joint motion to a random arm state')
    parser.add_argument('--paraphrases', default=None, metavar='JSON',
                        help='your paraphrase list: {"instruction": ["paraphrase", ...]}')
    parser.add_argument('--paraphrase-command', default=None, metavar='CMD',
                        help='your paraphrase program (e.g. an LLM you run): instruction on '
                             'stdin, one paraphrase per line on stdout')
    parser.add_argument('--no-template-paraphrases', action='store_true',
                        help='do not use the built-in template paraphrases')
    add_image_size(parser)
    add_world_model(parser)
    parser.add_argument('--imagine-in', default='world_model', choices=IMAGINATIONS,
                        help="where the rollouts run: the world model, or 'simulator' (an "
                             'upper-bound control: a perfect world model)')


def paraphrase_config(args: argparse.Namespace) -> ParaphraseConfig:
    """Return the paraphrase sources of parsed arguments."""
    return ParaphraseConfig(templates=not args.no_template_paraphrases, file=args.paraphrases,
                            command=args.paraphrase_command)


def rollout_settings(args: argparse.Namespace) -> dict:
    """Return the RolloutSettings fields (ImproveConfig, ExperimentConfig) of parsed arguments."""
    return {'rollouts': args.rollouts, 'max_steps': args.max_steps,
            'paraphrase_fraction': args.paraphrase_fraction,
            'arm_fraction': args.arm_fraction, 'arm_offset_rad': args.arm_offset,
            'prelude_steps': args.prelude_steps, 'paraphrases': paraphrase_config(args),
            'imagination': args.imagine_in, **scene_settings(args)}
