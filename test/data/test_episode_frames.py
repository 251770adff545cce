"""Episode readers: MCAP episodes and the DROID layout give the same frame structure."""

import numpy as np
import pytest

from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.data.episode_frames import (
    find_episodes, read_droid_episode, read_episode, resize_views)
from ctrl_world_ros.robot.description import finger_to_gripper


def test_mcap_episode_frames_follow_the_recording(sim_dataset):
    path = sorted(sim_dataset.glob('*.mcap'))[0]
    frames = read_episode(path, 16, 24)
    with EpisodeReader(path) as reader:
        wrist = reader.images(T.WRIST_IMAGE).frames
        joints = reader.joint_states(T.JOINT_STATES, num_joints=8).positions
        actions = [m.message.data for m in reader.messages(T.ACTION)]
        metadata = reader.metadata
    assert frames.images.shape == (len(range(0, len(wrist), 3)), 3, 16, 24, 3)
    assert frames.steps.tolist() == list(range(0, len(wrist), 3))
    np.testing.assert_array_equal(frames.images[:, 2], resize_views(wrist[::3], 16, 24))
    np.testing.assert_allclose(frames.poses[:, 6], np.clip(
        finger_to_gripper(joints[::3, 7]), 0, 1))
    assert frames.actions.shape == (len(actions), 8)
    assert frames.instruction == metadata.instruction
    assert frames.split == metadata.extra['split']


def test_find_episodes_expands_folders_and_refuses_empty_ones(sim_dataset, tmp_path):
    assert len(find_episodes([sim_dataset])) == 4
    with pytest.raises(FileNotFoundError, match='no episodes'):
        find_episodes([tmp_path])
    with pytest.raises(FileNotFoundError):
        find_episodes([tmp_path / 'missing'])
    with pytest.raises(ValueError, match='not an episode'):
        (tmp_path / 'notes.txt').write_text('x')
        read_episode(tmp_path / 'notes.txt', 16, 24)


@pytest.mark.shared_data
def test_droid_layout_episode(droid_dir):
    annotation = sorted((droid_dir / 'droid_subset' / 'annotation' / 'val').glob('*.json'))[0]
    frames = read_droid_episode(annotation, 64, 96)
    assert frames.images.shape[1:] == (3, 64, 96, 3)
    assert frames.split == 'val'
    assert frames.actions.shape[1] == 8
    assert np.all((frames.poses[:, 6] >= 0) & (frames.poses[:, 6] <= 1))
    assert np.all(np.diff(frames.steps) == 3)
    assert frames.images.std() > 10  # real pictures, not blank frames
