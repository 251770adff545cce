"""Tracking calibration: the fit recovers a known model; the shipped one beats baselines."""

from importlib import resources
import json
from pathlib import Path

import numpy as np
import pytest

from ctrl_world_ros.data.droid_annotation import load_droid_episode
from ctrl_world_ros.robot.arm_tracking import (
    CALIBRATION_FORMAT, load_tracking_calibration, simulate_reference, TrackingParams)
from ctrl_world_ros.robot.description import RobotDescription
from ctrl_world_ros.sim.calibration import (
    chunk_mae, ChunkSet, estimate_gripper_speed, evaluate, fit_tracking_params,
    hold_prediction, main, make_chunks, model_prediction, naive_prediction,
    simulator_prediction)

PANDA = RobotDescription('panda')
LOWER, UPPER = PANDA.position_lower, PANDA.position_upper


def _shipped() -> dict:
    resource = resources.files('ctrl_world_ros.robot') / 'assets' / 'tracking_calibration.json'
    return json.loads(resource.read_text(encoding='utf-8'))


def test_fit_recovers_a_known_model():
    truth = TrackingParams(stiffness=(40, 30, 60, 30, 90, 50, 70),
                           damping=(6, 5, 7, 5, 10, 6, 8),
                           friction=(0.4, 0.3, 0.5, 0.7, 1.5, 1.0, 1.2))
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-0.5, 0.5, (24, 7)) + (LOWER + UPPER) / 2
    velocities = np.clip(np.cumsum(rng.normal(0, 0.2, (24, 15, 7)), axis=1), -1, 1)
    future = simulate_reference(q0, np.zeros_like(q0), q0, velocities, truth, 8, LOWER, UPPER)
    chunks = ChunkSet(q0, np.zeros_like(q0), q0, velocities, future, 'rest')
    params, mae = fit_tracking_params(chunks, LOWER, UPPER, substeps=8, max_iterations=150)
    hold = chunk_mae(hold_prediction(chunks), chunks)
    assert mae < 0.1 * hold
    assert mae == pytest.approx(chunk_mae(
        simulate_reference(q0, q0 * 0, q0, velocities, params, 8, LOWER, UPPER), chunks))


def test_simulator_replay_equals_the_reference_model():
    params = load_tracking_calibration()
    rng = np.random.default_rng(1)
    q0 = np.tile([0.0, -0.6, 0.0, -2.4, 0.0, 1.9, 0.0], (4, 1)) + rng.normal(0, 0.2, (4, 7))
    qd0 = rng.normal(0, 0.2, (4, 7))
    velocities = np.clip(rng.normal(0, 0.4, (4, 15, 7)), -1, 1)
    chunks = ChunkSet(q0, qd0, q0, velocities, np.zeros_like(velocities), 'history')
    reference = model_prediction(params, chunks, 32, LOWER, UPPER)
    replay = simulator_prediction(params, chunks, 32)
    assert np.max(np.abs(reference - q0[:, None])) > 0.05
    assert np.max(np.abs(replay - reference)) < 1e-4


def test_make_chunks_protocol(droid_train_episodes):
    episode = load_droid_episode(droid_train_episodes[0])
    chunks = make_chunks([episode], LOWER, UPPER, anchor='history')
    assert chunks.num_chunks == len(range(0, episode.num_steps - 15, 5))
    np.testing.assert_array_equal(chunks.q0[1], episode.joint_position[5])
    np.testing.assert_array_equal(chunks.future[1], episode.joint_position[6:21])
    np.testing.assert_allclose(chunks.qd0[1], (episode.joint_position[5]
                                               - episode.joint_position[4]) * 15)
    rest = make_chunks([episode], LOWER, UPPER, anchor='rest')
    assert np.all(rest.qd0 == 0)
    with pytest.raises(ValueError, match='anchor'):
        make_chunks([episode], LOWER, UPPER, anchor='warm')


def test_shipped_calibration_beats_baselines_on_val(droid_val_episodes):
    params = load_tracking_calibration()
    val = [load_droid_episode(path) for path in droid_val_episodes]
    results = evaluate(params, val, substeps=_shipped()['fit']['protocol']['substeps'])
    for anchor, numbers in results.items():
        assert numbers['model'] < 0.5 * numbers['hold'], (anchor, numbers)
        assert numbers['model'] < 0.2 * numbers['naive'], (anchor, numbers)
    history = results['history']
    assert history['model'] < 0.025
    # The numbers recorded in the shipped file are the ones it reproduces.
    recorded = _shipped()['fit']['val']
    for anchor in results:
        for key in ('model', 'naive', 'hold'):
            assert recorded[anchor][key] == pytest.approx(results[anchor][key], abs=1e-5)
    chunks = make_chunks(val, LOWER, UPPER)
    assert chunk_mae(naive_prediction(chunks), chunks) > 0.15


def test_gripper_speed_estimate(droid_train_episodes):
    episodes = [load_droid_episode(path) for path in droid_train_episodes]
    speed = estimate_gripper_speed(episodes)
    assert 0.3 < speed < 3.0
    assert load_tracking_calibration().gripper_speed == pytest.approx(speed, abs=1e-5)


def test_cli_writes_a_calibration(droid_train_episodes, droid_val_episodes, tmp_path):
    out = tmp_path / 'calibration.json'
    code = main(['--episodes', str(droid_train_episodes[1]), '--val-episodes',
                 str(droid_val_episodes[0]), '--out', str(out), '--substeps', '8',
                 '--max-iterations', '40'])
    assert code == 0
    data = json.loads(out.read_text())
    assert data['format'] == CALIBRATION_FORMAT
    assert TrackingParams.from_dict(data['params']).command_delay == 0.0
    assert str(Path(droid_train_episodes[1]).parent) not in data['fit']['command']
    assert data['fit']['val']['history']['model'] < data['fit']['val']['history']['hold']
    assert load_tracking_calibration(out) == TrackingParams.from_dict(data['params'])
