import json

import cv2
import numpy as np
import pytest

from ctrl_world_ros.bag import topics
from ctrl_world_ros.bag.episode_writer import EpisodeWriter
from ctrl_world_ros.robot.description import gripper_to_finger, RobotDescription
from ctrl_world_ros.rollout.initial_observation import (
    from_droid_episode, from_episode_bag, from_image_files, InitialObservation)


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


def _image_message(view: np.ndarray, stamp_ns: int) -> dict:
    height, width = view.shape[:2]
    return {'header': {'stamp': {'sec': stamp_ns // 10**9, 'nanosec': stamp_ns % 10**9},
                       'frame_id': 'camera'},
            'height': height, 'width': width, 'encoding': 'rgb8', 'is_bigendian': 0,
            'step': width * 3, 'data': view.tobytes()}


def test_episode_bag_gives_its_first_frame_joints_and_instruction(tmp_path):
    views = _views()
    joints = np.arange(7) * 0.1
    names = [*RobotDescription().joint_names, RobotDescription().gripper_joint_name]
    path = tmp_path / 'episode.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_default_topics()
        writer.write(topics.INSTRUCTION, {'data': 'stack the blocks'}, 0)
        for step in range(2):
            stamp = step * 66_666_667
            for topic, view in zip(topics.IMAGE_TOPICS, views):
                writer.write(topic, _image_message(view if step == 0 else 255 - view, stamp),
                             stamp)
            writer.write(topics.JOINT_STATES, {
                'header': {'stamp': {'sec': 0, 'nanosec': stamp}, 'frame_id': ''},
                'name': names, 'position': [*(joints + step), float(gripper_to_finger(0.75))],
                'velocity': [0.0] * 8, 'effort': []}, stamp)
    observation = from_episode_bag(path)
    assert np.array_equal(observation.images, views)
    assert np.allclose(observation.joint_position, joints)
    assert observation.gripper_position == pytest.approx(0.75)
    assert observation.instruction == 'stack the blocks'
    with pytest.raises(ValueError, match='no topics'):
        from_episode_bag(path, image_topics=('/missing/image',))


def test_episode_bag_without_an_instruction_message_starts_without_one(tmp_path):
    path = tmp_path / 'episode.mcap'
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        writer.register_default_topics()  # /droid/instruction exists, but stays empty
        for topic, view in zip(topics.IMAGE_TOPICS, _views()):
            writer.write(topic, _image_message(view, 0), 0)
        writer.write(topics.JOINT_STATES, {'header': {'stamp': {'sec': 0, 'nanosec': 0}},
                                           'name': [], 'position': [0.1] * 7,
                                           'velocity': [], 'effort': []}, 0)
    observation = from_episode_bag(path)
    assert observation.instruction == '' and np.allclose(observation.joint_position, 0.1)


@pytest.mark.shared_data
def test_droid_train_files_without_a_joints_field_use_the_15hz_state(droid_dir):
    annotation = droid_dir / 'droid_subset' / 'annotation' / 'train' / '0.json'
    data = json.loads(annotation.read_text())
    assert 'joints' not in data
    observation = from_droid_episode(annotation, frame=4)
    assert np.allclose(observation.joint_position,
                       data['observation.state.joint_position'][12])
