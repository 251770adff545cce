"""Import of the official Ctrl-World checkpoint: a tiny end-to-end import, the CLI.

The key coverage on the meta device is ``test_official_key_map.py``.
"""

import dataclasses
import fractions
import json
import os
import pickle
import subprocess
import sys

import pytest
import torch
import transformers

from ctrl_world_ros.cli import main as cli
from ctrl_world_ros.model import official_import
from ctrl_world_ros.model.checkpoint import load_checkpoint, read_metadata
from ctrl_world_ros.model.config import get_config
from ctrl_world_ros.model.official_import import check_svd_folder, import_official_checkpoint
from ctrl_world_ros.model.official_key_map import IMAGE_ENCODER_REASON, TEXT_ENCODER_FOLDER
from ctrl_world_ros.model.world_model import CtrlWorldModel

TEXT = ['pick up the cup']


def _clip_folder(folder):
    """Write a tiny CLIP folder (CLIPConfig + tokenizer); return its text config."""
    folder.mkdir()
    vocab = {'<|startoftext|>': 0, '<|endoftext|>': 1}
    for char in 'abcdefghijklmnopqrstuvwxyz':
        vocab[char] = len(vocab)
        vocab[char + '</w>'] = len(vocab)
    (folder / 'vocab.json').write_text(json.dumps(vocab))
    (folder / 'merges.txt').write_text('#version: 0.2\n')
    transformers.CLIPTokenizer(str(folder / 'vocab.json'), str(folder / 'merges.txt'),
                               model_max_length=16).save_pretrained(str(folder))
    text = {'vocab_size': len(vocab), 'hidden_size': 16, 'intermediate_size': 32,
            'num_hidden_layers': 1, 'num_attention_heads': 2, 'max_position_embeddings': 16,
            'projection_dim': 8, 'bos_token_id': 0, 'eos_token_id': 1, 'pad_token_id': 1}
    transformers.CLIPConfig(text_config=text, projection_dim=8).save_pretrained(str(folder))
    return transformers.CLIPTextConfig(**text)


@pytest.fixture(scope='module')
def tiny_release(tmp_path_factory):
    """Return a fake official checkpoint for the tiny config, its tensors and CLIP folder."""
    root = tmp_path_factory.mktemp('release')
    torch.manual_seed(0)
    model = CtrlWorldModel(get_config('tiny'))
    text_config = _clip_folder(root / 'clip')
    text_model = transformers.CLIPTextModelWithProjection(text_config).eval()
    official = {key: tensor.clone() for key, tensor in model.state_dict().items()}
    official.update({'text_encoder.' + key: tensor.clone()
                     for key, tensor in text_model.state_dict().items()})
    official['image_encoder.vision_model.embeddings.class_embedding'] = torch.randn(16)
    official['image_encoder.visual_projection.weight'] = torch.randn(8, 16)
    path = root / 'checkpoint-10.pt'
    torch.save(official, path)
    return {'root': root, 'path': path, 'official': official, 'clip': root / 'clip',
            'text_model': text_model}


def test_tiny_import_round_trips_every_tensor(tiny_release, tmp_path):
    out = import_official_checkpoint(tiny_release['path'], tmp_path / 'ckpt',
                                     clip_folder=tiny_release['clip'], dtype='float32',
                                     config='tiny')
    model = load_checkpoint(out)
    official = tiny_release['official']
    state = model.state_dict()
    assert set(state) == {key for key in official if key.split('.')[0] in (
        'unet', 'vae', 'action_encoder')}
    for key, tensor in state.items():
        assert torch.equal(tensor, official[key]), key
    assert model.config.text.enabled and model.config.text.embedding_dim == 8
    assert model.config.text.encoder_path == str((out / TEXT_ENCODER_FOLDER).resolve())
    tokenizer = transformers.AutoTokenizer.from_pretrained(str(tiny_release['clip']),
                                                           use_fast=False)
    inputs = tokenizer(TEXT, padding='max_length', truncation=True, return_tensors='pt')
    with torch.no_grad():
        expected = tiny_release['text_model'](**inputs).text_embeds
    torch.testing.assert_close(model.encode_text(TEXT), expected)
    info = read_metadata(out)['user']
    assert info['importer_version'] == 1 and info['dtype'] == 'float32'
    assert info['source']['file_name'] == 'checkpoint-10.pt'
    assert info['source']['size_bytes'] == tiny_release['path'].stat().st_size
    assert len(info['source']['sha256']) == 64
    assert info['coverage']['complete'] and info['coverage']['ignored'] == 2
    assert info['text_encoder'] == {'present': True, 'folder': TEXT_ENCODER_FOLDER,
                                    'tokenizer': True, 'projection_dim': 8, 'enabled': True}


def test_wrapped_bf16_import_without_clip_folder(tiny_release, tmp_path, monkeypatch):
    # Without a CLIP folder the text config is CLIP ViT-B/32's; stand the tiny one in.
    tiny_text = tiny_release['text_model'].config
    monkeypatch.setattr(official_import, '_text_config', lambda folder: tiny_text)
    path = tmp_path / 'wrapped.pt'
    torch.save({'module.' + key: value for key, value in tiny_release['official'].items()},
               path)
    out = import_official_checkpoint(path, tmp_path / 'ckpt', config='tiny')
    model = load_checkpoint(out)
    assert model.dtype == torch.bfloat16 and not model.config.text.enabled
    for key, tensor in model.state_dict().items():
        assert torch.equal(tensor, tiny_release['official'][key].to(torch.bfloat16)), key
    info = read_metadata(out)['user']
    assert info['coverage']['prefix_stripped'] == 'module.'
    assert not info['text_encoder']['tokenizer'] and 'no clip_folder' in info[
        'text_encoder']['note']
    assert (out / TEXT_ENCODER_FOLDER / 'model.safetensors').is_file()


