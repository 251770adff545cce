import json
import shutil

import numpy as np
import pytest

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.rewrite import set_episode_outcome
from ctrl_world_ros.bag.topics import JOINT_STATES
from ctrl_world_ros.data.lerobot import read_lerobot
from ctrl_world_ros.evaluation.policy_eval import Judgement
from ctrl_world_ros.evaluation.records import read_records
from ctrl_world_ros.improvement.loop import (
    ERRORS_FILE, ImproveConfig, ImprovementLoop, plan_rollouts, ROLLOUTS_FILE)
from ctrl_world_ros.improvement.perturbations import ParaphraseConfig
from ctrl_world_ros.improvement.results import (
    export_rollouts, read_rollouts, rejection_reason, rollout_episode, summarize_rollouts,
    write_summary)

TARGET = [0.2, -0.5, 0.1, -2.3, 0.1, 2.0, 0.6]
JOINTS = 'joints:' + ','.join(str(value) for value in TARGET) + '@15'
PRELUDE = 15


class TakeTurnsJudge:
    """Judges rollouts success, failure, success, ... in call order; remembers what it read."""

    def __init__(self, fail_on=()):
        self.calls = []
        self.firsts = []
        self.fail_on = set(fail_on)

    def __call__(self, first, final, calibration, instruction):
        number = len(self.calls)
        self.calls.append(instruction)
        self.firsts.append(first)
        if number in self.fail_on:
            raise RuntimeError('the judge broke on purpose')
        success = number % 2 == 0
        return Judgement(success=success, instruction_followed=success,
                         reason='kept' if success else
                         'red block 12.0 cm from the bowl centre (limit 5); moved')


def _config(**changes):
    settings = {'policy': JOINTS, 'tasks': ('pick_place',), 'seeds': 1, 'rollouts': 4,
                'max_steps': 15, 'prelude_steps': PRELUDE, 'paraphrase_fraction': 1.0,
                'arm_fraction': 1.0, 'arm_offset_rad': 0.3, 'image_height': 48,
                'image_width': 80, 'model': 'random:tiny'}
    return ImproveConfig(**{**settings, **changes})


def test_the_rollouts_imagine_with_the_chosen_adapter():
    assert _config().evaluation_config().imagination().adapter == 'reference'
    assert _config(adapter='tracking').evaluation_config().imagination().adapter == 'tracking'


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp('improve')
    judge = TakeTurnsJudge()
    loop = ImprovementLoop(_config(), out, judge, log=lambda text: None)
    try:
        plans = loop.perturbations('pick_place', 0)
        assert loop.run(progress=False) == (4, 0)
    finally:
        loop.close()
    return out, judge, plans


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match='unknown task'):
        _config(tasks=('juggle',))
    with pytest.raises(ValueError, match='unknown policy'):
        _config(policy='teleop')
    with pytest.raises(ValueError, match='rollouts'):
        _config(rollouts=0)
    with pytest.raises(ValueError, match='arm_fraction'):
        _config(arm_fraction=-0.1)
    with pytest.raises(ValueError, match='arm_offset_rad'):
        _config(arm_offset_rad=2.0)
    assert [r.key for r in plan_rollouts(_config(seeds=2, rollouts=2, first_seed=5))] == [
        'pick_place|5|0', 'pick_place|5|1', 'pick_place|6|0', 'pick_place|6|1']


def test_each_rollout_is_perturbed_recorded_and_judged_on_the_tasks_wording(run):
    out, judge, plans = run
    records = read_records(out / ROLLOUTS_FILE)
    assert [r['index'] for r in records] == [0, 1, 2, 3]
    task_instruction = records[0]['instruction']
    assert judge.calls == [task_instruction] * 4  # never the paraphrase
    # ... and always against the scene's first frames, not those after an arm prelude.
    for first in judge.firsts[1:]:
        assert all(np.array_equal(first[view], judge.firsts[0][view]) for view in first)
    for record, plan in zip(records, plans):
        assert record['perturbation'] == plan.to_dict()
        assert record['success'] == (record['index'] % 2 == 0)
        assert record['steps'] == 15
        with EpisodeReader(out / record['file']) as reader:
            metadata = reader.metadata
            states = [np.array(item.message.position[:7])
                      for item in reader.messages(JOINT_STATES)]
        assert metadata.instruction == plan.instruction  # what the policy was told
        assert metadata.extra['rollout'] == str(record['index'])
        assert metadata.outcome == ('success' if record['success'] else 'failure')
        if plan.arm_target is None:
            assert record['policy_start_step'] == 0 and len(states) == 16
        else:
            assert record['policy_start_step'] == PRELUDE and len(states) == 31
            target = np.array(plan.arm_target)
            # The imagined prelude heads for the random arm state (random weights, so the
            # arm's response is the 'tracking' adapter's, not the world model's images).
            assert np.abs(states[PRELUDE] - target).max() < np.abs(states[0] - target).max()
    assert records[0]['perturbation']['arm_target'] is None
    assert all(r['perturbation']['paraphrased'] for r in records[1:])


