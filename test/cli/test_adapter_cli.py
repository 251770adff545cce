"""Tests of ``ctrl-world adapter`` (eval and fit) run as a subprocess."""

import json
from pathlib import Path
import subprocess
import sys

import pytest

from ctrl_world_ros.robot.adapters import MLPAdapter, TrackingAdapter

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
    assert set(json.loads(result.stdout)['adapters']) == {'naive', 'tracking', 'mlp'}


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
