"""The models shipped in the package: present, small, documented, and what names load."""

import json

import pytest

from ctrl_world_ros.model.checkpoint import load_checkpoint
from ctrl_world_ros.model.composite.checkpoint import load_composite
from ctrl_world_ros.model.composite.config import get_composite_config
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.shipped import MODEL_CARD, shipped_checkpoint, SIM_START
from ctrl_world_ros.model.world_model import CtrlWorldModel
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
    metadata = json.loads((folder / 'metadata.json').read_text())
    recipe = get_recipe('default')
    assert metadata['recipe'] == 'default' and metadata['step'] == recipe.train.steps, (
        'the shipped model was not trained with the default recipe')
    model = load_composite(folder)
    assert isinstance(model, CompositeWorldModel) and model.config.name == 'default'
    assert model.config == get_composite_config('default'), (
        'the shipped config.json is not the registered default config')
    assert shipped_checkpoint('tiny') is None
    assert SIM_START.is_file()


def test_the_earlier_latent_model_ships_under_its_own_name():
    folder = shipped_checkpoint('latent_default')
    assert folder is not None
    model = load_checkpoint(folder)
    assert isinstance(model, CtrlWorldModel) and model.config.name == 'latent_default'


def test_default_loads_the_trained_model_and_random_is_explicit():
    loaded = load_world_model('default')
    assert not loaded.random_weights and loaded.checkpoint_hash
    assert loaded.source == str(shipped_checkpoint('default'))
    assert isinstance(loaded.model, CompositeWorldModel)
    random = load_world_model('random:default')
    assert random.random_weights and random.name == 'default'
    latent = load_world_model('random:latent_default')
    assert isinstance(latent.model, CtrlWorldModel)
    with pytest.raises(SetupError, match='unknown model config'):
        load_world_model('random:nope')
