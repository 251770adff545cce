"""``ctrl-world sim``: the reference simulator's tools.

``ctrl-world sim generate --episodes N --out DIR [--workers W]`` writes (or resumes) the
synthetic DROID dataset: scripted successes, failures and exploration as MCAP episodes
(see ``ctrl_world_ros.sim.dataset``); it prints a JSON summary when done.
"""

import argparse
from dataclasses import replace
import json

from ctrl_world_ros.cli.arguments import add_command_group, add_quiet
from ctrl_world_ros.sim.behaviours import BEHAVIOURS, DEFAULT_MIX
from ctrl_world_ros.sim.dataset import DatasetConfig, generate_dataset, summarize
from ctrl_world_ros.sim.tasks import BASE_TASK_NAMES, TASK_NAMES


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``sim`` command group to the ``ctrl-world`` subparsers."""
    parser, commands = add_command_group(
        subparsers, 'sim', 'reference simulator tools (synthetic dataset)', __doc__)
    generate = commands.add_parser(
        'generate', help='generate or resume the synthetic DROID dataset (MCAP episodes)',
        description='Generate scripted simulator episodes as MCAP files. Episode i is a '
                    'pure function of (--seed, i); running again in the same folder '
                    'resumes, and a larger --episodes grows the dataset.')
    defaults = DatasetConfig(episodes=1)
    generate.add_argument('--episodes', type=int, required=True, help='number of episodes')
    generate.add_argument('--out', required=True, metavar='DIR', help='dataset folder')
    generate.add_argument('--workers', type=int, default=1,
                          help='simulator processes (default 1)')
    generate.add_argument('--seed', type=int, default=defaults.seed, help='dataset seed')
    generate.add_argument('--tasks', nargs='+', default=list(BASE_TASK_NAMES), metavar='TASK',
                          help='tasks to draw from (default: the base tasks '
                               f'{", ".join(BASE_TASK_NAMES)}; all: {", ".join(TASK_NAMES)})')
    generate.add_argument('--mix', nargs=len(BEHAVIOURS), type=float,
                          default=list(DEFAULT_MIX), metavar='W',
                          help='weights of the behaviours ' + ', '.join(BEHAVIOURS)
                               + f' (default {" ".join(map(str, DEFAULT_MIX))})')
    generate.add_argument('--max-steps', type=int, default=defaults.max_steps,
                          help='control steps per episode at most (15 per second)')
    generate.add_argument('--hold-steps', type=int, default=defaults.hold_steps,
                          help='steps recorded after a scripted behaviour finished (set it '
                               'to --max-steps for fixed-length episodes)')
    generate.add_argument('--height', type=int, default=defaults.image_height,
                          help='view height, pixels')
    generate.add_argument('--width', type=int, default=defaults.image_width,
                          help='view width, pixels')
    generate.add_argument('--validation-fraction', type=float,
                          default=defaults.validation_fraction,
                          help='fraction of episodes in the val split')
    generate.add_argument('--robot-model', choices=('fr3', 'panda'),
                          default=defaults.robot_model)
    generate.add_argument('--action-noise', type=float,
                          default=defaults.behaviour.action_noise,
                          help='std of the noise on the scripted velocity actions (wider '
                               'state coverage for behaviour cloning)')
    add_quiet(generate)
    generate.set_defaults(handler=run_generate)
    return parser


def run_generate(args: argparse.Namespace) -> int:
    """Generate the dataset; print the JSON summary."""
    config = DatasetConfig(
        episodes=args.episodes, seed=args.seed, tasks=tuple(args.tasks), mix=tuple(args.mix),
        max_steps=args.max_steps, hold_steps=args.hold_steps,
        image_height=args.height, image_width=args.width,
        validation_fraction=args.validation_fraction, robot_model=args.robot_model,
        behaviour=replace(DatasetConfig(episodes=1).behaviour, action_noise=args.action_noise))
    summaries = generate_dataset(config, args.out, workers=args.workers,
                                 progress=not args.quiet)
    print(json.dumps(summarize(summaries), indent=2, sort_keys=True))
    return 0