def test_kept_rollouts_export_as_lerobot_without_the_prelude(run, tmp_path):
    out, _, _ = run
    records = read_rollouts(out)
    kept = [r for r in records if r['success']]
    assert export_rollouts(out, tmp_path / 'kept', progress=False) == len(kept) == 2
    dataset = read_lerobot(tmp_path / 'kept')
    assert len(dataset) == 2
    for number, record in enumerate(kept):
        episode = dataset.episode(number)
        source = rollout_episode(out, record)
        assert episode['task'] == record['perturbation']['instruction']
        assert len(episode['actions']) == record['steps'] == 15
        assert np.allclose(episode['joint_position'], source['joints'], atol=1e-5)
        assert np.allclose(episode['actions'], source['actions'], atol=1e-5)
        # The imagined views at the world model's resolution (16 x 24 for random:tiny).
        assert episode['exterior_image_1_left'].shape == (15, 16, 24, 3)
        video = episode['wrist_image_left'].astype(int)
        recorded = source['images']['wrist'].astype(int)
        # h264 on noise images loses much, but frame i is recorded frame i, not a neighbour.
        assert np.abs(video - recorded).mean() < np.abs(video[1:] - recorded[:-1]).mean()
    assert export_rollouts(out, tmp_path / 'all', kept_only=False, progress=False) == 4
    assert export_rollouts(out, tmp_path / 'all', kept_only=False, progress=False) == 4
    assert len(read_lerobot(tmp_path / 'all')) == 4  # rebuilt, not appended twice


def test_the_report_counts_kept_and_why_the_rest_were_rejected(run):
    out, _, _ = run
    report = write_summary(out)
    assert (report['tried'], report['judged'], report['kept'], report['errors']) == (4, 4, 2, 0)
    assert report['rejected'] == {'the target is not at the goal': 2}
    assert report['by_task']['pick_place']['rate'] == 0.5
    assert sum(row['tried'] for row in report['by_perturbation'].values()) == 4
    assert 'plain' in report['by_perturbation']
    assert json.loads((out / 'report.json').read_text()) == report
    assert '**2 kept**' in (out / 'report.md').read_text()


def test_a_human_label_overrides_the_judge_at_export(run, tmp_path):
    out, _, _ = run
    failed = [r for r in read_rollouts(out) if not r['success']][0]
    copy = tmp_path / 'run'
    shutil.copytree(out, copy)
    set_episode_outcome(copy / failed['file'], 'success', labeller='human:tester')
    relabelled = {r['key']: r for r in read_rollouts(copy)}[failed['key']]
    assert relabelled['success'] and relabelled['labeller'] == 'human'
    assert export_rollouts(copy, tmp_path / 'kept', progress=False) == 3
    assert export_rollouts(copy, tmp_path / 'kept2', use_human_labels=False,
                           progress=False) == 2


def test_a_rerun_resumes_more_rollouts_run_only_the_new_ones_and_errors_are_skipped(
        run, tmp_path):
    out, _, _ = run
    judge = TakeTurnsJudge()
    loop = ImprovementLoop(_config(), out, judge, log=lambda text: None)
    assert loop.pending() == [] and loop.run(progress=False) == (0, 0)
    with pytest.raises(ValueError, match='other settings'):
        ImprovementLoop(_config(max_steps=30), out, judge)
    fresh = tmp_path / 'fresh'
    broken = TakeTurnsJudge(fail_on={1})
    loop = ImprovementLoop(_config(rollouts=3), fresh, broken, log=lambda text: None)
    try:
        assert loop.run(progress=False) == (3, 1)
        (error,) = read_records(fresh / ERRORS_FILE)
        assert error['key'] == 'pick_place|0|1' and 'on purpose' in error['error']
        assert error['perturbation']['index'] == 1
        report = write_summary(fresh)
        assert report['errors'] == 1 and report['rejected']['error: RuntimeError'] == 1
        assert report['tried'] == 3
    finally:
        loop.close()
    loop = ImprovementLoop(_config(rollouts=3), fresh, TakeTurnsJudge(), log=lambda t: None)
    try:
        assert [r.key for r in loop.pending()] == ['pick_place|0|1']
        assert loop.run(progress=False) == (1, 0)
    finally:
        loop.close()
    assert write_summary(fresh)['errors'] == 0  # retried and judged since


