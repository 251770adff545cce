"""Tests of the DROID action semantics (ctrl_world_ros.robot.actions)."""

import numpy as np
import pytest

from ctrl_world_ros.robot import actions


def test_constants():
    assert actions.MAX_JOINT_DELTA_RAD == 0.2
    assert actions.CONTROL_HZ == 15.0
    assert actions.RAD_PER_S_PER_UNIT == pytest.approx(3.0)


def test_normalize_rescales_only_vectors_beyond_one():
    v = np.array([[0.5, -0.2, 0.1, 0.0, 0.3, -0.9, 1.0],
                  [2.0, -1.0, 0.5, 0.0, 0.0, 0.0, -4.0]])
    out = actions.normalize_joint_velocity(v)
    np.testing.assert_array_equal(out[0], v[0])
    np.testing.assert_allclose(out[1], v[1] / 4.0)
    assert np.max(np.abs(out)) <= 1.0


def test_normalize_keeps_gripper_of_actions_and_batch_dims():
    a = np.zeros((2, 3, 8))
    a[..., 0] = 3.0
    a[..., 7] = 0.7
    out = actions.normalize_joint_velocity(a)
    assert out.shape == (2, 3, 8)
    np.testing.assert_allclose(out[..., 0], 1.0)
    np.testing.assert_allclose(out[..., 7], 0.7)


def test_joint_position_target():
    q = np.linspace(-1, 1, 7)
    v = np.full(7, 0.5)
    np.testing.assert_allclose(actions.joint_position_target(q, v), q + 0.1)
    big = np.array([2.0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(actions.joint_position_target(q, big)[0], q[0] + 0.2)


def test_rate_conversions_round_trip():
    v = np.array([[0.1, -0.5, 0.9, 0.0, 0.3, -0.2, 1.0]])
    w = actions.droid_to_rad_per_s(v)
    np.testing.assert_allclose(w, v * 3.0)
    np.testing.assert_allclose(actions.rad_per_s_to_droid(w), v)
    # a rate beyond 3 rad/s keeps its direction, capped at one unit
    np.testing.assert_allclose(actions.rad_per_s_to_droid(np.full(7, 6.0)), np.ones(7))


def test_split_and_clip():
    a = np.arange(16, dtype=float).reshape(2, 8) / 10
    v, g = actions.split_droid_action(a)
    assert v.shape == (2, 7) and g.shape == (2,)
    np.testing.assert_array_equal(g, a[:, 7])
    np.testing.assert_array_equal(actions.clip_gripper_position([-0.5, 0.4, 1.5]),
                                  [0.0, 0.4, 1.0])


@pytest.mark.parametrize('function', [actions.normalize_joint_velocity,
                                      actions.droid_to_rad_per_s,
                                      actions.rad_per_s_to_droid,
                                      actions.split_droid_action])
def test_wrong_last_dimension_is_rejected(function):
    with pytest.raises(ValueError, match=r'shape \[2, 5\]'):
        function(np.zeros((2, 5)))


@pytest.mark.parametrize('bad', [np.nan, np.inf])
def test_nan_and_inf_are_rejected_with_the_index(bad):
    v = np.zeros((3, 7))
    v[1, 4] = bad
    with pytest.raises(ValueError, match=r'NaN or Inf at index \(1, 4\)'):
        actions.normalize_joint_velocity(v)
    with pytest.raises(ValueError, match='NaN or Inf'):
        actions.joint_position_target(v, np.zeros(7))
    with pytest.raises(ValueError, match='NaN or Inf'):
        actions.clip_gripper_position([0.0, bad])
    with pytest.raises(ValueError, match='NaN or Inf'):
        actions.split_droid_action(np.full(8, bad))


def test_target_shapes_must_broadcast():
    with pytest.raises(ValueError, match='do not broadcast'):
        actions.joint_position_target(np.zeros((2, 7)), np.zeros((3, 7)))
