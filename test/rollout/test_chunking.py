import numpy as np
import pytest

from ctrl_world_ros.rollout.chunking import ChunkConfig, frame_schedule, pad_chunk


def test_default_layout_predicts_five_new_frames_at_5_hz():
    assert ChunkConfig().future_frame_steps().tolist() == [3, 6, 9, 12, 15]
    official = ChunkConfig(future_includes_current=True)
    assert official.future_frame_steps().tolist() == [0, 3, 6, 9, 12]


def test_short_chunks_are_padded_with_hold_commands():
    velocities = np.ones((4, 7)) * 0.5
    padded = pad_chunk(velocities, np.array([0.0, 0.2, 0.4, 0.6]), ChunkConfig())
    assert padded.num_valid == 4
    assert padded.velocities.shape == (15, 7)
    assert np.all(padded.velocities[4:] == 0) and np.all(padded.velocities[:4] == 0.5)
    assert np.all(padded.gripper[4:] == 0.6)


@pytest.mark.parametrize('count', [0, 16])
def test_chunk_lengths_outside_1_to_15_are_refused(count):
    with pytest.raises(ValueError, match='1 to 15'):
        pad_chunk(np.zeros((count, 7)), np.zeros(count), ChunkConfig())


def test_nan_and_wrong_shapes_are_refused():
    with pytest.raises(ValueError, match='NaN'):
        pad_chunk(np.full((3, 7), np.nan), np.zeros(3), ChunkConfig())
    with pytest.raises(ValueError, match=r'\[N, 7\]'):
        pad_chunk(np.zeros((3, 6)), np.zeros(3), ChunkConfig())
    with pytest.raises(ValueError, match='gripper'):
        pad_chunk(np.zeros((3, 7)), np.zeros(2), ChunkConfig())


def test_hold_schedule_shows_the_latest_frame_at_or_before_each_step():
    lower, upper, weight = frame_schedule(ChunkConfig(frame_fill='hold'), 15)
    assert lower.tolist() == [0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 5]
    assert np.all(weight == 0) and np.all(upper == lower)


def test_interpolate_schedule_blends_neighbouring_frames():
    lower, upper, weight = frame_schedule(ChunkConfig(frame_fill='interpolate'), 6)
    assert lower.tolist() == [0, 0, 1, 1, 1, 2]
    assert upper.tolist() == [1, 1, 2, 2, 2, 3]
    assert np.allclose(weight, [1 / 3, 2 / 3, 0, 1 / 3, 2 / 3, 0])


def test_official_layout_holds_the_last_frame_after_step_12():
    config = ChunkConfig(future_includes_current=True, frame_fill='interpolate')
    lower, upper, weight = frame_schedule(config, 15)
    assert lower[-3:].tolist() == [4, 4, 4] and np.all(weight[-3:] == 0)


def test_layouts_that_do_not_fit_the_chunk_are_refused():
    with pytest.raises(ValueError, match='do not fit'):
        ChunkConfig(num_future=6)
    with pytest.raises(ValueError, match='frame_fill'):
        ChunkConfig(frame_fill='blend')
