"""Scripted behaviours: the expert succeeds, the failure modes fail, exploration moves."""

import numpy as np
import pytest

from ctrl_world_ros.sim.behaviours import (
    BehaviourConfig, BEHAVIOURS, DEFAULT_MIX, make_behaviour)
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv

SEED = 3


@pytest.fixture(scope='module')
def env():
    with DroidSimEnv(DroidSimConfig(render=False)) as sim:
        yield sim


def _run(env, task, behaviour, steps=200, seed=SEED):
    env.reset(task=task, seed=seed)
    acting = make_behaviour(behaviour, env, np.random.default_rng(0))
    start = env.joint_position().copy()
    for _ in range(steps):
        env.step(acting.act())
        if acting.finished and env.success():
            break
    return env.evaluate(), acting, start


def test_mix_matches_the_behaviours():
    assert len(DEFAULT_MIX) == len(BEHAVIOURS)
    assert sum(DEFAULT_MIX) == pytest.approx(1.0)


def test_expert_with_noise_succeeds(env):
    evaluation, _, _ = _run(env, 'pick_place', 'expert')
    assert evaluation.success and evaluation.instruction_followed


def test_missed_grasp_fails(env):
    evaluation, acting, _ = _run(env, 'pick_place', 'missed_grasp')
    assert acting.name == 'missed_grasp'
    assert not evaluation.success


def test_drop_fails(env):
    evaluation, _, _ = _run(env, 'stack', 'drop')
    assert not evaluation.success


def test_wrong_object_moves_a_distractor(env):
    evaluation, acting, _ = _run(env, 'pick_place', 'wrong_object')
    assert acting.name == 'wrong_object'
    assert not evaluation.instruction_followed
    assert evaluation.moved_distractors


def test_explore_moves_the_arm_and_stays_in_range(env):
    env.reset(task='pick_place', seed=SEED)
    acting = make_behaviour('explore', env, np.random.default_rng(1))
    start = env.joint_position().copy()
    actions = []
    for _ in range(60):
        action = acting.act()
        actions.append(action)
        env.step(action)
    actions = np.array(actions)
    assert np.all(np.abs(actions[:, :7]) <= 1.0)
    assert set(np.unique(actions[:, 7])) <= {0.0, 1.0}
    assert np.max(np.abs(env.joint_position() - start)) > 0.05


def test_unknown_behaviour_and_bad_config_are_refused(env):
    env.reset(task='pick_place', seed=SEED)
    with pytest.raises(ValueError, match='unknown behaviour'):
        make_behaviour('dance', env, np.random.default_rng(0))
    with pytest.raises(ValueError, match='explore_period_s'):
        BehaviourConfig(explore_period_s=(2.0, 1.0))
