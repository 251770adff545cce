import numpy as np
import pytest

from ctrl_world_ros.rollout.command_buffer import CommandBuffer, CommandBufferConfig


class FakeClock:
    """A settable monotonic clock (seconds)."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock():
    return FakeClock()


def _buffer(clock, **kwargs) -> CommandBuffer:
    return CommandBuffer(CommandBufferConfig(**kwargs), clock=clock)


def test_fifteen_steps_make_a_full_chunk_with_the_latest_gripper(clock):
    buffer = _buffer(clock)
    buffer.add_gripper([0.8])
    for step in range(15):
        assert buffer.add_velocity(np.full(7, step / 100)).accepted_steps == 1
    chunk = buffer.pop_chunk()
    assert chunk.reason == 'full' and chunk.num_steps == 15
    assert np.allclose(chunk.velocities[:, 0], np.arange(15) / 100)
    assert np.all(chunk.gripper == 0.8)
    assert buffer.pop_chunk() is None


def test_combined_actions_carry_their_own_gripper(clock):
    buffer = _buffer(clock, chunk_steps=3)
    for gripper in (0.0, 0.5, 1.0):
        buffer.add_action(np.concatenate([np.zeros(7), [gripper]]))
    assert buffer.pop_chunk().gripper.tolist() == [0.0, 0.5, 1.0]


def test_partial_chunk_closes_after_the_timeout_only(clock):
    buffer = _buffer(clock, timeout_s=0.5)
    buffer.add_velocity(np.zeros(7))
    clock.now = 0.49
    assert buffer.pop_chunk() is None
    clock.now = 0.5
    chunk = buffer.pop_chunk()
    assert chunk.reason == 'timeout' and chunk.num_steps == 1


def test_chunk_message_closes_the_open_partial_chunk_first(clock):
    buffer = _buffer(clock)
    buffer.add_velocity(np.full(7, 0.1))
    buffer.add_chunk(np.full((4, 7), 0.2), gripper=np.ones(4))
    first, second = buffer.pop_chunk(), buffer.pop_chunk()
    assert (first.num_steps, first.reason) == (1, 'chunk_message')
    assert (second.num_steps, second.reason) == (4, 'chunk_message')
    assert np.all(second.velocities == 0.2) and np.all(second.gripper == 1.0)


def test_commands_during_prediction_queue_for_the_next_chunk(clock):
    buffer = _buffer(clock, chunk_steps=2)
    for _ in range(5):
        buffer.add_velocity(np.zeros(7))
    assert buffer.pending_steps == 5
    assert [buffer.pop_chunk().num_steps for _ in range(2)] == [2, 2]
    assert buffer.flush().num_steps == 1


def test_overflow_refuses_with_a_reason_and_counts(clock):
    buffer = _buffer(clock, chunk_steps=2, max_queued_steps=4)
    results = [buffer.add_velocity(np.zeros(7)) for _ in range(6)]
    assert [r.accepted_steps for r in results] == [1, 1, 1, 1, 0, 0]
    assert 'queue full' in results[-1].warnings[0]
    assert buffer.refused_commands == 2 and buffer.pending_steps == 4


@pytest.mark.parametrize('command, message', [
    (np.zeros(6), '7 values'),
    (np.array([0, 0, np.nan, 0, 0, 0, 0]), 'NaN'),
    (np.array([0, 0, np.inf, 0, 0, 0, 0]), 'NaN or Inf'),
])
def test_bad_velocities_are_refused(clock, command, message):
    buffer = _buffer(clock)
    result = buffer.add_velocity(command)
    assert result.accepted_steps == 0 and message in result.warnings[0]
    assert buffer.pending_steps == 0 and buffer.refused_commands == 1


def test_out_of_range_velocities_are_rescaled_like_droid_and_warned(clock):
    buffer = _buffer(clock, chunk_steps=1)
    result = buffer.add_velocity(np.array([2.0, -1.0, 0, 0, 0, 0, 0]))
    assert result.accepted_steps == 1 and 'rescaled' in result.warnings[0]
    assert np.allclose(buffer.pop_chunk().velocities[0, :2], [1.0, -0.5])


def test_rad_per_s_units_are_converted(clock):
    buffer = _buffer(clock, chunk_steps=1, velocity_units='rad_s')
    buffer.add_velocity(np.full(7, 1.5))  # 1.5 rad/s = 0.5 DROID units
    assert np.allclose(buffer.pop_chunk().velocities, 0.5)


def test_gripper_and_chunk_validation(clock):
    buffer = _buffer(clock)
    assert buffer.add_gripper([1.5]).warnings[0].endswith('clipped to [0, 1]')
    assert 'NaN' not in buffer.add_gripper([np.nan]).warnings[0]
    assert buffer.add_gripper([0.1, 0.2]).warnings[0].startswith('gripper command must')
    assert 'longer than 15' in buffer.add_chunk(np.zeros((16, 7))).warnings[0]
    assert 'gripper values' in buffer.add_chunk(np.zeros((3, 7)), np.zeros(2)).warnings[0]
    assert buffer.add_action(np.zeros(7)).warnings[0] == 'action must have 8 values, got 7'
    assert buffer.pending_steps == 0


def test_clear_reports_what_was_discarded(clock):
    buffer = _buffer(clock, chunk_steps=3)
    for _ in range(4):
        buffer.add_velocity(np.zeros(7))
    assert buffer.clear() == 4 and buffer.pending_steps == 0 and buffer.pop_chunk() is None


@pytest.mark.parametrize('kwargs', [
    {'chunk_steps': 0}, {'timeout_s': 0}, {'max_queued_steps': 3},
    {'velocity_units': 'deg_s'}, {'initial_gripper': 2.0},
])
def test_bad_configs_are_refused(kwargs):
    with pytest.raises(ValueError):
        CommandBufferConfig(**kwargs)
