import json

import numpy as np
import pytest

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.rewrite import set_episode_outcome
from ctrl_world_ros.bag.topics import JOINT_STATES
from ctrl_world_ros.cli.main import main
from ctrl_world_ros.evaluation.policy_eval import (
    ERRORS_FILE, Judgement, plan_trials, PolicyEvalConfig, PolicyEvaluation, read_results,
    RESULTS_FILE)
from ctrl_world_ros.evaluation.policy_report import summarize, write_report

TARGET = [0.2, -0.5, 0.1, -2.3, 0.1, 2.0, 0.6]
JOINTS = 'joints:' + ','.join(str(value) for value in TARGET) + '@20'


def _judge(first, final, calibration, instruction):
    """Judge by images (simply): 'success' when the wrist view changed."""
    changed = float(np.abs(final['wrist'].astype(float) - first['wrist'].astype(float)).mean())
    return Judgement(success=changed > 1.0, instruction_followed=False,
                     reason=f'wrist change {changed:.1f}')


def _config(**changes):
    settings = {'policies': ('hold', JOINTS), 'tasks': ('pick_place',), 'seeds': 2,
                'max_steps': 20, 'image_height': 48, 'image_width': 80, 'model': 'random:tiny'}
    return PolicyEvalConfig(**{**settings, **changes})


@pytest.fixture(scope='module')
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp('policy_eval')
    evaluation = PolicyEvaluation(_config(), out, _judge, log=lambda text: None)
    try:
        assert evaluation.run(progress=False) == (4, 0)
    finally:
        evaluation.close()
    return out


def test_config_refuses_bad_settings():
    with pytest.raises(ValueError, match='unknown task'):
        _config(tasks=('juggle',))
    with pytest.raises(ValueError, match='unknown policy'):
        _config(policies=('teleop',))
    with pytest.raises(ValueError, match='seeds'):
        _config(seeds=0)
    with pytest.raises(ValueError, match='repeat'):
        _config(policies=('hold', 'hold'))
    assert [t.key for t in plan_trials(_config(seeds=1, first_seed=7))] == [
        'hold|pick_place|7', f'{JOINTS}|pick_place|7']


def test_imagined_trials_use_the_simulators_arm_model_unless_told_otherwise():
    assert _config().imagination().adapter == 'reference'
    assert _config(adapter='impedance').imagination().adapter == 'impedance'
    with pytest.raises(ValueError, match='adapter'):
        _config(adapter=' ').imagination()


def test_every_trial_is_recorded_in_both_worlds_and_judged(run_folder):
    records = read_results(run_folder)
    assert [r['key'] for r in records] == [t.key for t in plan_trials(_config())]
    for record in records:
        assert record['real']['steps'] == 20 and record['imagined']['steps'] == 20
        assert record['real']['success'] is False  # neither policy touches a block
        for kind in ('real', 'imagined'):
            path = run_folder / record[kind]['file']
            with EpisodeReader(path) as reader:
                states = [item.message for item in reader.messages(JOINT_STATES)]
                metadata = reader.metadata
            assert len(states) == 21  # the first frame + 20 steps
            assert metadata.extra['policy'] == record['policy']
            assert metadata.outcome in ('success', 'failure')
        assert 'judge_model_resolution' in record['real']
    moved = [r for r in records if r['policy'] == JOINTS]
    for record in moved:
        with EpisodeReader(run_folder / record['real']['file']) as reader:
            states = [item.message for item in reader.messages(JOINT_STATES)]
        first = np.array(states[0].position[:7])
        last = np.array(states[-1].position[:7])
        assert np.abs(last - TARGET).max() < 0.5 * np.abs(first - TARGET).max()


def test_a_rerun_resumes_and_a_failing_trial_is_logged_and_skipped(run_folder, tmp_path):
    evaluation = PolicyEvaluation(_config(), run_folder, _judge, log=lambda text: None)
    try:
        assert evaluation.pending() == []
        assert evaluation.run(progress=False) == (0, 0)
    finally:
        evaluation.close()
    with pytest.raises(ValueError, match='other settings'):
        PolicyEvaluation(_config(max_steps=30), run_folder, _judge)

    calls = []

    def flaky(first, final, calibration, instruction):
        calls.append(instruction)
        if len(calls) == 4:  # the first judgement of the second trial (3 per trial)
            raise RuntimeError('judge broke')
        return _judge(first, final, calibration, instruction)

    evaluation = PolicyEvaluation(_config(policies=('hold',)), tmp_path, flaky,
                                  log=lambda text: None)
    try:
        ran, failed = evaluation.run(progress=False)
    finally:
        evaluation.close()
    assert (ran, failed) == (2, 1)
    errors = [json.loads(line) for line in (tmp_path / ERRORS_FILE).read_text().splitlines()]
    assert [error['key'] for error in errors] == ['hold|pick_place|1']
    assert 'judge broke' in errors[0]['error'] and 'Traceback' in errors[0]['traceback']
    assert [r['key'] for r in read_results(tmp_path)] == ['hold|pick_place|0']
    text = (tmp_path / RESULTS_FILE).read_text()
    (tmp_path / RESULTS_FILE).write_text(text + '{"torn": ')  # a crash mid-line
    assert len(read_results(tmp_path)) == 1
    evaluation = PolicyEvaluation(_config(policies=('hold',)), tmp_path, _judge,
                                  log=lambda text: None)
    try:
        assert [t.key for t in evaluation.pending()] == ['hold|pick_place|1']
        assert evaluation.run(progress=False) == (1, 0)
    finally:
        evaluation.close()
    keys = [r['key'] for r in read_results(tmp_path)]
    assert keys == ['hold|pick_place|0', 'hold|pick_place|1']


