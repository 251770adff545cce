"""Tasks: layouts, instructions, success and instruction-following checks, experts."""

import math

import numpy as np
import pytest

from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.scripted import run_expert
from ctrl_world_ros.sim.tasks import (
    BASE_TASK_NAMES, check_task_name, DOWNSTREAM_TASK_NAMES, make_task, SAME_COLOR_GAP,
    SimState, SPATIAL_GAP, TASK_NAMES, WORKSPACE)
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS, NOVEL_BLOCK_COLORS, SceneSpec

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
        if name == 'pick_place_spatial':
            assert 'on the left' in episode.instruction or 'on the right' in episode.instruction
        else:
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


def _color(name):
    return name.split('_')[0]


def test_task_lists():
    assert set(BASE_TASK_NAMES) | set(DOWNSTREAM_TASK_NAMES) == set(TASK_NAMES)
    assert not set(BASE_TASK_NAMES) & set(DOWNSTREAM_TASK_NAMES)


def test_spatial_layouts_put_the_target_clear_on_its_side():
    task = make_task('pick_place_spatial', SCENE)
    sides = set()
    for seed in range(30):
        episode = task.sample(np.random.default_rng(seed))
        side = 'left' if 'on the left' in episode.instruction else 'right'
        sides.add(side)
        ys = {p.name: p.y for p in episode.placements if p.name != 'bowl'}
        assert 2 <= len(ys) <= 3 and set(ys) == {episode.target, *episode.distractors}
        colors = [_color(name) for name in ys]
        assert len(set(colors)) == len(colors) and set(colors) <= set(BLOCK_COLORS)
        sign = 1.0 if side == 'left' else -1.0
        # "Left" is the robot's left: the largest base-frame y.
        assert all(sign * (ys[episode.target] - y) >= SPATIAL_GAP
                   for name, y in ys.items() if name != episode.target)
        assert not any(color in episode.instruction for color in BLOCK_COLORS)
    assert sides == {'left', 'right'}


def test_size_layouts_hold_both_sizes_of_the_named_colour():
    task = make_task('pick_place_size', SCENE)
    relations = set()
    for seed in range(30):
        episode = task.sample(np.random.default_rng(seed))
        color = _color(episode.target)
        relation = 'larger' if 'larger' in episode.instruction else 'smaller'
        relations.add(relation)
        assert f'{relation} {color} block' in episode.instruction
        same, other = episode.distractors
        assert _color(same) == color and _color(other) != color
        assert _color(other) in BLOCK_COLORS and color in BLOCK_COLORS
        sizes = task.block(episode.target).size, task.block(same).size
        assert (sizes[0] > sizes[1]) == (relation == 'larger')
        places = {p.name: p for p in episode.placements}
        assert math.hypot(places[episode.target].x - places[same].x,
                          places[episode.target].y - places[same].y) >= SAME_COLOR_GAP
    assert relations == {'larger', 'smaller'}


def test_only_the_unseen_task_draws_novel_colours():
    unseen = make_task('pick_place_unseen', SCENE)
    for seed in range(10):
        episode = unseen.sample(np.random.default_rng(seed))
        assert _color(episode.target) in NOVEL_BLOCK_COLORS
        assert f'{_color(episode.target)} block' in episode.instruction
        assert all(_color(name) in BLOCK_COLORS for name in episode.distractors)
        assert len(episode.distractors) == 2
    for name in TASK_NAMES:
        if name == 'pick_place_unseen':
            continue
        task = make_task(name, SCENE)
        for seed in range(40):
            episode = task.sample(np.random.default_rng(seed))
            assert not any(_color(o) in NOVEL_BLOCK_COLORS for o in episode.objects), name
    # Without a novel-colour block in the scene the task says so.
    base_only = SceneSpec(blocks=tuple(b for b in SCENE.blocks if b.color in BLOCK_COLORS))
    with pytest.raises(ValueError, match='cyan'):
        make_task('pick_place_unseen', base_only).sample(np.random.default_rng(0))


def test_downstream_tasks_reuse_the_bowl_check():
    for name in DOWNSTREAM_TASK_NAMES:
        task = make_task(name, SCENE)
        episode = task.sample(np.random.default_rng(4))
        assert episode.goal == 'bowl'
        bowl = next(p for p in episode.placements if p.name == 'bowl')
        size = task.block(episode.target).size
        in_bowl = {episode.target: _pose(bowl.x, bowl.y, 0.01 + size / 2)}
        assert task.evaluate(episode, _state(episode, task, in_bowl)).instruction_followed
        assert task.success(episode, _state(episode, task, in_bowl))
        wrong = {episode.distractors[0]: _pose(bowl.x, bowl.y, 0.03)}
        evaluation = task.evaluate(episode, _state(episode, task, wrong))
        assert not evaluation.success and not evaluation.instruction_followed


def test_parked_novel_blocks_change_no_render_of_the_base_tasks():
    """The inventory's extra (cyan) blocks sit under the table, out of every view."""
    with DroidSimEnv(DroidSimConfig(image_height=48, image_width=80)) as env:
        geoms = [g for name, ids in env.index.object_geoms.items()
                 if _color(name) in NOVEL_BLOCK_COLORS for g in ids]
        assert len(geoms) == 2 * len(NOVEL_BLOCK_COLORS)
        for seed, task in enumerate(BASE_TASK_NAMES):
            env.reset(task=task, seed=seed)
            shown = env.render()
            rgba = env.model.geom_rgba[geoms].copy()
            env.model.geom_rgba[geoms, 3] = 0.0
            hidden = env.render()
            env.model.geom_rgba[geoms] = rgba
            for view in shown:
                np.testing.assert_array_equal(shown[view], hidden[view], err_msg=view)
            state = env.state()
            assert all(state.objects[name][2] < -0.5 for name in state.objects
                       if _color(name) in NOVEL_BLOCK_COLORS)
        # The check can fail: a cyan block on the table shows.
        env.reset(task='pick_place_unseen', seed=0)
        shown = env.render()
        env.model.geom_rgba[geoms, 3] = 0.0
        hidden = env.render()
        env.model.geom_rgba[geoms] = rgba
        assert any(np.any(shown[view] != hidden[view]) for view in shown)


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
