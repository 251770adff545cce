import json

import cv2
import numpy as np
import pytest

from ctrl_world_ros.rollout.initial_observation import (
    from_droid_episode, from_image_files, InitialObservation)


def _views(count=3, height=48, width=80) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (count, height, width, 3), dtype=np.uint8)


def test_arrays_are_validated():
    observation = InitialObservation(_views(), np.zeros(7), 0.5)
    assert observation.num_views == 3
    with pytest.raises(ValueError, match='uint8'):
        InitialObservation(_views().astype(np.float32), np.zeros(7), 0.0)
    with pytest.raises(ValueError, match='7 finite'):
        InitialObservation(_views(), np.full(7, np.nan), 0.0)
    with pytest.raises(ValueError, match=r'\[0, 1\]'):
        InitialObservation(_views(), np.zeros(7), 1.5)


def test_resize_keeps_everything_else():
    observation = InitialObservation(_views(), np.arange(7.0), 0.25, 'pick').resized(24, 40)
    assert observation.images.shape == (3, 24, 40, 3)
    assert observation.instruction == 'pick' and observation.gripper_position == 0.25


def test_image_files_round_trip_as_rgb(tmp_path):
    views = _views()
    paths = []
    for index, view in enumerate(views):
        path = tmp_path / f'{index}.png'
        cv2.imwrite(str(path), cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
        paths.append(path)
    observation = from_image_files(paths, np.zeros(7), 0.0)
    assert np.array_equal(observation.images, views)
    with pytest.raises(FileNotFoundError):
        from_image_files([tmp_path / 'missing.png'], np.zeros(7), 0.0)


@pytest.mark.shared_data
def test_droid_episode_frame_matches_its_recorded_joints(droid_dir):
    annotation = droid_dir / 'droid_subset' / 'annotation' / 'val' / '199.json'
    observation = from_droid_episode(annotation, frame=2)
    assert observation.images.shape == (3, 192, 320, 3)
    joints = json.loads(annotation.read_text())['joints'][2]
    assert np.allclose(observation.joint_position, joints[:7])
    with pytest.raises(ValueError, match='outside'):
        from_droid_episode(annotation, frame=10_000)


@pytest.mark.shared_data
def test_droid_new_setup_clips_work_too(droid_dir):
    annotation = droid_dir / 'droid_new_setup' / 'annotation' / 'val' / '0001.json'
    observation = from_droid_episode(annotation)
    assert observation.num_views == 3 and observation.instruction
