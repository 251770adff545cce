import numpy as np
import pytest
import torch

from ctrl_world_ros.rollout.history import HistoryConfig, pose_distance, select_history
from ctrl_world_ros.rollout.memory import FrameMemory, MemoryEntry


def _memory(poses) -> FrameMemory:
    memory = FrameMemory(capacity=64)
    for step, pose in enumerate(poses):
        memory.append(MemoryEntry(latent=torch.zeros(1), pose=np.asarray(pose, float),
                                  step=step))
    return memory


def _line(count: int) -> list:
    """Poses moving 1 cm per frame along x."""
    return [[0.01 * i, 0, 0, 0, 0, 0, 0] for i in range(count)]


def test_stride_mode_uses_fixed_indices_and_pads_with_the_first_frame():
    config = HistoryConfig(mode='stride', indices=(0, -8, -4, -1))
    chosen = select_history(_memory(_line(20)), config, np.zeros((5, 7)))
    assert [entry.step for entry in chosen] == [0, 12, 16, 19]
    early = select_history(_memory(_line(3)), config, np.zeros((5, 7)))
    assert [entry.step for entry in early] == [0, 0, 0, 2]


def test_pose_mode_retrieves_nearest_frames_keeps_latest_and_time_order():
    poses = _line(30)  # the arm went out along x, then we query near the start
    config = HistoryConfig(mode='pose', indices=(0,) * 4)
    query = np.array([[0.035, 0, 0, 0, 0, 0, 0]])
    chosen = select_history(_memory(poses), config, query)
    steps = [entry.step for entry in chosen]
    assert steps[-1] == 29
    assert steps[:-1] == [3, 4, 5]  # nearest to x = 3.5 cm, in time order
    assert steps == sorted(steps)


def test_pose_mode_pads_short_memories_with_the_first_frame():
    config = HistoryConfig(mode='pose', indices=(0,) * 6)
    chosen = select_history(_memory(_line(3)), config, np.zeros((5, 7)))
    assert [entry.step for entry in chosen] == [0, 0, 0, 0, 1, 2]


def test_the_two_modes_choose_differently():
    memory = _memory(_line(30))
    query = np.array([[0.0, 0, 0, 0, 0, 0, 0]])
    stride = select_history(memory, HistoryConfig(mode='stride', indices=(-4, -3, -2, -1)),
                            query)
    pose = select_history(memory, HistoryConfig(mode='pose', indices=(0,) * 4), query)
    assert [e.step for e in stride] != [e.step for e in pose]


def test_rotation_distance_wraps_around_pi():
    a = np.array([[0, 0, 0, np.pi - 0.01, 0, 0, 0]])
    b = np.array([[0, 0, 0, -np.pi + 0.01, 0, 0, 0]])
    assert pose_distance(a, b, rotation_weight=1.0, gripper_weight=0.0)[0] == pytest.approx(
        0.02, abs=1e-9)


@pytest.mark.parametrize('kwargs, message', [
    ({'mode': 'nearest'}, 'history mode'),
    ({'indices': ()}, 'at least one'),
    ({'indices': (0, 3)}, 'negative'),
    ({'rotation_weight': -1.0}, 'weights'),
])
def test_bad_history_configs_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        HistoryConfig(**kwargs)


def test_empty_memory_is_refused():
    with pytest.raises(LookupError):
        select_history(FrameMemory(capacity=4), HistoryConfig(), np.zeros((5, 7)))