def test_summary_rates_intervals_and_agreement():
    def record(policy, task, seed, real, imagined):
        return {'key': f'{policy}|{task}|{seed}', 'policy': policy, 'task': task,
                'seed': seed,
                'real': {'success': real, 'instruction_followed': real,
                         'judge': {'success': real, 'instruction_followed': real},
                         'judge_model_resolution': {'success': imagined,
                                                    'instruction_followed': real}},
                'imagined': {'success': imagined, 'instruction_followed': imagined}}

    records = []
    plan = {'good': (0.8, 0.7), 'fair': (0.5, 0.4), 'bad': (0.2, 0.1)}
    for policy, (real_rate, imagined_rate) in plan.items():
        for seed in range(10):
            records.append(record(policy, 'stack', seed, seed < real_rate * 10,
                                  seed < imagined_rate * 10))
    report = summarize(records)
    entry = report['rates']['good']['stack']
    assert entry['real'] == pytest.approx(0.8) and entry['imagined'] == pytest.approx(0.7)
    assert entry['n'] == 10
    low, high = entry['real_detail']['ci95']
    assert low < 0.8 < high
    assert report['pearson'] == pytest.approx(1.0)
    assert report['spearman'] == pytest.approx(1.0)
    assert report['mmrv'] == 0.0 and report['overall']['ranking_preserved']
    # each policy's imagined run fails one seed the real run solved: 27 of 30 agree
    assert report['trial_agreement'] == {'agreeing': 27, 'trials': 30,
                                         'rate': pytest.approx(0.9)}
    assert report['judge_agreement']['success']['agreement'] == 1.0
    assert report['judge_agreement_model_resolution']['success']['agreement'] == (
        pytest.approx(0.9))
    # a human label flips one imagined outcome of 'bad' and breaks nothing else
    flat = [dict(r, imagined={'success': False, 'instruction_followed': False})
            for r in records]
    assert not summarize(flat)['overall']['ranking_preserved']  # ties recover no ranking
    relabelled = summarize(records, {'bad|stack|5': True})
    assert relabelled['rates']['bad']['stack']['imagined'] == pytest.approx(0.2)
    assert relabelled['human_labels'] == 1
    assert relabelled['trial_agreement']['agreeing'] == 26  # the label disagrees with real


def test_report_files_and_human_labels_from_episode_files(run_folder):
    records = read_results(run_folder)
    report = write_report(run_folder, records)
    for name in ('report.json', 'report.md', 'scatter.png'):
        assert (run_folder / name).stat().st_size > 0
    stored = json.loads((run_folder / 'report.json').read_text())
    assert set(stored['rates']) == {'hold', JOINTS}
    assert stored['rates']['hold']['pick_place']['n'] == 2
    markdown = (run_folder / 'report.md').read_text()
    assert '| hold | pick_place |' in markdown
    sheets = sorted(path.name for path in (run_folder / 'sheets').glob('*.png'))
    assert len(sheets) == 4  # real and imagined of each policy's first trial
    assert all(f'sheets/{name}' in markdown for name in sheets)
    path = run_folder / records[0]['imagined']['file']
    set_episode_outcome(path, 'success', labeller='human:tester')
    relabelled = write_report(run_folder, records)
    assert relabelled['human_labels'] == 1
    assert relabelled['rates']['hold']['pick_place']['imagined'] >= 0.5
    assert report['trials'] == 4


def test_label_command_writes_labels_and_the_report_only_run_uses_them(run_folder, capsys):
    assert main(['evaluate', 'label', str(run_folder), '--label', 'failure',
                 '--labeller', 'tester', '--relabel']) == 0
    for record in read_results(run_folder):
        with EpisodeReader(run_folder / record['imagined']['file']) as reader:
            assert reader.metadata.outcome == 'failure'
            assert reader.metadata.labeller == 'human:tester'
    capsys.readouterr()
    assert main(['evaluate', 'policies', '--policy', 'hold', '--out', str(run_folder),
                 '--report-only']) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary['rates']['hold']['pick_place']['imagined'] == 0.0
    assert summary['trials'] == 4
