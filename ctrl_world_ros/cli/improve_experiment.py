"""``ctrl-world improve experiment``: does fine-tuning on imagined successes help (sim).

Evaluates a BC policy in the simulator (before), finds successful rollouts of the
downstream tasks in imagination, fine-tunes the policy on them (and, as a control, on
every imagined rollout), and evaluates the fine-tuned policies in the simulator on fresh
seeds (``improvement/experiment.py``). Resumable in its ``--out`` folder; writes
``report.json``, ``report.md`` and ``improvement.png`` there.
"""

import argparse
from dataclasses import replace
import json
from pathlib import Path
import sys

from ctrl_world_ros.cli.arguments import add_quiet, add_rollout_arguments, rollout_settings
from ctrl_world_ros.improvement.experiment import (
    DEFAULT_FINETUNE, ExperimentConfig, run_experiment)


def add_command(commands: argparse._SubParsersAction) -> None:
    """Add ``experiment`` to the ``improve`` subcommands."""
    parser = commands.add_parser(
        'experiment', help='before / fine-tune on imagined successes / after, in the simulator',
        description='Evaluate a bc policy in the simulator, find successful rollouts of the '
                    'downstream tasks in imagination, fine-tune the policy on them (and on '
                    'every rollout: the unfiltered control), then evaluate the fine-tuned '
                    'policies in the simulator on fresh seeds. Resumable.')
    parser.add_argument('--base-policy', required=True, metavar='FOLDER',
                        help='the bc policy folder to improve (written by `train bc`)')
    parser.add_argument('--tasks', nargs='+', required=True,
                        help='downstream tasks: imagined, fine-tuned on, evaluated')
    parser.add_argument('--base-tasks', nargs='*', default=[],
                        help='tasks only evaluated before and after (forgetting check)')
    parser.add_argument('--eval-seeds', type=int, default=20,
                        help='simulator episodes per task of each evaluation')
    parser.add_argument('--before-seed', type=int, default=1_000_000,
                        help='first simulator seed of the before-evaluation')
    parser.add_argument('--imagine-seed', type=int, default=2_000_000,
                        help='first simulator seed of the imagined scenes')
    parser.add_argument('--after-seed', type=int, default=3_000_000,
                        help='first simulator seed of the after-evaluation (fresh scenes)')
    parser.add_argument('--imagine-seeds', type=int, default=10,
                        help='imagined scenes per downstream task')
    add_rollout_arguments(parser)
    parser.add_argument('--finetune-steps', type=int, default=DEFAULT_FINETUNE.steps,
                        help='optimiser steps of each fine-tune')
    parser.add_argument('--finetune-lr', type=float, default=DEFAULT_FINETUNE.learning_rate,
                        help='peak learning rate of each fine-tune')
    parser.add_argument('--finetune-batch-size', type=int,
                        default=DEFAULT_FINETUNE.batch_size, help='fine-tuning batch size')
    parser.add_argument('--finetune-seed', type=int, default=DEFAULT_FINETUNE.seed,
                        help='seed of the fine-tuning batches and augmentation')
    parser.add_argument('--replay', action='append', default=[], metavar='PATH',
                        help='MCAP demonstrations (file or folder; repeatable) mixed into '
                             "both fine-tunes, e.g. the base policy's training data")
    parser.add_argument('--record-evaluations', action='store_true',
                        help='write the simulator episodes of the evaluations to MCAP')
    parser.add_argument('--out', required=True, metavar='DIR', help='experiment folder')
    add_quiet(parser, 'no progress bars')
    parser.set_defaults(handler=run_experiment_command)


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    """Return the :class:`ExperimentConfig` of parsed ``experiment`` arguments."""
    finetune = replace(DEFAULT_FINETUNE, steps=args.finetune_steps,
                       learning_rate=args.finetune_lr, batch_size=args.finetune_batch_size,
                       seed=args.finetune_seed)
    return ExperimentConfig(
        base_policy=args.base_policy, tasks=tuple(args.tasks),
        base_tasks=tuple(args.base_tasks), eval_seeds=args.eval_seeds,
        before_first_seed=args.before_seed, imagine_first_seed=args.imagine_seed,
        after_first_seed=args.after_seed, imagine_seeds=args.imagine_seeds,
        finetune=finetune, replay=tuple(args.replay), **rollout_settings(args),
        record_evaluations=args.record_evaluations)


def run_experiment_command(args: argparse.Namespace) -> int:
    """Run (or resume) the experiment, print its per-task rates and where the report is."""
    from ctrl_world_ros.evaluation.image_judge import judge_function
    config = config_from_args(args)
    out = Path(args.out)
    report = run_experiment(config, out, judge_function(), progress=not args.quiet)
    summary = {task: {key: entry[key] for key in ('before', 'after', 'after_unfiltered', 'n')}
               for task, entry in report['tasks'].items()}
    print(json.dumps({'tasks': summary, 'kept': report['kept'],
                      'after_reason': report['after_reason']}, indent=2))
    print(f'report: {out / "report.md"}', file=sys.stderr)
    return 0
