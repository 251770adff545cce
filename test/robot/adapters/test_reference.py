"""The reference adapter predicts the simulator's arm: the reference tracking model."""

import numpy as np
import pytest

from ctrl_world_ros.robot.adapters.reference import ReferenceAdapter
from ctrl_world_ros.robot.adapters.registry import load_adapter
from ctrl_world_ros.robot.arm_tracking import load_tracking_calibration, simulate_reference
from ctrl_world_ros.robot.description import DROID_RESET_POSE, RobotDescription

COMMANDS = np.concatenate([np.tile([0.3, 0.6, -0.4, -0.5, -0.3, 0.7, -0.5], (8, 1)),
                           np.tile([-0.2, 0.1, 0.3, 0.2, 0.1, -0.4, 0.3], (7, 1))])
"""15 DROID-normalised joint-velocity commands: a fast move, then a turn back."""


def test_load_adapter_builds_the_shipped_reference():
    adapter = load_adapter('reference')
    assert isinstance(adapter, ReferenceAdapter) and adapter.name == 'reference'
    q0 = np.asarray(DROID_RESET_POSE, np.float64)
    description = RobotDescription()
    expected = simulate_reference(q0[None], np.zeros((1, 7)), q0[None], COMMANDS[None],
                                  load_tracking_calibration(), 32,
                                  description.position_lower, description.position_upper)[0]
    predicted = adapter.predict(q0, COMMANDS)
    assert predicted.shape == (15, 7)
    np.testing.assert_allclose(predicted, expected, atol=1e-12)
    # it lags the naive integration q0 + 0.2 * sum(v): the arm tracks its target slowly
    naive = q0 + 0.2 * np.cumsum(COMMANDS, axis=0)
    assert np.abs(predicted[7] - q0).max() < 0.6 * np.abs(naive[7] - q0).max()


def test_batched_predictions_equal_single_ones():
    adapter = ReferenceAdapter()
    q0 = np.asarray(DROID_RESET_POSE, np.float64)
    batch = adapter.predict(np.stack([q0, q0 + 0.05]), np.stack([COMMANDS, -COMMANDS]))
    np.testing.assert_allclose(batch[0], adapter.predict(q0, COMMANDS))
    np.testing.assert_allclose(batch[1], adapter.predict(q0 + 0.05, -COMMANDS))


def test_bad_settings_are_refused(tmp_path):
    with pytest.raises(ValueError, match='substeps'):
        ReferenceAdapter(substeps=0)
    with pytest.raises(FileNotFoundError):
        load_adapter(f'reference:{tmp_path / "missing.json"}')
    bad = tmp_path / 'bad.json'
    bad.write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match='not a tracking calibration'):
        ReferenceAdapter(bad)


def test_the_simulated_arm_follows_the_reference_adapter():
    pytest.importorskip('mujoco')
    from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv

    with DroidSimEnv(DroidSimConfig(render=False)) as sim:
        first = sim.reset(task='pick_place', seed=3)
        q0 = np.asarray(first.joint_position, np.float64)
        joints = [np.asarray(sim.step(np.append(v, 0.0)).joint_position) for v in COMMANDS]
    predicted = ReferenceAdapter().predict(q0, COMMANDS)
    # in free space the simulator's computed-torque tracking equals the reference model
    assert np.abs(np.stack(joints) - predicted).max() < 2e-3


def test_a_prediction_from_its_own_joints_continues_the_motion():
    adapter = ReferenceAdapter()
    q0 = np.asarray(DROID_RESET_POSE, np.float64)
    whole = adapter.predict(q0, np.concatenate([COMMANDS, COMMANDS[::-1]]))
    first = adapter.predict(q0, COMMANDS)
    second = adapter.predict(first[-1], COMMANDS[::-1])  # the arm is moving here
    np.testing.assert_allclose(np.concatenate([first, second]), whole, atol=1e-12)
    # part of a chunk: the next one starts from its 10th step, moving
    part = adapter.predict(first[9], COMMANDS[10:])
    np.testing.assert_allclose(part, first[10:], atol=1e-12)
    # from joints it did not predict it starts at rest
    fresh = ReferenceAdapter().predict(first[-1], COMMANDS[::-1])
    assert np.abs(fresh - second).max() > 1e-3
