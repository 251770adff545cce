"""VAE stage, latent cache, diffusion trainer (resume, EMA, DDP) and the train CLI."""

from dataclasses import replace
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from ctrl_world_ros.cli.main import main
from ctrl_world_ros.model.checkpoint import load_checkpoint, read_metadata, save_checkpoint
from ctrl_world_ros.model.config import get_config
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.training.latent_cache import build_latent_cache, load_latent_cache
from ctrl_world_ros.training.pipeline import initial_model
from ctrl_world_ros.training.recipes import get_recipe
from ctrl_world_ros.training.trainer import (
    latest_checkpoint, STATE_FILE, train_world_model, TrainConfig, WindowSampler)
from ctrl_world_ros.training.vae import (
    detail_weights, learning_rate_at, measure_scaling_factor, train_vae, VAETrainConfig)

TINY_TRAIN = {'batch_size': 2, 'warmup_steps': 2, 'checkpoint_every': 4,
              'validate_every': 4, 'log_every': 1, 'history_indices': (0, -1)}


def _model(seed=0):
    torch.manual_seed(seed)
    return CtrlWorldModel(get_config('tiny'))


def _reconstruction_mse(model, frames):
    images = torch.from_numpy(np.array(frames.frames[:8, 0])).permute(0, 3, 1, 2).float()
    images = images / 127.5 - 1
    with torch.no_grad():
        latents = model.vae.encode(images).latent_dist.mode()
        return float(((model.vae.decode(latents).sample - images) ** 2).mean())


def test_vae_training_improves_reconstruction_and_sets_the_scale(tiny_frames):
    model = _model()
    before = _reconstruction_mse(model, tiny_frames)
    trained = train_vae(model, tiny_frames, VAETrainConfig(steps=60, batch_size=8,
                                                           scale_samples=64),
                        progress=False)
    assert _reconstruction_mse(trained, tiny_frames) < 0.5 * before
    scale = trained.config.vae.scaling_factor
    assert scale != get_config('tiny').vae.scaling_factor
    rows = np.arange(tiny_frames.frames.shape[0])
    spread = measure_scaling_factor(trained, tiny_frames, rows, np.random.default_rng(1), 64)
    assert spread == pytest.approx(scale, rel=0.3)  # scaled latents have std ~1


def test_detail_weighted_vae_loss_favours_small_objects(tiny_frames):
    images = torch.zeros(2, 3, 16, 24)
    images[0, 1, 8, 12] = 1.0  # one bright pixel: a far-away block
    weights = detail_weights(images, 4.0)
    assert weights.shape == (2, 1, 16, 24)
    assert float(weights[0].mean()) == pytest.approx(5.0, rel=1e-4)
    assert int(weights[0, 0].argmax()) == 8 * 24 + 12 and float(weights[0].min()) == 1.0
    assert torch.all(weights[1] == 1.0)  # a flat image is weighed uniformly
    model = _model()
    before = _reconstruction_mse(model, tiny_frames)
    trained = train_vae(model, tiny_frames, VAETrainConfig(steps=60, batch_size=8,
                                                           scale_samples=64,
                                                           detail_weight=4.0),
                        progress=False)
    assert _reconstruction_mse(trained, tiny_frames) < 0.5 * before
    with pytest.raises(ValueError, match='detail_weight'):
        VAETrainConfig(detail_weight=-1.0)


def test_latent_cache_round_trip_and_vae_check(tiny_frames, tmp_path):
    model = _model()
    path = build_latent_cache(model, tiny_frames, tmp_path / 'latents.safetensors',
                              progress=False)
    cache = load_latent_cache(path, model)
    config = model.config
    assert cache.latents.shape == (tiny_frames.frames.shape[0], config.latent_channels,
                                   config.stacked_latent_height, config.latent_width)
    assert cache.latents.dtype == torch.float16
    np.testing.assert_array_equal(cache.offsets, tiny_frames.offsets)
    assert cache.splits == list(tiny_frames.splits)
    images = torch.from_numpy(np.array(tiny_frames.frames[:1])).permute(0, 1, 4, 2, 3)
    with torch.no_grad():
        expected = model.encode_views(images)
    torch.testing.assert_close(cache.latents[:1].float(), expected, atol=2e-2, rtol=1e-2)
    with pytest.raises(ValueError, match='another VAE'):
        load_latent_cache(path, _model(seed=1))


