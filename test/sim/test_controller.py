"""DROID command semantics and the calibrated tracking of the MuJoCo arm."""

import json

import mujoco
import numpy as np
import pytest

from ctrl_world_ros.robot.arm_tracking import (
    CALIBRATION_FORMAT, droid_joint_target, load_tracking_calibration, simulate_reference,
    TrackingParams)
from ctrl_world_ros.robot.description import (
    DROID_RESET_POSE, GRIPPER_FINGER_TRAVEL, RobotDescription)
from ctrl_world_ros.sim.controller import ArmController
from ctrl_world_ros.sim.scene import compile_scene
from ctrl_world_ros.sim.vocabulary import FLOOR_Z, SceneSpec

DESCRIPTION = RobotDescription()


def test_droid_target_rescales_and_clips():
    q = np.zeros(7)
    v = np.array([2.0, 1.0, 0, 0, 0, 0, -0.5])
    target = droid_joint_target(q, v, DESCRIPTION.position_lower, DESCRIPTION.position_upper)
    np.testing.assert_allclose(target[:3], [0.2, 0.1, 0.0])
    np.testing.assert_allclose(target[6], -0.05)
    # Joint 4 of the FR3 must stay below -0.1518: the target is clipped to the limits.
    assert target[3] == pytest.approx(DESCRIPTION.position_upper[3])


def test_tracking_params_validation_and_round_trip():
    params = load_tracking_calibration()
    assert TrackingParams.from_dict(params.to_dict()) == params
    with pytest.raises(ValueError, match='stiffness'):
        TrackingParams((1.0,) * 6, (1.0,) * 7, (0.0,) * 7)
    with pytest.raises(ValueError, match='damping'):
        TrackingParams((1.0,) * 7, (-1.0,) * 7, (0.0,) * 7)
    with pytest.raises(ValueError, match='command_delay'):
        TrackingParams((1.0,) * 7, (1.0,) * 7, (0.0,) * 7, command_delay=1.0)
    with pytest.raises(ValueError, match='unknown'):
        TrackingParams.from_dict({**params.to_dict(), 'gain': 1})
    with pytest.raises(ValueError, match='unstable'):
        TrackingParams((1e6,) * 7, (1.0,) * 7, (0.0,) * 7).check_timestep(1 / 480)


def test_load_calibration_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_tracking_calibration(tmp_path / 'missing.json')
    bad = tmp_path / 'bad.json'
    bad.write_text(json.dumps({'format': 'other'}))
    with pytest.raises(ValueError, match=CALIBRATION_FORMAT):
        load_tracking_calibration(bad)


def test_shipped_response_is_lagged_like_droid():
    """A constant command moves the joints ~0.05 rad per unit per step, not 0.2."""
    params = load_tracking_calibration()
    q0 = np.tile(DROID_RESET_POSE, (1, 1))
    v = np.full((1, 30, 7), 0.5)
    out = simulate_reference(q0, np.zeros_like(q0), q0, v, params, 32,
                             DESCRIPTION.position_lower - 10, DESCRIPTION.position_upper + 10)
    per_step = (out[0, -1] - out[0, -11]) / 10 / 0.5
    assert np.all(per_step > 0.02) and np.all(per_step < 0.1)
    # The steady-state model (used by the scripted experts) agrees to 10 %.
    expected = params.steady_state_velocity(np.full(7, 0.5)) / 15 / 0.5
    np.testing.assert_allclose(per_step, expected, rtol=0.1)
    speed = np.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2, 0.0])
    np.testing.assert_allclose(params.steady_state_velocity(params.command_for_velocity(speed)),
                               speed, atol=1e-12)


def test_small_commands_stick():
    """Coulomb friction with stiction: tiny commands do not move the arm."""
    params = load_tracking_calibration()
    q0 = DROID_RESET_POSE[None]
    out = simulate_reference(q0, np.zeros_like(q0), q0, np.full((1, 15, 7), 0.01), params,
                             32, DESCRIPTION.position_lower, DESCRIPTION.position_upper)
    assert np.max(np.abs(out - q0)) < 1e-3


@pytest.fixture(scope='module')
def arm():
    spec = SceneSpec(physics_substeps=32)
    model, index = compile_scene(spec)
    data = mujoco.MjData(model)
    for slot, address in enumerate(index.object_qpos.values()):
        data.qpos[address:address + 3] = (0.1 * slot, 0.0, FLOOR_Z + 0.05)
        data.qpos[address + 3:address + 7] = (1, 0, 0, 0)
    params = load_tracking_calibration()
    return model, index, data, params, ArmController(model, index, DESCRIPTION, params, 32)


def _reset_arm(model, index, data, controller):
    data.qpos[list(index.arm_qpos)] = DROID_RESET_POSE
    for dof in index.finger_dof:
        data.qpos[model.jnt_qposadr[model.dof_jntid[dof]]] = GRIPPER_FINGER_TRAVEL
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)
    controller.reset(data)


def test_mujoco_arm_follows_the_reference_model(arm):
    model, index, data, params, controller = arm
    _reset_arm(model, index, data, controller)
    rng = np.random.default_rng(3)
    commands = np.clip(np.cumsum(rng.normal(0, 0.15, (20, 7)), axis=0), -0.6, 0.6)
    q0 = DROID_RESET_POSE[None]
    reference = simulate_reference(q0, np.zeros_like(q0), q0, commands[None], params, 32,
                                   DESCRIPTION.position_lower, DESCRIPTION.position_upper)[0]
    measured = []
    for command in commands:
        controller.step(data, command, 0.0)
        measured.append(data.qpos[list(index.arm_qpos)].copy())
    measured = np.array(measured)
    assert np.max(np.abs(measured - DROID_RESET_POSE)) > 0.05
    assert np.max(np.abs(measured - reference)) < 1e-4


def test_hold_is_still_and_gripper_is_rate_limited(arm):
    model, index, data, params, controller = arm
    _reset_arm(model, index, data, controller)
    for _ in range(3):
        controller.step(data, np.zeros(7), 1.0)
    assert np.max(np.abs(data.qpos[list(index.arm_qpos)] - DROID_RESET_POSE)) < 1e-5
    expected = min(1.0, 3 * params.gripper_speed / 15)
    assert controller.gripper_command == pytest.approx(expected, abs=1e-6)
    for _ in range(30):
        controller.step(data, np.zeros(7), 1.0)
    assert data.qpos[index.finger_qpos] < 0.002  # closed on nothing


def test_controller_rejects_a_mismatched_timestep(arm):
    model, index, _, params, _ = arm
    with pytest.raises(ValueError, match='substeps'):
        ArmController(model, index, DESCRIPTION, params, 16)
