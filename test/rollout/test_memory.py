import numpy as np
import pytest
import torch

from ctrl_world_ros.rollout.memory import FrameMemory, MemoryEntry


def _entry(step: int) -> MemoryEntry:
    return MemoryEntry(latent=torch.full((4, 6, 4), float(step)),
                       pose=np.full(7, float(step)), step=step)


def test_first_frame_stays_pinned_when_old_frames_are_evicted():
    memory = FrameMemory(capacity=4)
    for step in range(10):
        memory.append(_entry(step))
    assert len(memory) == 4
    assert [entry.step for entry in memory.entries()] == [0, 7, 8, 9]
    assert memory.first.step == 0 and memory.latest.step == 9
    assert memory.poses().shape == (4, 7)


def test_empty_memory_and_time_order_are_enforced():
    memory = FrameMemory(capacity=3)
    with pytest.raises(LookupError, match='reset'):
        memory.latest
    memory.append(_entry(5))
    with pytest.raises(ValueError, match='older'):
        memory.append(_entry(4))
    memory.clear()
    assert len(memory) == 0


def test_capacity_must_hold_first_and_latest():
    with pytest.raises(ValueError, match='capacity'):
        FrameMemory(capacity=1)
