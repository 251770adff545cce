"""Tests of ``ctrl-world adapter`` (eval and fit) run as a subprocess."""

import json
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from ctrl_world_ros.robot.adapters import ImpedanceAdapter, MLPAdapter, TrackingAdapter

REPO_ROOT = Path(__file__).resolve().parents[2]


def ctrl_world(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run ``ctrl-world ARGS`` with this interpreter; return the finished process."""
    return subprocess.run([sys.executable, '-m', 'ctrl_world_ros.cli.main', *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT)


@pytest.mark.shared_data
def test_eval_reports_all_adapters(droid_dir, droid_val_episodes):
    official = droid_dir / 'official_adapter' / 'model2_15_9.pth'
    result = ctrl_world('adapter', 'eval', '--episodes', *map(str, droid_val_episodes),
                        '--adapter', 'naive', '--adapter', 'tracking', '--adapter', 'mlp',
                        '--adapter', f'official:{official}')
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report['episodes'] == 2 and report['chunks'] > 0
    assert report['fk']['max_position_error_m'] < 1e-6
    assert report['fk']['max_rotation_error_rad'] < 1e-6
    errors = {name: s['joint_mae_rad'] for name, s in report['adapters'].items()}
    assert set(errors) == {'naive', 'tracking', 'mlp', 'official'}
    assert errors['naive'] > 0.1
    assert errors['official'] < 0.02
    assert errors['tracking'] <= errors['official']
    assert errors['mlp'] <= errors['official']


@pytest.mark.shared_data
def test_eval_defaults_to_naive_and_shipped(droid_val_episodes):
    result = ctrl_world('adapter', 'eval', '--episodes', str(droid_val_episodes[0]))
    assert result.returncode == 0, result.stderr
    assert set(json.loads(result.stdout)['adapters']) == {'naive', 'impedance', 'tracking',
                                                          'mlp'}


def _write_annotation(path: Path, seed: int, steps: int = 40) -> Path:
    """Write a tiny DROID-layout annotation file of an arm that lags its commands."""
    rng = np.random.default_rng(seed)
    v = np.cumsum(rng.normal(0, 0.08, (steps, 7)), axis=0).clip(-1, 1)
    q = np.zeros((steps, 7))
    q[0] = np.array([0, -0.6, 0, -2.4, 0, 1.9, 0]) + rng.uniform(-0.3, 0.3, 7)
    change = np.zeros(7)
    for t in range(steps - 1):
        change = 0.5 * change + 0.025 * v[t]
        q[t + 1] = q[t] + change
    data = {
        'episode_id': seed, 'texts': [''], 'success': 1,
        'observation.state.joint_position': q.tolist(),
        'observation.state.cartesian_position': np.zeros((steps, 6)).tolist(),
        'observation.state.gripper_position': np.zeros((steps, 1)).tolist(),
        'action.joint_velocity': v.tolist(),
        'action.gripper_position': np.zeros((steps, 1)).tolist(),
    }
    path.write_text(json.dumps(data))
    return path


def test_cross_validation_writes_one_json_per_fold(tmp_path):
    episodes = [str(_write_annotation(tmp_path / f'{k}.json', k)) for k in range(3)]
    out = tmp_path / 'cv'
    result = ctrl_world('adapter', 'eval', '--cross-validate', '--episodes', *episodes,
                        '--adapter', 'naive', '--adapter', 'impedance', '--adapter', 'tracking',
                        '--adapter', 'mlp', '--max-iterations', '2', '--epochs', '1',
                        '--out', str(out))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert sorted(p.name for p in out.iterdir()) == ['fold_00.json', 'fold_01.json',
                                                     'fold_02.json', 'summary.json']
    assert json.loads((out / 'summary.json').read_text()) == report
    for index in range(3):
        fold = json.loads((out / f'fold_{index:02d}.json').read_text())
        assert fold == report['folds'][index]
        assert fold['held_out']['path'] == episodes[index] and fold['chunks'] > 0
        assert set(fold['adapters']) == {'naive', 'impedance', 'tracking', 'mlp'}
        assert fold['adapters']['mlp']['refit'] and not fold['adapters']['naive']['refit']
    for name, scores in report['mean'].items():
        per_fold = [fold['adapters'][name]['joint_mae_rad'] for fold in report['folds']]
        assert scores['joint_mae_rad'] == pytest.approx(np.mean(per_fold))
    assert report['best'] in report['mean'] and report['best'] != 'naive'


def test_cross_validation_refits_the_recipe_of_a_file(tmp_path):
    episodes = [str(_write_annotation(tmp_path / f'{k}.json', k)) for k in range(2)]
    recipe = tmp_path / 'posed.json'
    result = ctrl_world('adapter', 'fit', '--kind', 'impedance', '--episodes', *episodes,
                        '--out', str(recipe), '--max-iterations', '2', '--pose-bias',
                        '--pose-bias-weight', '0.01')
    assert result.returncode == 0, result.stderr
    result = ctrl_world('adapter', 'eval', '--cross-validate', '--episodes', *episodes,
                        '--adapter', 'naive', '--refit', f'posed={recipe}',
                        '--max-iterations', '2')
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert set(report['mean']) == {'naive', 'posed'}
    assert all(fold['adapters']['posed']['refit'] for fold in report['folds'])
    for bad, message in ((f'naive={recipe}', 'already an adapter'), ('posed', 'NAME=PATH'),
                         (f'posed={episodes[0]}', 'not an impedance-adapter file')):
        result = ctrl_world('adapter', 'eval', '--cross-validate', '--episodes', *episodes,
                            '--adapter', 'naive', '--refit', bad, '--max-iterations', '2')
        assert result.returncode != 0 and message in result.stderr, (bad, result.stderr)
        assert 'Traceback' not in result.stderr


def test_cross_validation_blends_and_nests_the_weight(tmp_path):
    import torch
    from ctrl_world_ros.robot.adapters.mlp import JointDeltaMLP
    from ctrl_world_ros.robot.adapters.official import OFFICIAL_CONFIG
    episodes = [str(_write_annotation(tmp_path / f'{k}.json', k)) for k in range(3)]
    official = tmp_path / 'official.pth'  # the official adapter's shape, random weights
    torch.save(JointDeltaMLP(OFFICIAL_CONFIG, dtype=torch.float32).state_dict(), official)
    result = ctrl_world('adapter', 'eval', '--cross-validate', '--episodes', *episodes,
                        '--adapter', 'impedance', '--adapter', f'official:{official}',
                        '--adapter', f'blend:{official}', '--nested', '--max-iterations', '2')
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert set(report['mean']) == {'impedance', 'official', 'blend'}
    for fold in report['folds']:
        scores = fold['adapters']
        assert scores['blend']['refit'] and not scores['official']['refit']
        grid = scores['blend']['weight_errors']
        assert grid[0] == pytest.approx(scores['official']['joint_mae_rad'], rel=1e-6)
        assert grid[-1] == pytest.approx(scores['impedance']['joint_mae_rad'], rel=1e-12)
        assert scores['blend']['nested']['joint_mae_rad'] in grid
    weights = report['blend_weights']
    assert set(weights['nested']) == set(weights['inner']) == {'blend'}
    assert len(weights['inner']['blend']['folds']) == 3
    for args, message in ((['--adapter', 'blend'], 'needs a file'),
                          (['--adapter', 'naive', '--nested'], 'add --adapter blend:PATH')):
        result = ctrl_world('adapter', 'eval', '--cross-validate', '--episodes', *episodes,
                            *args, '--max-iterations', '2')
        assert result.returncode != 0 and message in result.stderr, (args, result.stderr)
        assert 'Traceback' not in result.stderr


def test_cross_validation_needs_distinct_names_and_out_needs_it(tmp_path):
    episodes = [str(_write_annotation(tmp_path / f'{k}.json', k)) for k in range(2)]
    result = ctrl_world('adapter', 'eval', '--cross-validate', '--episodes', *episodes,
                        '--adapter', 'naive', '--adapter', 'naive')
    assert result.returncode != 0 and 'distinct adapter names' in result.stderr
    result = ctrl_world('adapter', 'eval', '--episodes', *episodes, '--adapter', 'naive',
                        '--out', str(tmp_path / 'x'))
    assert result.returncode != 0 and '--out needs --cross-validate' in result.stderr
    assert 'Traceback' not in result.stderr


@pytest.mark.shared_data
def test_fit_tiny_budgets(droid_train_episodes, tmp_path):
    episodes = [str(p) for p in droid_train_episodes[:2]]
    tracking = tmp_path / 'tracking.json'
    result = ctrl_world('adapter', 'fit', '--kind', 'tracking', '--episodes', *episodes,
                        '--out', str(tracking), '--max-iterations', '2')
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary['kind'] == 'tracking' and summary['train_joint_mae_rad'] > 0
    assert isinstance(TrackingAdapter.load(tracking), TrackingAdapter)

    mlp = tmp_path / 'mlp.safetensors'
    result = ctrl_world('adapter', 'fit', '--kind', 'mlp', '--episodes', *episodes,
                        '--out', str(mlp), '--epochs', '1', '--hidden', '8', '--quiet',
                        '--tracking', f'tracking:{tracking}', '--seed', '3')
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary['heldout_joint_mae_rad'] > 0
    assert MLPAdapter.load(mlp).config.hidden == 8

    impedance = tmp_path / 'impedance.json'
    result = ctrl_world('adapter', 'fit', '--kind', 'impedance', '--episodes', *episodes,
                        '--out', str(impedance), '--max-iterations', '2')
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)['train_joint_mae_rad'] > 0
    assert isinstance(ImpedanceAdapter.load(impedance), ImpedanceAdapter)
    result = ctrl_world('adapter', 'fit', '--kind', 'impedance', '--episodes', *episodes,
                        '--out', str(impedance), '--max-iterations', '2', '--pose-bias',
                        '--pose-bias-weight', '0.5', '--shrink-weight', '0.25')
    assert result.returncode == 0, result.stderr
    posed = ImpedanceAdapter.load(impedance)
    assert posed.config.pose_bias
    assert posed.metadata['fit']['pose_bias_weight'] == 0.5
    assert posed.metadata['fit']['shrink_weight'] == 0.25


def test_missing_episode_file_fails_cleanly(tmp_path):
    result = ctrl_world('adapter', 'eval', '--episodes', str(tmp_path / 'missing.json'),
                        '--adapter', 'naive')
    assert result.returncode != 0
    assert 'no DROID annotation file' in result.stderr
    assert 'Traceback' not in result.stderr


def test_unknown_adapter_fails_with_a_suggestion(tmp_path):
    result = ctrl_world('adapter', 'eval', '--episodes', str(tmp_path / 'x.json'),
                        '--adapter', 'oficial:/x.pth')
    assert result.returncode != 0
    assert "did you mean 'official'" in result.stderr
    assert 'Traceback' not in result.stderr


def test_cross_validation_chooses_history_settings(tmp_path):
    episodes = [str(_write_annotation(tmp_path / f'{k}.json', k)) for k in range(3)]
    result = ctrl_world('adapter', 'eval', '--cross-validate', '--episodes', *episodes,
                        '--adapter', 'naive', '--adapter', 'impedance', '--history-steps',
                        '10', '--history-select', 'observer', '--max-iterations', '2')
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert set(report['mean']) == {'naive', 'impedance', 'observer'}
    for fold in report['folds']:
        scores = fold['adapters']
        assert scores['observer']['refit'] and set(scores['observer']['history']) == {
            'steps', 'gain', 'disturbance', 'ridge'}
        assert scores['impedance']['history']['steps'] == 0  # the refit without history
    for args, message in ((['--history-select', 'naive', '--history-steps', '10'],
                           'already an adapter'),
                          (['--history-select', 'h', '--history-steps', '2'],
                           'needs --history-steps >= 10')):
        result = ctrl_world('adapter', 'eval', '--cross-validate', '--episodes', *episodes,
                            '--adapter', 'naive', *args, '--max-iterations', '2')
        assert result.returncode != 0 and message in result.stderr, (args, result.stderr)
        assert 'Traceback' not in result.stderr
    result = ctrl_world('adapter', 'eval', '--episodes', *episodes, '--adapter', 'naive',
                        '--history-select', 'h')
    assert result.returncode != 0 and '--history-select needs --cross-validate' in result.stderr


def test_closed_loop_rolls_each_adapter_over_whole_episodes(tmp_path):
    episodes = [str(_write_annotation(tmp_path / f'{k}.json', k, steps=50)) for k in range(3)]
    result = ctrl_world('adapter', 'eval', '--closed-loop', '--episodes', *episodes,
                        '--adapter', 'naive', '--adapter', 'impedance', '--adapter',
                        'impedance_history')
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report['closed_loop'] and len(report['episodes']) == 3
    for row in report['episodes']:
        assert row['chunks'] == 3
        for scores in row['adapters'].values():
            assert len(scores['chunk_joint_mae_rad']) == 3
            assert scores['joint_mae_rad'] == pytest.approx(np.mean(
                scores['chunk_joint_mae_rad']))
    assert set(report['mean']['impedance']) == {
        'joint_mae_rad', 'ee_position_mae_m', 'final_joint_error_rad', 'final_ee_error_m'}
    out = tmp_path / 'cv'
    result = ctrl_world('adapter', 'eval', '--cross-validate', '--closed-loop', '--episodes',
                        *episodes, '--adapter', 'impedance', '--history-select', 'observer',
                        '--max-iterations', '2', '--out', str(out))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report['closed_loop'] and report['chunks'] == 9
    assert set(report['mean']) == {'impedance', 'observer'}
    assert report['mean']['observer']['final_joint_error_rad'] == pytest.approx(np.mean(
        [fold['adapters']['observer']['final_joint_error_rad'] for fold in report['folds']]))
    assert json.loads((out / 'summary.json').read_text()) == report
    for args, message in ((['--history-steps', '10'], 'no --history-steps'),
                          (['--cross-validate', '--history-steps', '10'], 'no history_steps')):
        result = ctrl_world('adapter', 'eval', '--closed-loop', '--episodes', *episodes,
                            '--adapter', 'naive', *args)
        assert result.returncode != 0 and message in result.stderr, (args, result.stderr)
        assert 'Traceback' not in result.stderr
