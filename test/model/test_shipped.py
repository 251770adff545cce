"""The model shipped in the package: present, small, documented, and what 'default' loads."""

from dataclasses import asdict

import pytest

from ctrl_world_ros.model.checkpoint import load_checkpoint, read_metadata
from ctrl_world_ros.model.shipped import MODEL_CARD, shipped_checkpoint, SIM_START
from ctrl_world_ros.ros.world_model_setup import load_world_model, SetupError
from ctrl_world_ros.training.recipes import get_recipe

MAX_BYTES = 50 * 1024 * 1024


def test_the_default_model_ships_small_with_a_model_card():
    folder = shipped_checkpoint('default')
    assert folder is not None, 'ctrl_world_ros/model/assets/default is missing'
    size = sum(path.stat().st_size for path in folder.iterdir())
    assert size < MAX_BYTES
    card = (folder / MODEL_CARD).read_text()
    for fact in ('ctrl-world train --recipe default', 'ctrl-world sim generate', 'PSNR'):
        assert fact in card
    metadata = read_metadata(folder)['user']
    assert metadata['recipe'] == 'default' and metadata['step'] == metadata[
        'train_config']['steps']
    recipe = asdict(get_recipe('default').train)
    trained = {key: metadata['train_config'].get(key, 0) for key in recipe}
    assert trained == {**recipe, 'history_indices': list(recipe['history_indices'])}, (
        'the shipped model was not trained with the default recipe')
    model = load_checkpoint(folder)
    assert model.config.name == 'default'
    assert shipped_checkpoint('tiny') is None
    assert SIM_START.is_file()


def test_default_loads_the_trained_model_and_random_is_explicit():
    loaded = load_world_model('default')
    assert not loaded.random_weights and loaded.checkpoint_hash
    assert loaded.source == str(shipped_checkpoint('default'))
    random = load_world_model('random:default')
    assert random.random_weights and random.name == 'default'
    with pytest.raises(SetupError, match='unknown model config'):
        load_world_model('random:nope')