def test_rejection_categories():
    assert rejection_reason({'success': True}) is None
    assert rejection_reason({'error': 'RuntimeError: boom'}) == 'error: RuntimeError'
    assert rejection_reason({'success': False, 'reason': 'the red block is not seen; x'}) == \
        'the target is not seen at the end'
    assert rejection_reason({'success': False, 'reason': 'the bowl is not seen'}) == \
        'the goal is not seen'
    assert rejection_reason({'success': False, 'labeller': 'human', 'judged': False}) == \
        'labelled a failure by a person'
    assert summarize_rollouts([])['tried'] == 0


def test_an_empty_run_exports_nothing(tmp_path):
    with pytest.raises(ValueError, match='no kept rollout'):
        export_rollouts(tmp_path, tmp_path / 'dataset')


def test_paraphrases_off_keep_the_instruction(tmp_path):
    config = _config(paraphrases=ParaphraseConfig(templates=False))
    loop = ImprovementLoop(config, tmp_path, TakeTurnsJudge())
    try:
        plans = loop.perturbations('pick_place', 0)
    finally:
        loop.close()
    assert len({p.instruction for p in plans}) == 1 and not any(p.paraphrased for p in plans)


def test_rollouts_from_a_users_episode_wait_for_human_labels(run, tmp_path):
    out, _, _ = run
    episode = out / read_records(out / ROLLOUTS_FILE)[0]['file']  # a node-format MCAP
    config = _config(tasks=(), initial=(str(episode),), instruction='tidy the table',
                     rollouts=2)
    assert [r.key for r in plan_rollouts(config)] == ['initial|0|0', 'initial|0|1']
    folder = tmp_path / 'user'
    loop = ImprovementLoop(config, folder, None, log=lambda text: None)
    try:
        assert loop.run(progress=False) == (2, 0)
    finally:
        loop.close()
    records = read_records(folder / ROLLOUTS_FILE)
    assert all(not r['judged'] and not r['success'] for r in records)
    assert records[0]['instruction'] == 'tidy the table'
    assert records[0]['scene'].endswith(episode.name)
    assert write_summary(folder)['rejected'] == {'not judged (awaiting a human label)': 2}
    set_episode_outcome(folder / records[1]['file'], 'success', labeller='human:tester')
    report = write_summary(folder)
    assert report['kept'] == 1 and report['human_labels'] == 1
    assert export_rollouts(folder, tmp_path / 'kept', progress=False) == 1
    with pytest.raises(ValueError, match='one of them'):
        _config(initial=(str(episode),))
    with pytest.raises(ValueError, match='not an .mcap episode'):
        _config(tasks=(), initial=(str(tmp_path / 'missing.mcap'),))
    broken = tmp_path / 'broken.mcap'
    broken.write_bytes(b'not an mcap file')
    with pytest.raises(ValueError, match='cannot read the initial observation'):
        ImprovementLoop(_config(tasks=(), initial=(str(broken),)), tmp_path / 'b', None)


def test_the_simulator_control_runs_the_same_rollouts_and_records_the_truth(tmp_path):
    config = _config(imagination='simulator', rollouts=2)
    judge = TakeTurnsJudge()
    loop = ImprovementLoop(config, tmp_path, judge, log=lambda text: None)
    try:
        assert loop.run(progress=False) == (2, 0)
    finally:
        loop.close()
    records = read_records(tmp_path / ROLLOUTS_FILE)
    assert [r['success'] for r in records] == [True, False]  # the judge decides, as ever
    for record in records:
        assert record['imagination'] == 'simulator' and record['model'] == 'simulator'
        assert record['truth']['success'] is False  # a joint motion moves no block
        assert record['file'].endswith('.sim.mcap')
    assert records[1]['policy_start_step'] == PRELUDE
    episode = rollout_episode(tmp_path, records[1])
    assert len(episode['actions']) == 15 and episode['images']['wrist'].shape[1:] == (48, 80, 3)
    assert export_rollouts(tmp_path, tmp_path / 'kept', progress=False) == 1
    with pytest.raises(ValueError, match='imagination must be one of'):
        _config(imagination='dream')
