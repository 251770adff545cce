"""``ctrl-world evaluate policies`` and ``ctrl-world evaluate label``.

``policies`` runs every (policy, task, seed) trial in the simulator and in the world model
(``evaluation/policy_eval.py``), resumable in its ``--out`` folder, then writes
``report.json``, ``report.md`` and ``scatter.png`` (``evaluation/policy_report.py``).
``label`` shows imagined episodes to a person (an mp4 and a contact sheet, optionally
opened with ``--viewer``) and writes the success / failure label into each episode file's
metadata; the next ``policies`` report uses those labels instead of the image judge's.
"""

import argparse
from contextlib import closing
import json
from pathlib import Path
import shlex
import subprocess
import sys
from typing import Callable, List

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.export import export_contact_sheet, export_episode_video
from ctrl_world_ros.bag.rewrite import set_episode_outcome
from ctrl_world_ros.cli.arguments import (
    add_image_size, add_no_human_labels, add_quiet, add_world_model, scene_settings)
from ctrl_world_ros.evaluation.policy_eval import (
    DEFAULT_TASKS, PolicyEvalConfig, PolicyEvaluation, read_results)
from ctrl_world_ros.evaluation.policy_report import HUMAN_PREFIX, json_safe, write_report


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Add ``policies`` and ``label`` to the ``evaluate`` subcommands."""
    policies = commands.add_parser(
        'policies', help='rank policies in imagination vs the simulator',
        description='Run each policy on each task and seed in the simulator and in the '
                    'world model from the same first frame; judge, record, and report '
                    'rates, Pearson / Spearman / MMRV and a scatter plot. Resumable.')
    policies.add_argument('--policy', action='append', required=True, metavar='SPEC',
                          dest='policies',
                          help='policy spec (repeatable): hold, joints:..., scripted:NAME, '
                               'openpi:HOST:PORT')
    policies.add_argument('--tasks', nargs='+', default=list(DEFAULT_TASKS),
                          help='simulator tasks')
    policies.add_argument('--seeds', type=int, default=20, help='trials per policy and task')
    policies.add_argument('--first-seed', type=int, default=0,
                          help='simulator seed of the first trial')
    policies.add_argument('--max-steps', type=int, default=225,
                          help='step budget per episode (15 = 1 s)')
    policies.add_argument('--out', required=True, metavar='DIR', help='run folder')
    add_world_model(policies)
    add_image_size(policies)
    policies.add_argument('--no-imagine', action='store_true',
                          help='simulator episodes only (real rates, judge agreement)')
    policies.add_argument('--no-record', action='store_true', help='write no MCAP episodes')
    policies.add_argument('--report-only', action='store_true',
                          help='run nothing; rebuild the report from results.jsonl')
    add_no_human_labels(policies)
    add_quiet(policies)
    policies.set_defaults(handler=run_policies)

    label = commands.add_parser(
        'label', help='label imagined episodes by hand (success / failure)',
        description='For each episode (files, or the imagined episodes of a run folder): '
                    'write its mp4 and contact sheet, open them with --viewer if given, ask '
                    'for the outcome, and store it in the episode metadata of the file.')
    label.add_argument('paths', nargs='+', metavar='PATH',
                       help='episode files or evaluate-policies run folders')
    label.add_argument('--label', choices=('success', 'failure'), default=None,
                       help='set this label without asking (scripts)')
    label.add_argument('--labeller', default='anonymous', help='who labels (stored)')
    label.add_argument('--viewer', default=None, metavar='CMD',
                       help='command to open the mp4 with, e.g. "xdg-open" or "mpv"')
    label.add_argument('--preview-dir', default=None, metavar='DIR',
                       help='where the mp4 / contact sheets go (default: beside each file)')
    label.add_argument('--relabel', action='store_true',
                       help='also ask about episodes that already carry a human label')
    label.set_defaults(handler=run_label)


def run_policies(args: argparse.Namespace) -> int:
    """Run the trials of a policy evaluation, then write and print its summary."""
    out = Path(args.out)
    if not args.report_only:
        from ctrl_world_ros.evaluation.image_judge import judge_function
        config = PolicyEvalConfig(
            policies=tuple(args.policies), tasks=tuple(args.tasks), seeds=args.seeds,
            first_seed=args.first_seed, max_steps=args.max_steps, imagine=not args.no_imagine,
            record=not args.no_record, **scene_settings(args))
        with closing(PolicyEvaluation(config, out, judge_function())) as evaluation:
            ran, failed = evaluation.run(progress=not args.quiet)
        print(f'{ran} trials run, {failed} failed (see {out / "errors.jsonl"})'
              if failed else f'{ran} trials run', file=sys.stderr)
    records = read_results(out)
    if not records:
        raise ValueError(f'{out} holds no trial results')
    report = write_report(out, records, use_human_labels=not args.no_human_labels)
    summary = {key: report.get(key) for key in ('pearson', 'spearman', 'mmrv', 'trials')}
    summary['rates'] = {policy: {task: {k: entry.get(k) for k in ('real', 'imagined', 'n')}
                                 for task, entry in tasks.items()}
                        for policy, tasks in report['rates'].items()}
    print(json.dumps(json_safe(summary), indent=2))
    print(f'report: {out / "report.md"}', file=sys.stderr)
    return 0


def _episode_files(paths: List[str]) -> List[Path]:
    files: List[Path] = []
    for item in paths:
        path = Path(item)
        if path.is_dir():
            found = sorted(path.rglob('*.imagined.mcap'))
            if not found:
                raise ValueError(f'{path} holds no *.imagined.mcap episodes')
            files.extend(found)
        elif path.is_file():
            files.append(path)
        else:
            raise FileNotFoundError(f'no episode file or folder at {path}')
    return files


def _human_labelled(path: Path) -> bool:
    with EpisodeReader(path) as reader:
        metadata = reader.metadata
    return metadata is not None and metadata.labeller.startswith(HUMAN_PREFIX)


def run_label(args: argparse.Namespace, ask: Callable[[str], str] = input) -> int:
    """Label episodes; return 0 (also when the person quits early)."""
    files = _episode_files(args.paths)
    todo = [path for path in files if args.relabel or not _human_labelled(path)]
    print(f'{len(todo)} of {len(files)} episodes to label', file=sys.stderr)
    labeller = f'{HUMAN_PREFIX}:{args.labeller}'
    for number, path in enumerate(todo, start=1):
        outcome = args.label
        if outcome is None:
            folder = Path(args.preview_dir) if args.preview_dir else path.parent
            folder.mkdir(parents=True, exist_ok=True)
            stem = path.name[:-len('.mcap')]
            video = export_episode_video(path, folder / f'{stem}.mp4')
            sheet = export_contact_sheet(path, folder / f'{stem}.png')
            with EpisodeReader(path) as reader:
                instruction = reader.metadata.instruction if reader.metadata else ''
            print(f'[{number}/{len(todo)}] {path}\n  instruction: {instruction!r}\n'
                  f'  video: {video.path}\n  contact sheet: {sheet.path}', file=sys.stderr)
            if args.viewer:
                subprocess.run([*shlex.split(args.viewer), str(video.path)], check=False)
            outcome = _ask_outcome(ask)
            if outcome == 'quit':
                break
            if outcome == 'skip':
                continue
        set_episode_outcome(path, outcome, labeller=labeller)
        print(f'{path}: {outcome} ({labeller})', file=sys.stderr)
    return 0


def _ask_outcome(ask: Callable[[str], str]) -> str:
    answers = {'s': 'success', 'f': 'failure', 'k': 'skip', 'q': 'quit'}
    while True:
        try:
            answer = ask('  outcome? [s]uccess / [f]ailure / s[k]ip / [q]uit: ').strip().lower()
        except EOFError:
            return 'quit'
        if answer[:1] in answers:
            return answers[answer[:1]]
