"""Fixtures for the MCAP episode tests: deterministic small episodes written for real."""

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import pytest

from ctrl_world_ros.bag import EpisodeWriter
from ctrl_world_ros.bag import topics as T

STEP_NS = 66_666_667  # 15 Hz
START_NS = 1_700_000_000_000_000_000
ARM_JOINTS = tuple(f'fr3_joint{i}' for i in range(1, 8))
JOINT_NAMES = ARM_JOINTS + ('fr3_finger_joint',)


def frame(step: int, view: int, height: int = 24, width: int = 40) -> np.ndarray:
    """Return a deterministic [H, W, 3] uint8 RGB frame for a step and view."""
    y, x = np.mgrid[0:height, 0:width]
    base = (step * 7 + view * 50 + x + 2 * y) % 256
    return np.stack([base, (base + 85) % 256, (255 - base) % 256], axis=-1).astype(np.uint8)


def stamp(t_ns: int) -> Dict[str, int]:
    """Return a builtin_interfaces/Time dict."""
    return {'sec': t_ns // 1_000_000_000, 'nanosec': t_ns % 1_000_000_000}


def image_dict(t_ns: int, rgb: np.ndarray, encoding: str = 'rgb8', frame_id: str = 'cam',
               row_padding: int = 0) -> Dict:
    """Return a sensor_msgs/Image dict holding an RGB frame in ``encoding``."""
    if encoding == 'rgb8':
        pixels = rgb
    elif encoding == 'bgr8':
        pixels = rgb[:, :, ::-1]
    elif encoding == 'rgba8':
        pixels = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)
    elif encoding == 'bgra8':
        pixels = np.concatenate([rgb[:, :, ::-1], np.full(rgb.shape[:2] + (1,), 9, np.uint8)],
                                axis=-1)
    else:
        raise ValueError(encoding)
    height, width, channels = pixels.shape
    rows = pixels.reshape(height, width * channels)
    if row_padding:
        rows = np.concatenate([rows, np.full((height, row_padding), 77, np.uint8)], axis=1)
    return {'header': {'stamp': stamp(t_ns), 'frame_id': frame_id}, 'height': height,
            'width': width, 'encoding': encoding, 'is_bigendian': 0,
            'step': width * channels + row_padding, 'data': np.ascontiguousarray(rows)}


def joint_positions(step: int) -> np.ndarray:
    """Return the [8] joint positions of a step (7 arm joints + finger)."""
    return 0.01 * step + np.arange(8) * 0.1


def joint_velocities(step: int) -> np.ndarray:
    """Return the [8] joint velocities of a step."""
    return -0.5 + 0.001 * step + np.arange(8) * 0.01


def joint_state_dict(t_ns: int, step: int) -> Dict:
    """Return a sensor_msgs/JointState dict of a step."""
    return {'header': {'stamp': stamp(t_ns)}, 'name': list(JOINT_NAMES),
            'position': joint_positions(step), 'velocity': joint_velocities(step), 'effort': []}


@dataclass(frozen=True)
class WrittenEpisode:
    """An episode file written by ``write_episode`` and what it holds."""

    path: Path
    steps: int
    steps_per_chunk: int
    times_ns: Tuple[int, ...]
    counts: Dict[str, int]
    metadata: Dict


def write_episode(path: Path, steps: int = 30, steps_per_chunk: int = 15,
                  compression: str = 'zstd', outcome: str = None) -> WrittenEpisode:
    """Write an episode: 3 cameras, joint states, clock, one action and instruction."""
    metadata = {'model_name': 'tiny', 'checkpoint_hash': 'sha256:abc', 'seed': 7,
                'instruction': 'put the marker in the cup',
                'initial_observation': 'droid/val/episode_3', 'operator': 'pytest'}
    times: List[int] = []
    with EpisodeWriter(path, metadata, compression=compression) as writer:
        writer.register_default_topics()
        writer.write(T.INSTRUCTION, {'data': metadata['instruction']}, START_NS)
        for step in range(steps):
            t_ns = START_NS + step * STEP_NS
            times.append(t_ns)
            for view, topic in enumerate(T.IMAGE_TOPICS):
                writer.write(topic, image_dict(t_ns, frame(step, view)), t_ns)
            writer.write(T.JOINT_STATES, joint_state_dict(t_ns, step), t_ns)
            writer.write(T.CLOCK, {'clock': stamp(t_ns)}, t_ns)
            writer.write(T.ACTION, {'data': [0.1 * step] * 8}, t_ns)
            if (step + 1) % steps_per_chunk == 0:
                writer.flush_chunk()
        writer.close(outcome=outcome)
    counts = {T.INSTRUCTION: 1, T.JOINT_STATES: steps, T.CLOCK: steps, T.ACTION: steps}
    counts.update({topic: steps for topic in T.IMAGE_TOPICS})
    return WrittenEpisode(path=path, steps=steps, steps_per_chunk=steps_per_chunk,
                          times_ns=tuple(times), counts=counts, metadata=metadata)


@pytest.fixture
def episode(tmp_path) -> WrittenEpisode:
    """Write a closed 30-step recording (2 chunks of 15 steps)."""
    return write_episode(tmp_path / 'episode.mcap')


class Kit:
    """The helpers above, for tests (test modules cannot import conftest)."""

    STEP_NS = STEP_NS
    START_NS = START_NS
    ARM_JOINTS = ARM_JOINTS
    JOINT_NAMES = JOINT_NAMES
    frame = staticmethod(frame)
    stamp = staticmethod(stamp)
    image_dict = staticmethod(image_dict)
    joint_positions = staticmethod(joint_positions)
    joint_velocities = staticmethod(joint_velocities)
    joint_state_dict = staticmethod(joint_state_dict)
    write_episode = staticmethod(write_episode)


@pytest.fixture
def kit() -> type:
    """Return the episode-building helpers."""
    return Kit
