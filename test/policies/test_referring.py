"""Referring expressions on rendered frames: several blocks of a colour, left / right, sizes.

Frames come from the simulator at 192x320 and resized to the world model's 64x96; the
truth (which block the episode means) is read from the simulator in the tests only.
"""

import cv2
import numpy as np
import pytest

from ctrl_world_ros.policies.base import PolicyObservation
from ctrl_world_ros.policies.instructions import parse_instruction, ParsedInstruction
from ctrl_world_ros.policies.perception import ObjectEstimate, Perception
from ctrl_world_ros.policies.referring import (
    apparent_sizes, BLOCK_NAMES, BlockInstance, find_blocks, locate_target, match_blocks,
    resolve_target)
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv

SIZES = ((192, 320), (64, 96))


@pytest.fixture(scope='module')
def env():
    with DroidSimEnv(DroidSimConfig(render=False)) as sim:
        yield sim


@pytest.fixture(scope='module')
def perception():
    return Perception()


def _observation(env, size):
    images = env.render()
    if size != images['exterior_1'].shape[:2]:
        images = {view: cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA)
                  for view, image in images.items()}
    return PolicyObservation(images=images, joint_position=env.joint_position(),
                             gripper_position=0.0, instruction=env.episode.instruction,
                             calibration=env.calibration())


def _position(env, name):
    return env.state().objects[name][:3]


@pytest.mark.parametrize('size', SIZES)
def test_locate_all_keeps_two_blocks_of_a_colour_apart(env, perception, size):
    env.reset(task='pick_place_size', seed=0)
    color = env.episode.target.split('_')[0]
    observation = _observation(env, size)
    estimates = perception.locate_all(observation, color)
    names = (env.episode.target, env.episode.distractors[0])
    assert len(estimates) == 2
    for name in names:
        errors = [np.linalg.norm(e.position[:2] - _position(env, name)[:2]) for e in estimates]
        assert min(errors) < 0.02, (name, errors)
    # The larger block looks larger.
    sizes = apparent_sizes(observation, estimates)
    larger = int(np.argmax(sizes))
    truth = max(names, key=lambda n: env.task.block(n).size)
    assert np.linalg.norm(estimates[larger].position[:2] - _position(env, truth)[:2]) < 0.02
    assert 1.15 < max(sizes) / min(sizes) < 2.0, sizes
    # One block of a colour: one estimate, as locate() gives.
    other = env.episode.distractors[1].split('_')[0]
    alone = perception.locate_all(observation, other)
    assert len(alone) == 1
    np.testing.assert_allclose(alone[0].position, perception.locate(observation, other).position)


@pytest.mark.parametrize('size', SIZES)
@pytest.mark.parametrize('task', ['pick_place_spatial', 'pick_place_size'])
def test_the_resolver_finds_the_episode_target(env, perception, task, size):
    for seed in range(8):
        env.reset(task=task, seed=seed)
        observation = _observation(env, size)
        parsed = parse_instruction(env.episode.instruction)
        block = locate_target(perception, observation, parsed)
        truth = _position(env, env.episode.target)
        assert block is not None, (seed, env.episode.instruction)
        assert block.color == env.episode.target.split('_')[0]
        assert np.linalg.norm(block.position[:2] - truth[:2]) < 0.03, (seed, size)


def test_find_blocks_sees_every_block_and_no_blend(env, perception):
    env.reset(task='pick_place_unseen', seed=1)
    blocks = find_blocks(perception, _observation(env, SIZES[0]), BLOCK_NAMES)
    truth = sorted(name.split('_')[0] for name in env.episode.objects if 'block' in name)
    assert sorted(block.color for block in blocks) == truth
    assert all(0.035 < block.size < 0.09 for block in blocks), blocks


def _block(color, y, size):
    estimate = ObjectEstimate(color, np.array([0.5, y, 0.02]), 0.9, ('exterior_1',), 0.0, {})
    return BlockInstance(color, estimate, size)


def test_resolve_target_rules():
    red_left, blue_right = _block('red', 0.2, 0.05), _block('blue', -0.1, 0.05)
    red_small = _block('red', -0.2, 0.04)
    blocks = [red_left, blue_right, red_small]
    left = ParsedInstruction('pick_place_spatial', '', 'bowl', 'white', 'left')
    assert resolve_target(left, blocks) is red_left
    assert resolve_target(ParsedInstruction('pick_place_spatial', '', 'bowl', 'white',
                                            'right'), blocks) is red_small
    larger = ParsedInstruction('pick_place_size', 'red', 'bowl', 'white', 'larger')
    assert resolve_target(larger, blocks) is red_left
    smaller = ParsedInstruction('pick_place_size', 'red', 'bowl', 'white', 'smaller')
    assert resolve_target(smaller, blocks) is red_small
    # One candidate is no reference to resolve.
    assert resolve_target(larger, [red_left, blue_right]) is None
    with pytest.raises(ValueError, match='no relation'):
        resolve_target(ParsedInstruction('pick_place', 'red', 'bowl', 'white'), blocks)


def test_match_blocks_least_total_displacement():
    starts = [np.array([0.5, 0.1]), np.array([0.5, -0.1])]
    # The first block went to the bowl next to where the second one still is.
    assert match_blocks(starts, [np.array([0.5, -0.12]), np.array([0.55, -0.2])]) == [1, 0]
    assert match_blocks(starts, [np.array([0.5, -0.1])]) == [None, 0]
    assert match_blocks(starts, []) == [None, None]
    assert match_blocks(starts[:1], [np.array([0.4, 0.0]), np.array([0.5, 0.11])]) == [1]


def test_match_blocks_keeps_a_still_block_on_the_moved_ones_path_in_place():
    starts = [np.array([0.5, 0.1]), np.array([0.5, 0.0])]
    # The first block went past the second one (noisy positions): by total distance
    # alone the swap (0.095 + 0.101) would beat the truth (0.201 + 0.005).
    ends = [np.array([0.5, -0.101]), np.array([0.5, 0.005])]
    assert match_blocks(starts, ends) == [0, 1]
