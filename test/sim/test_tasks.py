"""Tasks: layouts, instructions, success and instruction-following checks, experts."""

import math

import numpy as np
import pytest

from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.scene import SceneSpec
from ctrl_world_ros.sim.scripted import run_expert
from ctrl_world_ros.sim.tasks import (
    check_task_name, make_task, SimState, TASK_NAMES, WORKSPACE)

SCENE = SceneSpec()


def _pose(x, y, z, yaw=0.0):
    return np.array([x, y, z, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _state(episode, task, moves=None, held=frozenset()):
    initial = {p.name: _pose(p.x, p.y, p.z, p.yaw) for p in episode.placements}
    objects = dict(initial)
    objects.update(moves or {})
    return SimState(objects=objects, initial=initial, held=frozenset(held),
                    gripper_position=0.0, tcp_position=np.zeros(3))


@pytest.mark.parametrize('name', TASK_NAMES)
def test_layouts_are_reachable_non_overlapping_and_seeded(name):
    task = make_task(name, SCENE)
    layouts = set()
    for seed in range(15):
        episode = task.sample(np.random.default_rng(seed))
        assert episode.task == name
        assert episode.target in episode.objects
        assert set(episode.distractors) <= set(episode.objects)
        assert episode.target.split('_')[0] in episode.instruction
        (x0, x1), (y0, y1) = WORKSPACE
        placements = episode.placements
        for i, a in enumerate(placements):
            assert x0 <= a.x <= x1 and y0 <= a.y <= y1
            for b in placements[i + 1:]:
                gap = math.hypot(a.x - b.x, a.y - b.y)
                assert gap >= task.footprint(a.name) + task.footprint(b.name)
        layouts.add(tuple((p.name, round(p.x, 6)) for p in placements))
        again = task.sample(np.random.default_rng(seed))
        assert again == episode
    assert len(layouts) == 15


def test_pick_place_success_and_following():
    task = make_task('pick_place', SCENE)
    episode = task.sample(np.random.default_rng(0))
    bowl = next(p for p in episode.placements if p.name == 'bowl')
    size = task.block(episode.target).size
    in_bowl = {episode.target: _pose(bowl.x + 0.01, bowl.y, 0.01 + size / 2)}
    state = _state(episode, task, in_bowl)
    evaluation = task.evaluate(episode, state)
    assert evaluation.success and evaluation.instruction_followed
    assert not task.success(episode, _state(episode, task, in_bowl, held={episode.target}))
    assert not task.evaluate(episode, _state(episode, task)).success
    # A distractor in the bowl instead: not a success, not following.
    wrong = {episode.distractors[0]: _pose(bowl.x, bowl.y, 0.03)}
    evaluation = task.evaluate(episode, _state(episode, task, wrong))
    assert not evaluation.success and not evaluation.instruction_followed
    assert evaluation.moved_distractors == (episode.distractors[0],)
    # The right block in the bowl, but a distractor knocked over on the way.
    both = {**in_bowl, episode.distractors[1]: _pose(0.3, 0.3, 0.02)}
    evaluation = task.evaluate(episode, _state(episode, task, both))
    assert evaluation.success and not evaluation.instruction_followed


def test_stack_success():
    task = make_task('stack', SCENE)
    episode = task.sample(np.random.default_rng(1))
    base = next(p for p in episode.placements if p.name == episode.goal)
    top_size = task.block(episode.target).size
    base_size = task.block(episode.goal).size
    assert top_size <= base_size
    on_top = {episode.target: _pose(base.x + 0.005, base.y, base_size + top_size / 2)}
    assert task.success(episode, _state(episode, task, on_top))
    beside = {episode.target: _pose(base.x + base_size, base.y, top_size / 2)}
    assert not task.success(episode, _state(episode, task, beside))
    floating = {episode.target: _pose(base.x, base.y, base_size + top_size / 2 + 0.05)}
    assert not task.success(episode, _state(episode, task, floating))


def test_push_and_towel_success():
    push = make_task('push_to_region', SCENE)
    episode = push.sample(np.random.default_rng(2))
    cx, cy = episode.region_center
    size = push.block(episode.target).size
    assert not push.success(episode, _state(episode, push))
    assert push.success(episode, _state(episode, push,
                                        {episode.target: _pose(cx + 0.02, cy, size / 2)}))
    assert not push.success(episode, _state(episode, push,
                                            {episode.target: _pose(cx, cy, size / 2 + 0.1)}))
    towel_task = make_task('place_on_towel', SCENE)
    episode = towel_task.sample(np.random.default_rng(3))
    towel = next(p for p in episode.placements if p.name == 'towel')
    size = towel_task.block(episode.target).size
    on = {episode.target: _pose(towel.x, towel.y, 0.004 + size / 2)}
    assert towel_task.success(episode, _state(episode, towel_task, on))
    off = {episode.target: _pose(towel.x + 0.2, towel.y, size / 2)}
    assert not towel_task.success(episode, _state(episode, towel_task, off))


def test_unknown_task_suggests_the_closest():
    with pytest.raises(ValueError, match="did you mean 'stack'"):
        check_task_name('stak')


@pytest.fixture(scope='module')
def state_env():
    with DroidSimEnv(DroidSimConfig(render=False)) as env:
        yield env


@pytest.mark.parametrize('task, seed', [('pick_place', 0), ('stack', 1),
                                        ('push_to_region', 2)])
def test_scripted_expert_succeeds(state_env, task, seed):
    result = run_expert(state_env, task=task, seed=seed, max_steps=300)
    assert result['success'], result
    assert result['instruction_followed'], result
