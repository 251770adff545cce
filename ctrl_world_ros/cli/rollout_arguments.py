"""Command-line options shared by ``improve run`` and ``improve experiment``.

The imagined rollouts' perturbations (paraphrases, random initial arm states), their step
budget, the simulator's image size and the world model.
"""

import argparse

from ctrl_world_ros.cli.arguments import add_image_size, add_world_model, scene_settings
from ctrl_world_ros.improvement.loop import IMAGINATIONS
from ctrl_world_ros.improvement.perturbations import ParaphraseConfig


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
