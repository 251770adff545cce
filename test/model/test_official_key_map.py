"""The official Ctrl-World checkpoint's keys mapped onto our svd model, on the meta device."""

import pytest
import torch
from torch import nn
import transformers

from ctrl_world_ros.model.config import get_config
from ctrl_world_ros.model.official_key_map import (
    IMAGE_ENCODER_REASON,
    map_official_state_dict,
    official_state_dict_spec,
    POSITION_IDS_REASON,
    ShapeMismatch,
    TEXT_ENCODER_FOLDER,
)
from ctrl_world_ros.model.pose_encoder import ClipTextEmbedder
from ctrl_world_ros.model.world_model import CtrlWorldModel


@pytest.fixture(scope='module')
def official_spec():
    return official_state_dict_spec()


@pytest.fixture(scope='module')
def svd_plan(official_spec):
    return map_official_state_dict(official_spec)


def test_official_spec_matches_public_facts(official_spec):
    components = {key.split('.', 1)[0] for key in official_spec}
    assert components == {'unet', 'vae', 'image_encoder', 'text_encoder', 'action_encoder'}
    assert official_spec['unet.conv_in.weight'] == (320, 8, 3, 3)
    assert official_spec['vae.encoder.conv_in.weight'] == (128, 3, 3, 3)
    assert official_spec['image_encoder.visual_projection.weight'] == (1024, 1280)
    assert official_spec['image_encoder.vision_model.embeddings.patch_embedding.weight'] == (
        1280, 3, 14, 14)
    assert official_spec['text_encoder.text_projection.weight'] == (512, 512)
    assert official_spec['action_encoder.action_encode.0.weight'] == (1024, 7)
    assert official_spec['action_encoder.action_encode.4.weight'] == (1024, 1024)
    # 2.32 B float32 parameters: the 8.7 GB (GiB) of the released file.
    numel = sum(torch.Size(shape).numel() for shape in official_spec.values())
    assert 8.5 < numel * 4 / 2 ** 30 < 8.8
    assert not any(key.startswith('text_encoder.') for key in official_state_dict_spec(False))


def test_every_official_key_is_accounted_for(official_spec, svd_plan):
    assert svd_plan.complete, svd_plan.problems()
    assert svd_plan.problems() == []
    accounted = ([key for key, _ in svd_plan.mapped + svd_plan.text_encoder]
                 + [key for key, _ in svd_plan.ignored])
    assert sorted(accounted) == sorted(official_spec)
    assert {key for key, _ in svd_plan.ignored} == {
        key for key in official_spec if key.startswith('image_encoder.')}
    assert set(svd_plan.ignored_by_reason()) == {IMAGE_ENCODER_REASON}
    assert len(svd_plan.text_encoder) == sum(k.startswith('text_encoder.') for k in official_spec)
    assert all(official == ours for official, ours in svd_plan.mapped)
    summary = svd_plan.summary()
    assert summary['official_accounted_fraction'] == 1.0
    assert summary['model_filled_fraction'] == 1.0
    assert summary['official_keys'] == len(official_spec)


def test_every_svd_model_key_is_filled_with_the_right_shape(official_spec, svd_plan):
    with torch.device('meta'):
        ours = CtrlWorldModel(get_config('svd')).state_dict()
    targets = dict(svd_plan.mapped)
    assert sorted(targets.values()) == sorted(ours)
    for official, mine in targets.items():
        assert official_spec[official] == tuple(ours[mine].shape), official
    with torch.device('meta'):
        text = transformers.CLIPTextModelWithProjection(transformers.CLIPTextConfig())
    text_state = text.state_dict()
    for official, key in svd_plan.text_encoder:
        assert official_spec[official] == tuple(text_state[key].shape)


def test_text_embedder_keeps_no_weights_so_text_keys_go_to_a_clip_folder(svd_plan):
    # If the text embedder ever becomes an nn.Module, the mapping must send the
    # text_encoder keys into the model instead.
    assert not issubclass(ClipTextEmbedder, nn.Module)
    assert all(ours.startswith(('text_model.', 'text_projection.'))
               for _, ours in svd_plan.text_encoder)


def test_broken_spec_is_reported_precisely(official_spec):
    broken = dict(official_spec)
    broken['unet.conv_in.weights'] = broken.pop('unet.conv_in.weight')
    broken['action_encoder.action_encode.0.weight'] = (1024, 8)
    broken['text_encoder.text_projection.weight'] = (256, 512)
    del broken['text_encoder.text_model.final_layer_norm.bias']
    broken['optimizer.step'] = ()
    broken['vae.extra.weight'] = (3,)
    broken['text_encoder.text_model.embeddings.position_ids'] = (1, 77)
    plan = map_official_state_dict(broken)
    assert not plan.complete
    assert dict(plan.unmatched).keys() == {'unet.conv_in.weights', 'optimizer.step',
                                           'vae.extra.weight'}
    assert 'unknown component' in dict(plan.unmatched)['optimizer.step']
    assert plan.missing == ('unet.conv_in.weight',)
    assert plan.text_missing == ('text_model.final_layer_norm.bias',)
    assert set(plan.mismatches) == {
        ShapeMismatch('action_encoder.action_encode.0.weight',
                      'action_encoder.action_encode.0.weight', 'model', (1024, 8), (1024, 7)),
        ShapeMismatch('text_encoder.text_projection.weight', 'text_projection.weight',
                      TEXT_ENCODER_FOLDER, (256, 512), (512, 512)),
    }
    assert plan.ignored_by_reason()[POSITION_IDS_REASON] == 1
    problems = '\n'.join(plan.problems())
    assert "'unet.conv_in.weights'" in problems
    assert "did you mean 'unet.conv_in.weight'" in problems
    assert len(plan.problems()) == 3 + 2 + 1 + 1
    summary = plan.summary()
    assert (summary['unmatched'], summary['shape_mismatches'], summary['model_keys_missing'],
            summary['text_encoder_keys_missing']) == (3, 2, 1, 1)


def test_wrapper_prefix_is_stripped(official_spec):
    wrapped = {'module.' + key: shape for key, shape in official_spec.items()}
    plan = map_official_state_dict(wrapped)
    assert plan.complete and plan.prefix == 'module.'
    assert all(official == 'module.' + ours for official, ours in plan.mapped)
