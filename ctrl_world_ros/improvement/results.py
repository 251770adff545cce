"""A run of the improvement loop afterwards: its rollouts read, exported, summarised.

:func:`read_rollouts` returns the records of a run's folder (``rollouts.jsonl``), a human
label in an episode file overriding the judge's; :func:`export_rollouts` writes the kept
rollouts (or, for a control, all of them) as a LeRobot v2.1 dataset with openpi's DROID
keys, the policy's part of each episode only (the arm's prelude cut), the task text being
what the policy was told; :func:`write_summary` writes the run's report (how many were
tried and kept, why the rest were rejected, per task and per perturbation). The loop
itself is :mod:`ctrl_world_ros.improvement.loop`. No rclpy.
"""

import json
from pathlib import Path
import shutil
import sys
from typing import Dict, List, Mapping, Optional, Sequence, Union

from tqdm import tqdm

from ctrl_world_ros.data.lerobot_writer import LeRobotWriter
from ctrl_world_ros.evaluation.policy_report import human_label
from ctrl_world_ros.evaluation.ranking import wilson_interval
from ctrl_world_ros.evaluation.records import read_records
from ctrl_world_ros.improvement.loop import ERRORS_FILE, ROLLOUTS_FILE
from ctrl_world_ros.policies.bc import BCConfig
from ctrl_world_ros.robot.camera import VIEWS
from ctrl_world_ros.training.demonstrations import read_demonstration

PathLike = Union[str, Path]
LEROBOT_VIEW_KEYS = {'exterior_1': 'exterior_image_1_left',
                     'exterior_2': 'exterior_image_2_left', 'wrist': 'wrist_image_left'}
"""LeRobotWriter frame key of each view."""


def rejection_reason(record: Mapping) -> Optional[str]:
    """Return why a rollout record was not kept (None for a kept one), as a category.

    Categories: 'the target is not seen at the end', 'the goal is not seen', 'the target is
    not at the goal', 'labelled a failure by a person', 'not judged (awaiting a human
    label)', 'error: <exception type>'.
    """
    if 'error' in record:
        return f'error: {record["error"].split(":", 1)[0]}'
    if record.get('success'):
        return None
    if record.get('labeller') == 'human':
        return 'labelled a failure by a person'
    if record.get('judged') is False:
        return 'not judged (awaiting a human label)'
    first = str(record.get('reason', '')).split(';', 1)[0]
    if first.endswith('block is not seen'):
        return 'the target is not seen at the end'
    if first.endswith('is not seen'):
        return 'the goal is not seen'
    return 'the target is not at the goal'


def read_rollouts(out: PathLike, use_human_labels: bool = True) -> List[dict]:
    """Return the rollout records of a run, a human label (if any) overriding the judge's.

    A record whose episode file carries a human label gets ``success`` set to it and
    ``labeller`` 'human'; the others get ``labeller`` 'image_judge'.
    """
    out = Path(out)
    records = []
    for record in read_records(out / ROLLOUTS_FILE):
        record = dict(record, labeller='image_judge')
        path = out / record['file']
        if use_human_labels and path.is_file():
            label = human_label(path)
            if label is not None:
                record.update(success=label, labeller='human')
        records.append(record)
    return records


def rollout_episode(out: PathLike, record: Mapping) -> Dict[str, object]:
    """Return a rollout's policy part as an in-memory episode (as demonstrations are read).

    Keys: ``images`` (view -> [N, H, W, 3] uint8), ``joints`` [N, 7] rad, ``gripper`` [N]
    (0 open .. 1 closed), ``actions`` [N, 8] (DROID-normalised joint velocities + gripper),
    ``instruction`` (what the policy was told) and ``source`` (the episode file). Step i
    is the observation the policy chose action i from; the prelude's steps are cut.
    """
    path = Path(out) / record['file']
    episode = read_demonstration(path, BCConfig(views=VIEWS))
    begin = int(record.get('policy_start_step', 0))
    if begin >= len(episode['actions']):
        raise ValueError(f'{path}: no policy step after the prelude (step {begin})')
    cut = slice(begin, None)
    return {'images': {view: frames[cut] for view, frames in episode['images'].items()},
            'joints': episode['joints'][cut], 'gripper': episode['gripper'][cut],
            'actions': episode['actions'][cut],
            'instruction': record['perturbation']['instruction'], 'source': str(path)}


