"""Fixtures shared by the whole suite."""

import os
from pathlib import Path

import pytest

from ctrl_world_ros.sim.dataset import DatasetConfig, generate_dataset

REPO_ROOT = Path(__file__).resolve().parents[1]


def droid_samples_dir() -> Path:
    """Return the real DROID samples folder (``../shared/droid`` beside the repository).

    ``CTRL_WORLD_DROID_DIR`` overrides the location.
    """
    override = os.environ.get('CTRL_WORLD_DROID_DIR')
    return Path(override) if override else REPO_ROOT.parent / 'shared' / 'droid'


@pytest.fixture(scope='session')
def droid_dir() -> Path:
    """Real DROID samples; skips the test when they are absent (a user's machine)."""
    path = droid_samples_dir()
    if not (path / 'droid_subset' / 'annotation').is_dir():
        pytest.skip(f'real DROID samples not found at {path} (they live in ../shared/droid '
                    'on the development machines; set CTRL_WORLD_DROID_DIR to use a copy)')
    return path


@pytest.fixture(scope='session')
def droid_train_episodes(droid_dir):
    """Annotation files of the 7 DROID train episodes."""
    return sorted((droid_dir / 'droid_subset' / 'annotation' / 'train').glob('*.json'))


@pytest.fixture(scope='session')
def droid_val_episodes(droid_dir):
    """Annotation files of the 2 DROID validation episodes."""
    return sorted((droid_dir / 'droid_subset' / 'annotation' / 'val').glob('*.json'))


@pytest.fixture
def ros_env(tmp_path) -> dict:
    """Environment for rclpy subprocesses: loopback-only discovery on this run's domain.

    The domain comes from ``ROS_DOMAIN_ID`` (``make test`` and ``.ci/run`` set one per
    run); without it a domain is derived from the process id.
    """
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 90 + 10))
    env['ROS_LOG_DIR'] = str(tmp_path / 'ros_log')
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture(scope='session')
def sim_dataset(tmp_path_factory):
    """Four short simulator episodes (one in the val split) at 24x40."""
    out = tmp_path_factory.mktemp('sim_dataset')
    generate_dataset(DatasetConfig(episodes=4, seed=0, image_height=24, image_width=40,
                                   max_steps=45, validation_fraction=0.3), out,
                     progress=False)
    return out
