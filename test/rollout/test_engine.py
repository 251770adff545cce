import dataclasses

import numpy as np
import pytest
import torch

from ctrl_world_ros.model.config import get_config
from ctrl_world_ros.model.sampler import get_sampler_preset, with_overrides
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.robot.adapters import load_adapter
from ctrl_world_ros.robot.description import DROID_RESET_POSE
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.rollout.engine import ImaginationConfig, ImaginationEngine
from ctrl_world_ros.rollout.history import HistoryConfig
from ctrl_world_ros.rollout.initial_observation import InitialObservation
from ctrl_world_ros.rollout.session import build_engine
from ctrl_world_ros.rollout.settings import ImaginationSettings
from ctrl_world_ros.ros.node_config import WorldModelNodeConfig


@pytest.fixture(scope='module')
def model():
    torch.manual_seed(0)
    return CtrlWorldModel.from_config(get_config('tiny')).eval()


@pytest.fixture(scope='module')
def kinematics():
    return ForwardKinematics()


def _engine(model, kinematics, mode='stride', fill='hold'):
    config = ImaginationConfig(
        sampler=with_overrides(get_sampler_preset('fast'), steps=2),
        history=HistoryConfig(mode=mode, indices=(0, -1)), frame_fill=fill)
    return ImaginationEngine(model, load_adapter('naive'), kinematics, config)


def _observation(height=32, width=48):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (3, height, width, 3), dtype=np.uint8)
    return InitialObservation(images, DROID_RESET_POSE, 0.0, 'pick the block')


def test_a_full_chunk_gives_fifteen_steps_of_every_output(model, kinematics):
    engine = _engine(model, kinematics)
    engine.reset(_observation())
    velocities = np.tile([0.5, 0, 0, 0, 0, 0, 0], (15, 1))
    prediction = engine.step(velocities, np.linspace(0, 1, 15))
    config = model.config
    assert prediction.images.shape == (15, 3, config.view_height, config.view_width, 3)
    assert prediction.images.dtype == np.uint8
    assert prediction.steps.tolist() == list(range(1, 16))
    assert prediction.joint_position.shape == (15, 7) and prediction.pose.shape == (15, 7)
    # naive adapter: joint 1 moves 0.2 * 0.5 rad per step; reported as rad/s at 15 Hz
    assert np.allclose(np.diff(prediction.joint_position[:, 0]), 0.1)
    assert np.allclose(prediction.joint_velocity[:, 0], 1.5)
    assert np.allclose(prediction.gripper_position, np.linspace(0, 1, 15))
    assert np.allclose(prediction.pose[:, :6],
                       kinematics.flange_pose_numpy(prediction.joint_position))
    assert engine.state.step == 15


def test_short_chunks_return_only_their_valid_steps_and_time_advances(model, kinematics):
    engine = _engine(model, kinematics)
    engine.reset(_observation())
    first = engine.step(np.zeros((4, 7)), np.zeros(4))
    second = engine.step(np.zeros((15, 7)), np.zeros(15))
    assert first.steps.tolist() == [1, 2, 3, 4]
    assert second.steps.tolist() == list(range(5, 20))
    with pytest.raises(ValueError, match='1 to 15'):
        engine.step(np.zeros((16, 7)), np.zeros(16))


def test_hold_shows_the_current_frame_until_the_first_prediction(model, kinematics):
    engine = _engine(model, kinematics, fill='hold')
    engine.reset(_observation())
    initial = engine.image.copy()
    prediction = engine.step(np.zeros((15, 7)), np.zeros(15))
    assert np.array_equal(prediction.images[0], initial)
    assert np.array_equal(prediction.images[1], initial)
    assert np.array_equal(prediction.images[2], prediction.images[3])  # steps 3..5 hold
    assert not np.array_equal(prediction.images[2], initial)


def test_same_seed_same_episode_different_seed_different_images(model, kinematics):
    results = []
    for seed in (3, 3, 4):
        engine = _engine(model, kinematics)
        engine.reset(_observation(), seed=seed)
        results.append(engine.step(np.zeros((15, 7)), np.zeros(15)).images)
    assert np.array_equal(results[0], results[1])
    assert not np.array_equal(results[0], results[2])


@pytest.mark.parametrize('mode', ['stride', 'pose'])
def test_both_history_modes_run_a_multi_chunk_episode(model, kinematics, mode):
    engine = _engine(model, kinematics, mode=mode)
    engine.reset(_observation())
    for _ in range(3):
        engine.step(np.full((15, 7), 0.1), np.zeros(15))
    assert engine.state.step == 45


