"""Block persistence: blocks kept in place, lost, moved or invented by a prediction."""

import numpy as np
import pytest

from ctrl_world_ros.data.episode_frames import find_episodes
from ctrl_world_ros.evaluation.persistence import (
    block_centroids, block_persistence, persistence_table, PersistenceConfig)
from ctrl_world_ros.evaluation.quality import load_clips


@pytest.fixture(scope='module')
def truth(sim_dataset):
    clips, _ = load_clips(find_episodes([sim_dataset])[:2], 64, 96, 4)
    assert len(clips) == 2
    return [clip.images[1:5] for clip in clips]  # [T=4, V=3, 64, 96, 3] each


def test_the_recording_keeps_every_block_and_a_blank_prediction_none(truth):
    centroids = block_centroids(truth[0][0, 0])
    assert any(value is not None for value in centroids.values())  # blocks in the scene
    exact = block_persistence(np.stack(truth), truth, segment_frames=2)
    assert exact['recall'] == 1.0 and exact['precision'] == 1.0 and exact['seen'] > 0
    assert exact['per_chunk'] == [1.0, 1.0]
    blank = np.full_like(np.stack(truth), 128)
    empty = block_persistence(blank, truth, segment_frames=2)
    assert empty['recall'] == 0.0 and empty['precision'] is None
    assert empty['seen'] == exact['seen']


def test_a_moved_block_is_lost_and_counts_against_precision(truth):
    moved = np.roll(np.stack(truth), 40, axis=4)  # every view shifted 40 of 96 pixels
    result = block_persistence(moved, truth, segment_frames=2)
    assert result['recall'] < 0.5 and result['precision'] < 0.5
    lenient = block_persistence(moved, truth, 2, PersistenceConfig(radius_fraction=1.0))
    assert lenient['recall'] > result['recall']


def test_a_single_view_prediction_is_scored_on_its_view_and_bad_settings_fail(truth):
    one_view = np.stack(truth)[:, :, :1]
    table = persistence_table({'single': one_view, 'vae': one_view}, truth, 2, skip=('vae',))
    assert set(table) == {'single'} and table['single']['recall'] == 1.0
    with pytest.raises(ValueError, match='do not split'):
        block_persistence(one_view, truth, 3)
    with pytest.raises(ValueError, match='radius_fraction'):
        PersistenceConfig(radius_fraction=0.0)
    with pytest.raises(ValueError, match='colour'):
        PersistenceConfig(colors=())