def test_incomplete_checkpoint_is_refused_with_the_problems(tiny_release, tmp_path):
    official = dict(tiny_release['official'])
    del official['vae.encoder.conv_in.bias']
    official['unet.conv_in.weight'] = official['unet.conv_in.weight'][:1]
    path = tmp_path / 'broken.pt'
    torch.save(official, path)
    with pytest.raises(ValueError) as error:
        import_official_checkpoint(path, tmp_path / 'ckpt', config='tiny')
    assert "'vae.encoder.conv_in.bias' is not filled" in str(error.value)
    assert 'shape mismatch: unet.conv_in.weight' in str(error.value)
    assert not (tmp_path / 'ckpt').exists()
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'x').write_text('x')
    with pytest.raises(ValueError, match='not empty'):
        import_official_checkpoint(tiny_release['path'], tmp_path / 'full', config='tiny')
    with pytest.raises(ValueError, match='dtype'):
        import_official_checkpoint(tiny_release['path'], tmp_path / 'o', dtype='int8')
    with pytest.raises(FileNotFoundError):
        import_official_checkpoint(tmp_path / 'absent.pt', tmp_path / 'o')


class _Payload:
    """Unpickles into a call of ``os.makedirs(marker)``: code execution on load."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (str(self.marker),))


def test_pickles_that_run_code_are_refused_without_running_it(tmp_path):
    marker = tmp_path / 'pwned'
    zipped = tmp_path / 'evil.pt'
    torch.save({'unet.conv_in.weight': _Payload(marker)}, zipped)
    raw = tmp_path / 'evil.pkl'
    raw.write_bytes(pickle.dumps({'unet.x': _Payload(marker)}, protocol=2))
    custom = tmp_path / 'custom.pt'
    torch.save({'unet.conv_in.weight': fractions.Fraction(1, 3)}, custom)
    for path in (zipped, raw, custom):
        with pytest.raises(ValueError, match='refusing to load') as error:
            import_official_checkpoint(path, tmp_path / 'out', config='tiny')
        assert 'code execution' in str(error.value)
        assert not marker.exists() and not (tmp_path / 'out').exists()
    # The payload is real: an unsafe load runs it.
    torch.load(zipped, weights_only=False)
    assert marker.is_dir()
    garbage = tmp_path / 'garbage.pt'
    garbage.write_text('not a checkpoint')
    with pytest.raises(ValueError, match='not a torch checkpoint at all'):
        import_official_checkpoint(garbage, tmp_path / 'out', config='tiny')


def test_svd_folder_is_checked_against_the_config(tmp_path):
    config = get_config('tiny')
    for part, data in (('unet', config.unet.to_dict()), ('vae', config.vae.to_dict())):
        (tmp_path / 'svd' / part).mkdir(parents=True)
        (tmp_path / 'svd' / part / 'config.json').write_text(json.dumps(data))
    assert check_svd_folder(tmp_path / 'svd', config)['fields_compared'] > 10
    wrong = dataclasses.replace(config.vae, scaling_factor=0.5).to_dict()
    (tmp_path / 'svd' / 'vae' / 'config.json').write_text(json.dumps(wrong))
    with pytest.raises(ValueError, match='vae.scaling_factor'):
        check_svd_folder(tmp_path / 'svd', config)
    with pytest.raises(FileNotFoundError):
        check_svd_folder(tmp_path / 'absent', config)


# --------------------------------------------------------------------------- CLI

def test_cli_import_and_info(tiny_release, tmp_path, capsys):
    out = tmp_path / 'ckpt'
    assert cli.main(['model', 'import-official', '--checkpoint',
                     str(tiny_release['path']), '--out', str(out), '--config', 'tiny',
                     '--clip-folder', str(tiny_release['clip'])]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report['coverage']['complete'] and report['dtype'] == 'bfloat16'
    assert cli.main(['model', 'info', str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info['source'] == 'checkpoint' and info['config']['text']['enabled']
    counts = info['parameters']
    assert counts['total'] == counts['unet'] + counts['vae'] + counts['action_encoder']
    assert info['metadata']['imported_from']['file_name'] == 'checkpoint-10.pt'
    assert cli.main(['model', 'info', 'svd']) == 0
    assert json.loads(capsys.readouterr().out)['parameters']['unet'] == 1_524_623_082
    assert cli.main(['model', 'info', 'nonsense']) == 2
    assert 'neither a checkpoint folder' in capsys.readouterr().err


def test_cli_key_coverage_runs_as_a_module():
    result = subprocess.run(
        [sys.executable, '-m', 'ctrl_world_ros.cli.main', 'model', 'key-coverage'],
        capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report['complete']
    assert report['official_keys'] == report['mapped_to_model'] + report[
        'written_to_text_encoder_folder'] + report['ignored']
    assert report['model_keys'] == report['model_keys_filled'] == report['mapped_to_model']
    assert report['ignored_by_reason'] == {IMAGE_ENCODER_REASON: report['ignored']}
