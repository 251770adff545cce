"""Training windows reproduce the frames the imagination engine feeds the model."""

import numpy as np
import pytest
import torch

from ctrl_world_ros.rollout.history import HistoryConfig, select_history
from ctrl_world_ros.rollout.memory import FrameMemory, MemoryEntry
from ctrl_world_ros.training.windows import history_frames, valid_currents, window_frames


@pytest.mark.parametrize('current', [0, 1, 3, 4, 15, 16, 40])
def test_history_matches_the_engine_stride_selection(current):
    config = HistoryConfig()
    memory = FrameMemory(capacity=512)
    for frame in range(current + 1):
        memory.append(MemoryEntry(latent=torch.zeros(1), pose=np.zeros(7), step=3 * frame))
    chosen = [entry.step // 3 for entry in select_history(memory, config, np.zeros((5, 7)))]
    assert history_frames(current, config.indices).tolist() == chosen


def test_window_layout_with_and_without_the_current_frame():
    indices = (0, -4, -1)
    assert window_frames(10, indices, 3, False).tolist() == [0, 7, 10, 11, 12, 13]
    assert window_frames(10, indices, 3, True).tolist() == [0, 7, 10, 10, 11, 12]


def test_valid_currents_leave_room_for_the_future():
    assert valid_currents(8, 5, False).tolist() == [0, 1, 2]
    assert valid_currents(8, 5, True).tolist() == [0, 1, 2, 3]
    assert valid_currents(4, 5, False).tolist() == []