def test_a_model_of_fewer_views_loads_the_first_views_of_a_cache(tiny_frames, tmp_path):
    model = _model()
    path = build_latent_cache(model, tiny_frames, tmp_path / 'latents.safetensors',
                              progress=False)
    single = CtrlWorldModel(replace(model.config, num_views=1))
    single.vae.load_state_dict(model.vae.state_dict())
    full = load_latent_cache(path, model).latents
    first = load_latent_cache(path, single).latents
    height = model.config.latent_height
    assert full.shape[2] == model.config.num_views * height > height
    assert first.shape[2] == height
    torch.testing.assert_close(first, full[:, :, :height])


@pytest.fixture(scope='module')
def tiny_cache(tiny_frames, tmp_path_factory):
    model = _model()
    path = build_latent_cache(model, tiny_frames, tmp_path_factory.mktemp('lat') / 'l.st',
                              progress=False)
    return model, load_latent_cache(path, model)


def test_window_sampler_batches(tiny_cache):
    model, cache = tiny_cache
    train = cache.episodes_of_split('train')
    sampler = WindowSampler(cache, train, (0, -1), 3, False)
    latents, poses = sampler.batch(np.random.default_rng(0), 4)
    assert latents.shape == (4, 5) + tuple(cache.latents.shape[1:])
    assert poses.shape == (4, 5, 7)
    start = int(cache.offsets[train[0]])
    first, first_poses = sampler.window(0)  # current frame 0 of the first train episode
    torch.testing.assert_close(first[:2], cache.latents[[start, start]].float())
    torch.testing.assert_close(first[2:], cache.latents[start + 1:start + 4].float())
    torch.testing.assert_close(first_poses[2:], cache.poses[start + 1:start + 4])


def test_training_resumes_and_writes_checkpoints(tiny_cache, tmp_path):
    model, cache = tiny_cache
    out = tmp_path / 'run'
    train_world_model(model, cache, out, TrainConfig(steps=8, **TINY_TRAIN), progress=False)
    assert latest_checkpoint(out).name == 'step_0000008'
    state = torch.load(latest_checkpoint(out) / STATE_FILE, weights_only=True)
    assert state['step'] == 8
    final = train_world_model(load_checkpoint(out / 'final'), cache, out,
                              TrainConfig(steps=12, **TINY_TRAIN), progress=False)
    steps = [json.loads(line)['step'] for line in (out / 'metrics.jsonl').read_text().splitlines()]
    assert steps == list(range(1, 13))
    assert read_metadata(final)['user']['step'] == 12
    assert not (final / STATE_FILE).exists()
    assert sorted(p.name for p in (out / 'validation').glob('*.mp4')) == [
        'step_0000004.mp4', 'step_0000008.mp4', 'step_0000012.mp4']
    trained = load_checkpoint(final)
    raw = state['weights']
    name = next(n for n in raw if n.startswith('unet.'))
    assert not torch.equal(trained.state_dict()[name], raw[name])  # EMA weights shipped


def test_learning_rate_restarts_every_cycle():
    peak = 1e-3
    one_cosine = [learning_rate_at(s, peak, 10, 100) for s in range(100)]
    restarted = [learning_rate_at(s, peak, 10, 200, cycle=100) for s in range(200)]
    assert restarted[:100] == one_cosine and restarted[100:] == one_cosine
    assert learning_rate_at(99, peak, 10, 200) > one_cosine[99]  # no cycle: one long cosine
    with pytest.raises(ValueError, match='cycle_steps'):
        TrainConfig(warmup_steps=100, cycle_steps=100)
    with pytest.raises(ValueError, match='cycle_steps'):
        TrainConfig(cycle_steps=-1)


def test_an_extended_run_continues_with_a_second_cycle(tiny_cache, tmp_path):
    model, cache = tiny_cache
    out = tmp_path / 'run'
    first = TrainConfig(steps=6, cycle_steps=6, **TINY_TRAIN)
    train_world_model(model, cache, out, first, progress=False)
    train_world_model(load_checkpoint(out / 'final'), cache, out,
                      replace(first, steps=12), progress=False)
    rates = [json.loads(line)['lr'] for line in (out / 'metrics.jsonl').read_text().splitlines()]
    assert len(rates) == 12
    assert rates[6:] == pytest.approx(rates[:6])  # the warm-up and the decay again
    assert rates[6] > rates[5]  # restarted, not decayed further


