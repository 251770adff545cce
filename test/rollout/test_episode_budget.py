import numpy as np
import pytest

from ctrl_world_ros.rollout.command_buffer import CommandChunk
from ctrl_world_ros.rollout.episode_budget import EpisodeBudget


def chunk(steps: int) -> CommandChunk:
    return CommandChunk(np.zeros((steps, 7)), np.linspace(0.0, 1.0, steps), 'full')


def nothing_buffered() -> int:
    return 0


def test_no_limit_passes_every_chunk():
    budget = EpisodeBudget(0)
    for _ in range(5):
        taken, warnings = budget.take(chunk(15), nothing_buffered)
        assert taken.num_steps == 15 and warnings == []
    assert not budget.full and budget.planned == 75


def test_a_chunk_reaching_the_limit_fills_the_episode():
    budget = EpisodeBudget(30)
    assert budget.take(chunk(15), nothing_buffered)[1] == []
    taken, warnings = budget.take(chunk(15), nothing_buffered)
    assert taken.num_steps == 15 and budget.full
    assert warnings == ['reached max_episode_steps=30: further commands are refused until '
                        '~/reset']


def test_a_chunk_past_the_limit_is_cut_and_the_buffer_dropped():
    budget = EpisodeBudget(20)
    budget.take(chunk(15), nothing_buffered)
    taken, warnings = budget.take(chunk(15), lambda: 7)
    assert taken.num_steps == 5 and budget.full
    np.testing.assert_array_equal(taken.gripper, chunk(15).gripper[:5])
    assert warnings == ['reached max_episode_steps=20: 17 command steps dropped; further '
                        'commands are refused until ~/reset']
    assert budget.take(chunk(3), nothing_buffered)[0] is None  # nothing left


def test_a_new_episode_starts_with_the_whole_budget():
    budget = EpisodeBudget(15)
    budget.take(chunk(15), nothing_buffered)
    assert budget.full
    budget.start_episode()
    assert not budget.full and budget.planned == 0
    assert budget.take(chunk(10), nothing_buffered)[0].num_steps == 10


def test_a_negative_limit_is_refused():
    with pytest.raises(ValueError, match='max_episode_steps must be an integer >= 0'):
        EpisodeBudget(-1)
