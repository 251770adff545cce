import pytest
import torch

from ctrl_world_ros.model.config import get_config
from ctrl_world_ros.model.sampler import get_sampler_preset, with_overrides
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.rollout.predictor import predict_future_latents


@pytest.fixture(scope='module')
def model():
    torch.manual_seed(0)
    return CtrlWorldModel.from_config(get_config('tiny')).eval()


def _inputs(model, batch=1, seed=0):
    config = model.config
    generator = torch.Generator().manual_seed(seed)
    latent = (config.latent_channels, config.stacked_latent_height, config.latent_width)
    history = torch.randn(batch, config.num_history, *latent, generator=generator)
    condition = torch.randn(batch, *latent, generator=generator)
    poses = torch.rand(batch, config.num_frames, 7, generator=generator) * 0.5
    return history, condition, poses


def _sampler(steps=3, guidance=2.0):
    return with_overrides(get_sampler_preset('fast'), steps=steps, max_guidance=guidance)


def test_shapes_and_determinism_under_a_fixed_generator(model):
    history, condition, poses = _inputs(model, batch=2)
    runs = [predict_future_latents(model, _sampler(), history, condition, poses,
                                   torch.Generator().manual_seed(seed)) for seed in (1, 1, 2)]
    config = model.config
    assert runs[0].shape == (2, config.num_future, config.latent_channels,
                             config.stacked_latent_height, config.latent_width)
    assert torch.equal(runs[0], runs[1])
    assert not torch.allclose(runs[0], runs[2])


def test_different_poses_give_different_predictions(model):
    history, condition, poses = _inputs(model)
    other = poses.clone()
    other[:, model.config.num_history:, 0] += 0.3  # move the future flange 30 cm in x
    first, same, moved = (
        predict_future_latents(model, _sampler(), history, condition, p,
                               torch.Generator().manual_seed(0))
        for p in (poses, poses.clone(), other))
    assert torch.equal(first, same)
    assert not torch.allclose(first, moved)


def test_guidance_scale_one_is_the_conditional_path(model):
    history, condition, poses = _inputs(model)
    unguided = with_overrides(_sampler(), min_guidance=1.0, max_guidance=1.0)
    calls = []
    original = model.denoise

    def counting(*args, **kwargs):
        calls.append(args[0].shape[0])
        return original(*args, **kwargs)

    model.denoise = counting
    try:
        predict_future_latents(model, unguided, history, condition, poses,
                               torch.Generator().manual_seed(0))
    finally:
        del model.denoise
    assert calls == [1] * unguided.evaluations  # one conditional forward per step, no uncond
