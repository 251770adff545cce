"""Tests of the gripper response model (a part of the physical adapter)."""

from pathlib import Path

import numpy as np
import pytest

from ctrl_world_ros.data.droid_annotation import DroidEpisode
from ctrl_world_ros.robot.adapters.gripper import GripperModel


def test_gripper_model_delays_and_lags_its_commands():
    gripper = GripperModel(delay=2, gain=0.5, rate=0.2)
    out = gripper.predict(np.array([0.0, 1.0]), np.array([[1.0] * 6, [0.0] * 6]))
    # the chunk's first command is taken as the one before it: the lag starts at once
    np.testing.assert_allclose(out[0], [0.2, 0.4, 0.6, 0.8, 0.9, 0.95])
    np.testing.assert_allclose(out[1], 1.0 - out[0])
    step = GripperModel(delay=2, gain=1.0, rate=1.0).predict(0.0, np.array([0.0, 0, 1, 1, 1]))
    np.testing.assert_allclose(step, [0, 0, 0, 0, 1])
    with pytest.raises(ValueError, match='do not follow'):
        gripper.predict(np.zeros(2), np.zeros((3, 4)))
    with pytest.raises(ValueError, match='gain'):
        GripperModel(gain=0.0)


def test_gripper_fit_recovers_delay_and_gain():
    truth = GripperModel(delay=2, gain=0.25, rate=1.0)
    rng = np.random.default_rng(1)
    episodes = []
    for seed in range(3):
        steps = 150
        commands = np.repeat(rng.random(steps // 25 + 1) > 0.5, 25)[:steps].astype(float)
        positions = np.concatenate([[0.0], truth.predict(0.0, commands[:-1])])
        episodes.append(DroidEpisode(
            path=Path(f'simulated_{seed}.json'), episode_id=seed, instruction='',
            success=True, joint_position=np.zeros((steps, 7)),
            cartesian_position=np.zeros((steps, 6)), gripper_position=positions,
            joint_velocity=np.zeros((steps, 7)), gripper_action=commands))
    assert GripperModel.fit(episodes) == truth
    with pytest.raises(ValueError, match='no 15-step chunk'):
        GripperModel.fit([])