def test_training_lowers_the_loss(tiny_cache, tmp_path):
    model, cache = tiny_cache
    sampler = WindowSampler(cache, list(range(cache.num_episodes)), (0, -1), 3, False)
    latents, poses = sampler.batch(np.random.default_rng(0), 8)

    def loss(m):
        generator = torch.Generator().manual_seed(0)
        with torch.no_grad():
            return float(m.training_loss(latents, poses, generator=generator))

    before = loss(model)
    config = TrainConfig(steps=80, learning_rate=2e-3, ema_decay=0.0, validate_every=0,
                         checkpoint_every=80, batch_size=8, warmup_steps=5,
                         history_indices=(0, -1))
    final = train_world_model(_model(), cache, tmp_path / 'run', config, progress=False)
    assert loss(load_checkpoint(final)) < 0.8 * before


def test_mismatched_history_is_refused(tiny_cache, tmp_path):
    model, cache = tiny_cache
    with pytest.raises(ValueError, match='history_indices'):
        train_world_model(model, cache, tmp_path, TrainConfig(steps=1), progress=False)


def test_train_cli_tiny_recipe_and_errors(sim_dataset, tmp_path, capsys):
    out = tmp_path / 'run'
    assert main(['train', '--recipe', 'tiny', '--data', str(sim_dataset), '--out', str(out),
                 '--steps', '6', '--quiet']) == 0
    final = json.loads(capsys.readouterr().out.strip().splitlines()[-1])['checkpoint']
    assert load_checkpoint(final).config.name == 'tiny'
    assert (out / 'vae_metrics.jsonl').is_file()
    assert main(['train', '--recipe', 'tiny', '--data', str(sim_dataset), '--out', str(out),
                 '--init', str(tmp_path / 'missing'), '--quiet']) == 2
    assert 'no checkpoint folder' in capsys.readouterr().err

    # Fine-tuning keeps the initial checkpoint's VAE (its latents stay valid) and trains on.
    tuned = tmp_path / 'tuned'
    assert main(['train', '--recipe', 'tiny', '--data', str(sim_dataset), '--out', str(tuned),
                 '--init', final, '--steps', '2', '--quiet']) == 0
    assert not (tuned / 'vae_metrics.jsonl').exists()
    start, end = load_checkpoint(final), load_checkpoint(tuned / 'diffusion' / 'final')
    for name, tensor in start.vae.state_dict().items():
        torch.testing.assert_close(end.vae.state_dict()[name], tensor)
    assert any(not torch.equal(tensor, end.unet.state_dict()[name])
               for name, tensor in start.unet.state_dict().items())


def test_torchrun_two_cpu_processes_gloo(sim_dataset, tmp_path):
    out = tmp_path / 'ddp'
    env = dict(os.environ, OMP_NUM_THREADS='1', MASTER_ADDR='127.0.0.1')
    command = [sys.executable, '-m', 'torch.distributed.run', '--nproc-per-node', '2',
               '--master-addr', '127.0.0.1', '--master-port', str(29500 + os.getpid() % 500),
               '-m', 'ctrl_world_ros.cli.main', 'train', '--recipe', 'tiny', '--data',
               str(sim_dataset), '--out', str(out), '--steps', '4', '--quiet']
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    metadata = read_metadata(out / 'diffusion' / 'final')
    assert metadata['user']['world_size'] == 2
    assert metadata['user']['step'] == 4


def test_ablation_recipes_reuse_a_trained_vae(tmp_path):
    recipe = get_recipe('ablation_single_view')
    with pytest.raises(ValueError, match='--vae-from'):
        initial_model(recipe, None, None)
    source_config = get_config('latent_default')
    source_config = replace(source_config, vae=replace(source_config.vae, scaling_factor=0.7))
    torch.manual_seed(3)
    source = CtrlWorldModel(source_config)
    save_checkpoint(source, tmp_path / 'vae')
    model = initial_model(recipe, None, tmp_path / 'vae')
    assert model.config.num_views == 1 and model.config.vae.scaling_factor == 0.7
    for name, tensor in source.vae.state_dict().items():
        torch.testing.assert_close(model.vae.state_dict()[name], tensor)
    with pytest.raises(ValueError, match='not the'):
        save_checkpoint(_model(), tmp_path / 'tiny_vae')
        initial_model(recipe, None, tmp_path / 'tiny_vae')


@pytest.mark.parametrize('precision', ['bf16', 'fp16'])
def test_mixed_precision_training_runs(tiny_cache, tmp_path, precision):
    model, cache = tiny_cache
    config = TrainConfig(steps=2, mixed_precision=precision, ema_decay=0.0, validate_every=0,
                         checkpoint_every=2, batch_size=2, warmup_steps=1,
                         history_indices=(0, -1))
    final = train_world_model(_model(), cache, tmp_path / precision, config, progress=False)
    state = load_checkpoint(final).state_dict()
    assert all(torch.isfinite(t).all() for t in state.values() if t.is_floating_point())