def test_bad_inputs_are_refused(model, kinematics):
    engine = _engine(model, kinematics)
    with pytest.raises(RuntimeError, match='reset'):
        engine.step(np.zeros((15, 7)), np.zeros(15))
    engine.reset(_observation())
    with pytest.raises(ValueError, match='NaN'):
        engine.step(np.full((15, 7), np.nan), np.zeros(15))
    two_views = InitialObservation(np.zeros((2, 8, 8, 3), np.uint8), np.zeros(7), 0.0)
    with pytest.raises(ValueError, match='views'):
        engine.reset(two_views)
    with pytest.raises(ValueError, match='history'):
        ImaginationEngine(model, load_adapter('naive'), kinematics,
                          ImaginationConfig(history=HistoryConfig(indices=(0, -2, -1))))


def test_the_engine_gives_a_history_adapter_its_last_commands_and_reported_joints(
        model, kinematics):
    adapter = load_adapter('impedance_history')
    plain = load_adapter('impedance')
    config = ImaginationConfig(sampler=with_overrides(get_sampler_preset('fast'), steps=1),
                               history=HistoryConfig(mode='stride', indices=(0, -1)))
    engine = ImaginationEngine(model, adapter, kinematics, config)
    engine.reset(_observation())
    assert engine.adapter_history is None
    rng = np.random.default_rng(1)
    commands = [rng.uniform(-0.4, 0.4, (count, 7)) for count in (4, 15, 15)]
    first = engine.step(commands[0], np.zeros(4))  # no history yet: as without one
    np.testing.assert_array_equal(first.joint_position,
                                  plain.predict(DROID_RESET_POSE, commands[0]))
    short = engine.adapter_history  # the 4 steps there are so far
    np.testing.assert_array_equal(short.velocities, commands[0])
    np.testing.assert_array_equal(short.positions,
                                  np.concatenate([[DROID_RESET_POSE], first.joint_position]))
    second = engine.step(commands[1], np.zeros(15))
    history = engine.adapter_history  # P = 10 of the 19 steps run
    reported = np.concatenate([[DROID_RESET_POSE], first.joint_position,
                               second.joint_position])
    np.testing.assert_array_equal(history.velocities,
                                  np.concatenate(commands[:2])[-10:])
    np.testing.assert_array_equal(history.positions, reported[-11:])
    third = engine.step(commands[2], np.zeros(15))
    q0 = second.joint_position[-1]
    np.testing.assert_array_equal(third.joint_position,
                                  adapter.predict(q0, commands[2], history))
    assert np.abs(third.joint_position - plain.predict(q0, commands[2])).max() > 1e-4
    engine.reset(_observation())  # a new episode forgets the last one's commands
    assert engine.adapter_history is None
    again = engine.step(commands[1], np.zeros(15))
    np.testing.assert_array_equal(again.joint_position,
                                  plain.predict(DROID_RESET_POSE, commands[1]))
    engine.step_joints(again.joint_position[:3], np.zeros(3))  # joints without commands
    assert engine.adapter_history is None


def test_the_default_adapter_is_the_impedance_model_with_its_history(model):
    # The nodes' default (and the settings'): impedance given the last 10 steps.
    settings = WorldModelNodeConfig().imagination()
    assert settings.adapter == ImaginationSettings().adapter == 'impedance_history'
    engine = build_engine(dataclasses.replace(settings, steps=1), model)
    plain = load_adapter('impedance')
    engine.reset(_observation())
    assert engine.adapter_history is None
    rng = np.random.default_rng(2)
    commands = rng.uniform(-0.4, 0.4, (2, 15, 7))
    first = engine.step(commands[0], np.zeros(15))  # the first chunk: plain impedance
    np.testing.assert_array_equal(first.joint_position,
                                  plain.predict(DROID_RESET_POSE, commands[0]))
    assert len(engine.adapter_history.velocities) == 10
    second = engine.step(commands[1], np.zeros(15))
    q0 = first.joint_position[-1]
    assert np.abs(second.joint_position - plain.predict(q0, commands[1])).max() > 1e-4


def test_an_adapter_without_history_gets_none(model, kinematics):
    engine = _engine(model, kinematics)
    engine.reset(_observation())
    engine.step(np.zeros((15, 7)), np.zeros(15))
    assert engine.adapter_history is None