def export_rollouts(out: PathLike, dataset: PathLike, kept_only: bool = True,
                    use_human_labels: bool = True, progress: bool = True) -> int:
    """Write a run's rollouts as a LeRobot v2.1 dataset (openpi DROID keys); return the count.

    ``kept_only``: the successes only (False: every judged rollout, the unfiltered
    control). The dataset is rebuilt from the records each time (written next to
    ``dataset`` and moved into place), so an export after a resumed run is complete.

    Raises:
        ValueError: there is nothing to export.

    """
    out, dataset = Path(out), Path(dataset)
    records = [record for record in read_rollouts(out, use_human_labels)
               if record['success'] or not kept_only]
    if not records:
        raise ValueError(f'{out}: no {"kept " if kept_only else ""}rollout to export')
    staging = dataset.with_name(dataset.name + '.partial')
    if staging.exists():
        shutil.rmtree(staging)
    writer = None
    try:
        for record in tqdm(records, desc='improve: export', unit='episode', file=sys.stderr,
                           disable=not progress):
            episode = rollout_episode(out, record)
            images = episode['images']
            if writer is None:
                size = images[VIEWS[0]].shape[1:3]
                writer = LeRobotWriter(staging, fps=15, key_convention='openpi_droid',
                                       image_size=size)
            frames = {LEROBOT_VIEW_KEYS[view]: images[view] for view in VIEWS}
            frames.update(joint_position=episode['joints'],
                          gripper_position=episode['gripper'], actions=episode['actions'])
            writer.add_episode(frames, episode['instruction'])
    finally:
        if writer is not None:
            writer.close()
    if dataset.exists():
        shutil.rmtree(dataset)
    staging.replace(dataset)
    return len(records)


def _rate(kept: int, tried: int) -> dict:
    low, high = wilson_interval(kept, tried)
    return {'tried': tried, 'kept': kept, 'rate': kept / tried if tried else None,
            'ci95': [low, high]}


def perturbation_kind(record: Mapping) -> str:
    """Return 'plain', 'paraphrase', 'arm' or 'paraphrase+arm' for a rollout record."""
    perturbation = record.get('perturbation') or {}
    parts = [name for name, on in (('paraphrase', perturbation.get('paraphrased')),
                                   ('arm', perturbation.get('arm_target') is not None)) if on]
    return '+'.join(parts) or 'plain'


def summarize_rollouts(records: Sequence[Mapping], errors: Sequence[Mapping] = ()) -> dict:
    """Return the loop's report: tried, kept, why the rest were rejected, per task and kind.

    ``errors`` are the failed rollouts (``errors.jsonl``) not retried since (a failed
    rollout that later succeeded is not counted twice).
    """
    done = {record['key'] for record in records}
    errors = [error for error in {e['key']: e for e in errors}.values()
              if error['key'] not in done]
    everything = list(records) + list(errors)
    kept = [record for record in records if record['success']]
    reasons: Dict[str, int] = {}
    for record in everything:
        reason = rejection_reason(record)
        if reason is not None:
            reasons[reason] = reasons.get(reason, 0) + 1
    by_task: Dict[str, dict] = {}
    by_kind: Dict[str, dict] = {}
    for groups, name_of in ((by_task, lambda r: r['task']), (by_kind, perturbation_kind)):
        names = sorted({name_of(record) for record in everything})
        for name in names:
            members = [r for r in everything if name_of(r) == name]
            groups[name] = _rate(sum(bool(r.get('success')) for r in members), len(members))
    return {'tried': len(everything), 'judged': len(records), 'errors': len(errors),
            'kept': len(kept), 'human_labels': sum(r.get('labeller') == 'human'
                                                   for r in records),
            'rejected': dict(sorted(reasons.items(), key=lambda item: -item[1])),
            'by_task': by_task, 'by_perturbation': by_kind}


def markdown_summary(report: Mapping) -> str:
    """Return the loop's report as markdown."""
    lines = ['# Improvement loop: imagined rollouts', '',
             f'{report["tried"]} rollouts tried, {report["judged"]} judged '
             f'({report["human_labels"]} by a person), {report["errors"]} failed with an '
             f'error; **{report["kept"]} kept**.', '', '## Why the rest were rejected', '']
    if report['rejected']:
        lines += ['| reason | rollouts |', '|---|---|']
        lines += [f'| {reason} | {count} |' for reason, count in report['rejected'].items()]
    else:
        lines.append('None rejected.')
    for title, key in (('Kept per task', 'by_task'), ('Kept per perturbation', 'by_perturbation')):
        lines += ['', f'## {title}', '', '| | tried | kept | rate (95 % CI) |',
                  '|---|---|---|---|']
        for name, row in report[key].items():
            rate = '-' if row['rate'] is None else (
                f'{row["rate"]:.2f} ({row["ci95"][0]:.2f}-{row["ci95"][1]:.2f})')
            lines.append(f'| {name} | {row["tried"]} | {row["kept"]} | {rate} |')
    return '\n'.join(lines) + '\n'


def write_summary(out: PathLike, use_human_labels: bool = True) -> dict:
    """Write ``report.json`` and ``report.md`` of a run's rollouts; return the report."""
    out = Path(out)
    report = summarize_rollouts(read_rollouts(out, use_human_labels),
                                read_records(out / ERRORS_FILE))
    (out / 'report.json').write_text(json.dumps(report, indent=2, sort_keys=True) + '\n',
                                     encoding='utf-8')
    (out / 'report.md').write_text(markdown_summary(report), encoding='utf-8')
    return report
