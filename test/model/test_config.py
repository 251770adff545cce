"""World model configs: registry, validation, JSON round trips."""

import dataclasses
import json

import pytest

from ctrl_world_ros.model.config import (
    config_names, get_config, TextConfig, UNetConfig, VAEConfig, WorldModelConfig)
from ctrl_world_ros.model.droid_stats import DROID_POSE_P01, DROID_POSE_P99


@pytest.mark.parametrize('name', config_names())
def test_json_and_dict_round_trip_exactly(name):
    config = get_config(name)
    assert WorldModelConfig.from_json(config.to_json()) == config
    assert WorldModelConfig.from_dict(config.to_dict()) == config
    assert WorldModelConfig.from_json(config.to_json(indent=None)).to_json() == config.to_json()
    # The dict is plain JSON data (lists, not tuples).
    assert json.loads(json.dumps(config.to_dict())) == config.to_dict()


def test_registry_names_and_typo_hint():
    assert set(config_names()) == {'svd', 'latent_default', 'tiny',
                                   'latent_default_no_memory', 'latent_default_chunk_token',
                                   'latent_default_single_view'}
    with pytest.raises(ValueError, match="did you mean 'latent_default'"):
        get_config('latent_defualt')
    with pytest.raises(ValueError, match='unknown world model config'):
        get_config('zzzzzz')


def test_ablations_change_one_thing_of_default():
    default = get_config('latent_default').to_dict()
    for name, field, value in (('latent_default_no_memory', 'num_history', 1),
                               ('latent_default_chunk_token', 'frame_conditioning', False),
                               ('latent_default_single_view', 'num_views', 1)):
        ablation = get_config(name).to_dict()
        changed = {key for key in default if default[key] != ablation[key]}
        assert changed == {'name', field} and ablation[field] == value


def test_svd_config_matches_the_reference_sizes():
    config = get_config('svd')
    assert (config.view_height, config.view_width) == (192, 320)
    assert (config.latent_height, config.latent_width, config.stacked_latent_height) == (
        24, 40, 72)
    assert config.unet == dataclasses.replace(UNetConfig(), sample_size=96)
    assert config.unet.in_channels == 8 and config.frame_token_dim == 1024
    assert config.vae.kind == 'svd_temporal' and config.vae.scaling_factor == 0.18215
    assert config.vae.block_out_channels == (128, 256, 512, 512)
    assert (config.num_history, config.num_future, config.num_views) == (6, 5, 3)
    assert config.pose_hidden == 1024
    assert (config.fps, config.motion_bucket_id) == (7, 127)
    assert config.history_condition_zero is False
    assert config.pose_low == DROID_POSE_P01 and config.pose_high == DROID_POSE_P99


def test_text_disabled_serialises_as_null_and_false():
    data = json.loads(get_config('latent_default').to_json())
    assert data['text'] == {'encoder_path': None, 'embedding_dim': 512, 'enabled': False}
    enabled = TextConfig(encoder_path='some/clip')
    assert enabled.enabled and enabled.to_dict()['enabled'] is True
    with pytest.raises(ValueError, match='enabled'):
        TextConfig.from_dict({'encoder_path': None, 'enabled': True})


def test_lists_become_tuples_and_configs_are_frozen():
    unet = UNetConfig.from_dict(UNetConfig().to_dict())
    assert isinstance(unet.block_out_channels, tuple)
    assert UNetConfig(num_attention_heads=4, block_out_channels=(64, 64, 64, 64)
                      ).num_attention_heads == (4, 4, 4, 4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        unet.in_channels = 3


@pytest.mark.parametrize('kwargs, quoted', [
    ({'block_out_channels': (320, 640, 1280, 1000)}, '1000'),
    ({'projection_class_embeddings_input_dim': 700}, '700'),
    ({'down_block_types': ('Nope',) * 4}, 'Nope'),
    ({'num_attention_heads': (5, 10, 20)}, '(5, 10, 20)'),
    ({'layers_per_block': 0}, '0'),
])
def test_unet_config_rejects_bad_values(kwargs, quoted):
    with pytest.raises(ValueError, match=quoted.replace('(', r'\(').replace(')', r'\)')):
        UNetConfig(**kwargs)


def test_vae_config_rejects_bad_values():
    with pytest.raises(ValueError, match="'bogus'"):
        VAEConfig(kind='bogus')
    with pytest.raises(ValueError, match='16'):
        VAEConfig(kind='svd_temporal', norm_num_groups=16, block_out_channels=(16, 32))
    with pytest.raises(ValueError, match='-1.0'):
        VAEConfig(scaling_factor=-1.0)


def test_world_model_config_cross_checks():
    base = get_config('tiny')
    with pytest.raises(ValueError, match='in_channels'):
        dataclasses.replace(base, unet=dataclasses.replace(base.unet, in_channels=4))
    with pytest.raises(ValueError, match='17'):
        dataclasses.replace(base, view_height=17)
    with pytest.raises(ValueError, match='1.5'):
        dataclasses.replace(base, condition_dropout=1.5)
    with pytest.raises(ValueError, match='pose_low'):
        dataclasses.replace(base, pose_low=(0.0,) * 6)
    with pytest.raises(ValueError, match='unknown WorldModelConfig keys'):
        WorldModelConfig.from_dict({**base.to_dict(), 'typo_field': 1})
    with pytest.raises(ValueError, match='num_views'):
        dataclasses.replace(base, num_views=0)


def test_derived_sizes_of_the_small_configs():
    for name in ('latent_default', 'tiny'):
        config = get_config(name)
        assert config.unet.in_channels == 2 * config.latent_channels
        assert config.view_height == config.latent_height * config.vae.downsample_factor
        assert config.num_frames == config.num_history + config.num_future
        assert config.text.enabled is False
    default = get_config('latent_default')
    assert (default.num_history, default.num_future, default.num_views) == (6, 5, 3)
