"""``ctrl-world improve``: the policy-improvement loop in imagination.

``run`` imagines perturbed rollouts of a policy from the simulator scenes of the given
tasks, judges them and keeps the successes (``improvement/loop.py``), resumable in its
``--out`` folder; it writes ``report.json`` / ``report.md`` (tried, kept, why the rest were
rejected) and exports the kept rollouts as a LeRobot v2.1 dataset (``--out``/dataset, the
openpi DROID keys; ``--unfiltered`` also exports every rollout to ``--out``/unfiltered).
``--initial FILE...`` starts the rollouts from your own episodes' first frames instead
(e.g. a real robot's MCAP episodes); those rollouts (and any with ``--no-judge``) are
left for a person to label with ``ctrl-world evaluate label``. ``export`` redoes the
report and the datasets of a run (after labelling, say).
``experiment`` closes the loop: before / fine-tune on kept rollouts / after, in the
simulator.
"""

import argparse
from contextlib import closing
import json
from pathlib import Path
import sys

from ctrl_world_ros.cli import improve_experiment
from ctrl_world_ros.cli.arguments import (
    add_command_group, add_no_human_labels, add_quiet, add_rollout_arguments, rollout_settings)
from ctrl_world_ros.improvement.loop import ImproveConfig, ImprovementLoop
from ctrl_world_ros.improvement.results import export_rollouts, write_summary


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``improve`` command group to the ``ctrl-world`` subparsers."""
    parser, commands = add_command_group(
        subparsers, 'improve',
        'find successful trajectories in imagination and export them', __doc__)
    run = commands.add_parser(
        'run', help='imagine perturbed rollouts, judge them, export the kept ones',
        description='Roll the policy out in the world model from each task scene with '
                    'instruction paraphrases and random initial arm states, judge every '
                    'rollout from its images, keep the successes and export them as a '
                    'LeRobot dataset. Resumable.')
    run.add_argument('--policy', required=True, metavar='SPEC',
                     help='policy spec: bc:FOLDER, scripted:NAME, openpi:HOST:PORT, ...')
    run.add_argument('--tasks', nargs='+', default=[],
                     help='simulator tasks (their scenes start the rollouts)')
    run.add_argument('--initial', nargs='+', default=[], metavar='FILE',
                     help='instead of tasks: your episode files (MCAP, or DROID annotation '
                          'JSON) whose first frames start the rollouts; left unjudged for '
                          '`ctrl-world evaluate label`')
    run.add_argument('--instruction', default='',
                     help="the instruction of the --initial scenes (default: each file's)")
    run.add_argument('--no-judge', action='store_true',
                     help='leave every rollout for a person to label (no image judge)')
    run.add_argument('--seeds', type=int, default=10, help='scenes per task')
    run.add_argument('--first-seed', type=int, default=0, help='simulator seed of scene 0')
    add_rollout_arguments(run)
    _add_export_arguments(run, 'run folder',
                          'also export every judged rollout to DIR/unfiltered (control)')
    run.set_defaults(handler=run_loop)

    export = commands.add_parser('export', help="export a run's rollouts (again)",
                                 description='Rebuild the LeRobot dataset(s) and the report '
                                             'of a run, using human labels where given.')
    _add_export_arguments(export, 'the run folder',
                          'also export every judged rollout to DIR/unfiltered')
    export.set_defaults(handler=run_export)
    improve_experiment.add_command(commands)
    return parser


def _add_export_arguments(parser: argparse.ArgumentParser, out_help: str,
                          unfiltered_help: str) -> None:
    """Add the options of the export that ``run`` ends with and ``export`` redoes."""
    parser.add_argument('--out', required=True, metavar='DIR', help=out_help)
    parser.add_argument('--unfiltered', action='store_true', help=unfiltered_help)
    add_no_human_labels(parser)
    add_quiet(parser)


def run_loop(args: argparse.Namespace) -> int:
    """Run the loop's pending rollouts, then report and export."""
    from ctrl_world_ros.evaluation.image_judge import judge_function
    config = ImproveConfig(policy=args.policy, tasks=tuple(args.tasks),
                           initial=tuple(args.initial), instruction=args.instruction,
                           seeds=args.seeds, first_seed=args.first_seed,
                           **rollout_settings(args))
    # The image judge reads the simulator's calibrated cameras; a user's scenes have none.
    judge = None if args.no_judge or args.initial else judge_function()
    if judge is None:
        print('no judge: label the rollouts with `ctrl-world evaluate label '
              f'{Path(args.out) / "episodes"}`, then run `ctrl-world improve export`',
              file=sys.stderr)
    with closing(ImprovementLoop(config, args.out, judge)) as loop:
        ran, failed = loop.run(progress=not args.quiet)
    print(f'{ran} rollouts run, {failed} failed (see {Path(args.out) / "errors.jsonl"})'
          if failed else f'{ran} rollouts run', file=sys.stderr)
    return run_export(args)


def run_export(args: argparse.Namespace) -> int:
    """Write the report and the LeRobot dataset(s) of a run; print the summary."""
    out = Path(args.out)
    if not (out / 'rollouts.jsonl').is_file():
        raise ValueError(f'{out} holds no rollouts (rollouts.jsonl); run `improve run` first')
    human = not args.no_human_labels
    report = write_summary(out, use_human_labels=human)
    progress = not args.quiet
    if report['kept']:
        count = export_rollouts(out, out / 'dataset', kept_only=True, use_human_labels=human,
                                progress=progress)
        print(f'{count} kept rollouts -> {out / "dataset"} (LeRobot v2.1)', file=sys.stderr)
    else:
        print('no rollout was kept: no dataset written', file=sys.stderr)
    if args.unfiltered and report['judged']:
        count = export_rollouts(out, out / 'unfiltered', kept_only=False,
                                use_human_labels=human, progress=progress)
        print(f'{count} rollouts -> {out / "unfiltered"} (unfiltered control)', file=sys.stderr)
    print(json.dumps({key: report[key] for key in ('tried', 'kept', 'errors', 'rejected')},
                     indent=2))
    print(f'report: {out / "report.md"}', file=sys.stderr)
    return 0
