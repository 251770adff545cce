"""Fixtures of the training tests: the frame cache of the tiny simulator dataset."""

import pytest
import torch

from ctrl_world_ros.data.episode_frames import find_episodes
from ctrl_world_ros.data.frame_cache import build_frame_cache
from ctrl_world_ros.model.config import get_config


@pytest.fixture(autouse=True, scope='module')
def _one_thread():
    """Tiny models: one torch thread is fastest and steady on a busy machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope='session')
def tiny_frames(sim_dataset, tmp_path_factory):
    """Return the frame cache of ``sim_dataset`` at the tiny model's view size."""
    config = get_config('tiny')
    return build_frame_cache(find_episodes([sim_dataset]), tmp_path_factory.mktemp('frames'),
                             config.view_height, config.view_width, progress=False)
