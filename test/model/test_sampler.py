"""Guidance (ctrl_world_ros.model.guidance) and the EDM samplers (ctrl_world_ros.model.sampler)."""

import dataclasses
from dataclasses import dataclass
import math

import pytest
import torch

from ctrl_world_ros.model.edm import denoised_from_model_output, edm_preconditioning
from ctrl_world_ros.model.guidance import (apply_guidance, concat_batch, guidance_ramp,
                                           GuidedDenoiser)
from ctrl_world_ros.model.sampler import (get_sampler_preset, sample, SAMPLER_PRESETS,
                                          SamplerConfig, SamplerStep, with_overrides)

B, F, C, H, W = 2, 5, 4, 3, 2


def _cond(generator, batch=B):
    return {'pose': torch.randn(batch, F, 7, generator=generator),
            'text': torch.randn(batch, 8, generator=generator)}


def _uncond(cond):
    return {key: torch.zeros_like(value) for key, value in cond.items()}


class CountingDenoiser:
    """A nonlinear, per-sample conditional fake x0 predictor that records every call."""

    def __init__(self):
        self.calls = []

    def __call__(self, x, sigma, cond):
        self.calls.append((x.shape[0], cond))
        shift = cond['pose'].mean(-1).reshape(x.shape[0], F, 1, 1, 1)
        gain = 1.0 + cond['text'].pow(2).mean(-1).reshape(-1, 1, 1, 1, 1)
        s = sigma.reshape(-1, 1, 1, 1, 1)
        return torch.tanh(x * gain / (1.0 + s)) + shift


def _noisy(seed=0):
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(B, F, C, H, W, generator=generator) * 3.0
    sigma = torch.tensor([0.7, 12.0])
    cond = _cond(generator)
    return x, sigma, cond, _uncond(cond)


# --- guidance -----------------------------------------------------------------------------

def test_guidance_ramp_is_a_linspace_over_frames():
    torch.testing.assert_close(guidance_ramp(5, 1.0, 2.0),
                               torch.tensor([1.0, 1.25, 1.5, 1.75, 2.0]))
    assert guidance_ramp(1, 1.5, 3.0).tolist() == [1.5]
    assert guidance_ramp(3, 2.0, 2.0).tolist() == [2.0, 2.0, 2.0]
    assert guidance_ramp(4, 1, 2, dtype=torch.float64).dtype == torch.float64
    with pytest.raises(ValueError, match='num_frames must be an integer >= 1, got 0'):
        guidance_ramp(0, 1.0, 2.0)
    with pytest.raises(ValueError, match='max_scale must be finite, got nan'):
        guidance_ramp(3, 1.0, float('nan'))


def test_scale_one_is_exactly_the_conditional_model_with_one_call():
    x, sigma, cond, uncond = _noisy()
    fake = CountingDenoiser()
    guided = GuidedDenoiser(fake, cond=cond, uncond=uncond, min_scale=1.0, max_scale=1.0)
    out = guided(x, sigma)
    assert len(fake.calls) == 1
    assert fake.calls[0][0] == B and fake.calls[0][1] is cond  # never the uncond
    assert torch.equal(out, CountingDenoiser()(x, sigma, cond))
    assert guided.unguided and guided.forwards_per_call == 1
    # without guidance no uncond is needed at all
    assert torch.equal(GuidedDenoiser(fake, cond=cond)(x, sigma), out)


def test_guidance_needs_an_uncond():
    with pytest.raises(ValueError, match=r'guidance scales \(1.0, 2.0\) need an unconditional'):
        GuidedDenoiser(CountingDenoiser(), cond={}, min_scale=1.0, max_scale=2.0)
    with pytest.raises(ValueError, match="mode must be one of .*, got 'both'"):
        GuidedDenoiser(CountingDenoiser(), cond={}, uncond={}, max_scale=2.0, mode='both')


def test_batched_and_separate_agree_and_follow_the_formula():
    x, sigma, cond, uncond = _noisy()
    batched_fake, separate_fake = CountingDenoiser(), CountingDenoiser()
    batched = GuidedDenoiser(batched_fake, cond, uncond, 1.0, 2.0, mode='batched')(x, sigma)
    separate = GuidedDenoiser(separate_fake, cond, uncond, 1.0, 2.0, mode='separate')(x, sigma)
    assert [size for size, _ in batched_fake.calls] == [2 * B]       # ONE forward
    joint = batched_fake.calls[0][1]
    assert torch.equal(joint['pose'][:B], uncond['pose'])            # uncond half first
    assert torch.equal(joint['pose'][B:], cond['pose'])
    assert [c for _, c in separate_fake.calls] == [uncond, cond]     # two forwards
    torch.testing.assert_close(batched, separate, rtol=1e-6, atol=1e-6)
    reference = CountingDenoiser()
    x0_c, x0_u = reference(x, sigma, cond), reference(x, sigma, uncond)
    w = torch.linspace(1.0, 2.0, F).reshape(1, F, 1, 1, 1)
    torch.testing.assert_close(separate, x0_u + w * (x0_c - x0_u))
    # frame 0 has weight 1: purely conditional there
    torch.testing.assert_close(separate[:, 0], x0_c[:, 0])


def test_guidance_in_x0_space_equals_guidance_on_the_network_output():
    """For one sigma, combining F (as the reference does) or D = c_skip x + c_out F is equal."""
    generator = torch.Generator().manual_seed(4)
    x = torch.randn(B, F, C, H, W, generator=generator, dtype=torch.float64) * 5.0
    sigma = torch.tensor([0.03, 40.0], dtype=torch.float64)
    out_c = torch.randn(B, F, C, H, W, generator=generator, dtype=torch.float64)
    out_u = torch.randn(B, F, C, H, W, generator=generator, dtype=torch.float64)
    weights = guidance_ramp(F, 1.0, 2.0, dtype=torch.float64)
    on_output = denoised_from_model_output(x, apply_guidance(out_u, out_c, weights), sigma)
    on_x0 = apply_guidance(denoised_from_model_output(x, out_u, sigma),
                           denoised_from_model_output(x, out_c, sigma), weights)
    torch.testing.assert_close(on_output, on_x0, rtol=1e-12, atol=1e-12)
    # spelled out: the c_skip * x terms cancel in the difference of the branches
    c_skip, c_out, _, _ = edm_preconditioning(sigma.reshape(B, 1, 1, 1, 1))
    w = weights.reshape(1, F, 1, 1, 1)
    torch.testing.assert_close(on_x0, c_skip * x + c_out * (out_u + w * (out_c - out_u)))


@dataclass(frozen=True)
class _Cond:
    pose: torch.Tensor
    flag: bool
    extra: tuple


def test_concat_batch_handles_structures_and_rejects_mismatches():
    a = _Cond(torch.ones(2, 3), True, (torch.zeros(2), None))
    b = _Cond(torch.zeros(2, 3), True, (torch.ones(2), None))
    joint = concat_batch(a, b, batch=2)
    assert isinstance(joint, _Cond) and joint.flag is True and joint.extra[1] is None
    assert joint.pose.shape == (4, 3) and joint.pose[:2].eq(1).all()
    assert joint.extra[0].tolist() == [0.0, 0.0, 1.0, 1.0]
    with pytest.raises(ValueError, match=r'cond.flag: non-tensor values differ'):
        concat_batch(a, dataclasses.replace(b, flag=False), batch=2)
    with pytest.raises(ValueError, match=r"cond\['p'\]: tensor of shape \(3, 1\) has no leading"):
        concat_batch({'p': torch.ones(3, 1)}, {'p': torch.ones(3, 1)}, batch=2)
    with pytest.raises(ValueError, match='different keys'):
        concat_batch({'p': torch.ones(2)}, {'q': torch.ones(2)}, batch=2)


# --- configuration and presets -------------------------------------------------------------

def test_presets():
    official = get_sampler_preset('official')
    assert (official.method, official.steps, official.min_guidance, official.max_guidance,
            official.cfg_mode, official.dtype) == ('euler', 50, 1.0, 2.0, 'batched', 'bfloat16')
    assert (official.sigma_min, official.sigma_max, official.rho) == (0.002, 700.0, 7.0)
    assert official.evaluations == 50 and official.forward_passes == 50
    assert SamplerConfig() == official
    for name, preset in SAMPLER_PRESETS.items():
        assert get_sampler_preset(name) is preset
        assert preset.evaluations < 60
    assert get_sampler_preset('fast').evaluations < official.evaluations
    assert get_sampler_preset('fidelity').evaluations < get_sampler_preset('fast').evaluations
    with pytest.raises(ValueError, match="preset 'ofical'.*did you mean 'official'"):
        get_sampler_preset('ofical')
    with pytest.raises(ValueError, match=r"unknown sampler preset 'zzz' \(known: "):
        get_sampler_preset('zzz')
    with pytest.raises(TypeError):
        SAMPLER_PRESETS['mine'] = official  # read-only


@pytest.mark.parametrize('changes, match', [
    ({'method': 'dpm'}, "method must be one of .*, got 'dpm'"),
    ({'steps': 0}, 'steps must be an integer >= 1, got 0'),
    ({'steps': 10.0}, 'got 10.0'),
    ({'sigma_min': 0.0}, 'need 0 < sigma_min < sigma_max, got sigma_min=0.0'),
    ({'sigma_max': 0.001}, 'sigma_max=0.001'),
    ({'sigma_max': float('inf')}, 'sigma_max must be a finite number, got inf'),
    ({'rho': -7.0}, 'rho must be > 0, got -7.0'),
    ({'min_guidance': 0.5}, 'min_guidance must be >= 1, got 0.5'),
    ({'max_guidance': 1.5, 'min_guidance': 2.0}, r'max_guidance must be >= min_guidance \(2.0\)'),
    ({'max_guidance': '2'}, "max_guidance must be a finite number, got '2'"),
    ({'cfg_mode': 'joint'}, "cfg_mode must be one of .*, got 'joint'"),
    ({'dtype': 'fp16'}, "dtype must be one of .*, got 'fp16'"),
])
def test_invalid_configs_raise_clear_errors(changes, match):
    with pytest.raises(ValueError, match=match):
        SamplerConfig(**changes)
    with pytest.raises(ValueError, match=match):
        with_overrides(get_sampler_preset('official'), **changes)


def test_config_derived_values():
    config = SamplerConfig(method='heun', steps=7, cfg_mode='separate', dtype='float16')
    assert config.evaluations == 13 and config.forward_passes == 26
    assert config.torch_dtype == torch.float16
    assert config.sigmas().shape == (8,)
    assert not SamplerConfig(max_guidance=1.0).guided
    assert SamplerConfig(max_guidance=1.0, cfg_mode='separate').forward_passes == 50


# --- sampling -----------------------------------------------------------------------------

@pytest.mark.parametrize('method, steps, expected', [
    ('euler', 1, 1), ('euler', 6, 6), ('heun', 1, 1), ('heun', 6, 11)])
@pytest.mark.parametrize('max_guidance, cfg_mode, per_evaluation', [
    (1.0, 'separate', 1), (2.0, 'batched', 1), (2.0, 'separate', 2)])
def test_number_of_denoiser_calls(method, steps, expected, max_guidance, cfg_mode,
                                  per_evaluation):
    config = SamplerConfig(method=method, steps=steps, max_guidance=max_guidance,
                           cfg_mode=cfg_mode)
    generator = torch.Generator().manual_seed(0)
    cond = _cond(generator)
    fake = CountingDenoiser()
    sample(fake, (B, F, C, H, W), config, generator, cond=cond, uncond=_uncond(cond))
    assert config.evaluations == expected
    assert len(fake.calls) == expected * per_evaluation == config.forward_passes


def test_sampling_is_deterministic_under_the_generator():
    config = SamplerConfig(method='heun', steps=4)
    cond = _cond(torch.Generator().manual_seed(9))

    def run(seed):
        return sample(CountingDenoiser(), (B, F, C, H, W), config,
                      torch.Generator().manual_seed(seed), cond=cond, uncond=_uncond(cond))

    first = run(0)
    assert first.shape == (B, F, C, H, W) and first.dtype == torch.float32
    assert torch.equal(first, run(0))
    assert not torch.allclose(first, run(1))
    state = torch.get_rng_state()
    run(2)
    assert torch.equal(state, torch.get_rng_state())  # the global RNG is never used


def test_sample_batched_and_separate_agree():
    cond = _cond(torch.Generator().manual_seed(5))
    results = [sample(CountingDenoiser(), (B, F, C, H, W),
                      SamplerConfig(method='heun', steps=5, cfg_mode=mode),
                      torch.Generator().manual_seed(0), cond=cond, uncond=_uncond(cond))
               for mode in ('batched', 'separate')]
    torch.testing.assert_close(results[0], results[1], rtol=1e-5, atol=1e-5)


def test_unguided_sampling_never_uses_uncond():
    config = SamplerConfig(steps=3, max_guidance=1.0)
    cond = _cond(torch.Generator().manual_seed(5))
    fake = CountingDenoiser()
    sample(fake, (B, F, C, H, W), config, torch.Generator().manual_seed(0), cond=cond,
           uncond=object())
    assert all(c is cond for _, c in fake.calls)


def test_callback_sees_the_schedule_and_final_state():
    config = SamplerConfig(method='euler', steps=6, max_guidance=1.0)
    steps = []
    out = sample(CountingDenoiser(), (B, F, C, H, W), config, torch.Generator().manual_seed(0),
                 cond=_cond(torch.Generator().manual_seed(1)), callback=steps.append)
    sigmas = config.sigmas().tolist()
    assert [s.index for s in steps] == list(range(6))
    assert all(isinstance(s, SamplerStep) for s in steps)
    assert [s.sigma for s in steps] == sigmas[:-1]
    assert [s.sigma_next for s in steps] == sigmas[1:]
    assert torch.equal(steps[-1].x, out)
    torch.testing.assert_close(out, steps[-1].denoised)  # the last Euler step lands on x0


def test_initial_noise_and_autocast_on_cpu():
    seen = []

    def probe(x, sigma, cond):
        seen.append((x.clone(), sigma.clone(), torch.is_autocast_enabled()))
        return torch.zeros_like(x)

    config = SamplerConfig(steps=2, max_guidance=1.0, dtype='bfloat16')
    sample(probe, (3, 2, 4), config, torch.Generator().manual_seed(7))
    first_x, first_sigma, autocast = seen[0]
    assert not autocast                            # autocast is CUDA-only
    assert first_sigma.tolist() == pytest.approx([700.0] * 3)
    noise = torch.randn((3, 2, 4), generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(first_x, 700.0 * noise)


def test_bad_arguments_and_outputs_raise():
    config = SamplerConfig(steps=2, max_guidance=1.0)
    generator = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match=r'shape must be \[B, F, ...\].*got \(4,\)'):
        sample(CountingDenoiser(), (4,), config, generator)
    with pytest.raises(ValueError, match='generator must be a torch.Generator, got 0'):
        sample(CountingDenoiser(), (B, F), config, 0)
    with pytest.raises(ValueError, match=r'denoise_fn returned shape \(2, 5, 1\)'):
        sample(lambda x, s, c: x[..., :1], (B, F, 3), config, generator)
    with pytest.raises(ValueError, match='need an unconditional'):
        sample(CountingDenoiser(), (B, F), SamplerConfig(steps=2), generator, cond={})


# --- correctness on Gaussian data ---------------------------------------------------------

N_SCALARS = 20_000
MU = 0.5


def _gaussian_run(tau, method, steps):
    """Sample N(MU, tau^2) with its exact denoiser; return (mean err, rel std err, rms/tau).

    The rms compares every sample with the exact ODE solution from its own initial noise:
    x(0) = MU + (x_T - MU) * tau / sqrt(tau^2 + sigma_max^2) (no Monte-Carlo error).
    """

    def exact_denoiser(x, sigma, cond):
        s2 = sigma.double().reshape(-1, 1) ** 2
        return ((tau ** 2 * x.double() + s2 * MU) / (tau ** 2 + s2)).float()

    config = SamplerConfig(method=method, steps=steps, max_guidance=1.0)
    out = sample(exact_denoiser, (N_SCALARS, 1), config,
                 torch.Generator().manual_seed(0)).double()
    x_t = 700.0 * torch.randn((N_SCALARS, 1), generator=torch.Generator().manual_seed(0))
    exact = MU + (x_t.double() - MU) * tau / math.sqrt(tau ** 2 + 700.0 ** 2)
    rms = (out - exact).pow(2).mean().sqrt().item() / tau
    return (out.mean().item() - MU), (out.std().item() / tau - 1.0), rms


@pytest.mark.parametrize('tau', [0.3, 1.0])
@pytest.mark.parametrize('method, steps, std_tolerance', [
    ('euler', 50, 0.09),    # measured -0.083 (tau 0.3), -0.070 (tau 1)
    ('heun', 25, 0.08),     # 49 evaluations; measured +0.075, +0.053
    ('heun', 50, 0.025),    # measured +0.020, +0.016
    ('euler', 500, 0.01),   # measured -0.004, -0.003
])
def test_gaussian_data_is_reproduced(tau, method, steps, std_tolerance):
    mean_error, std_error, _ = _gaussian_run(tau, method, steps)
    assert abs(mean_error) < 0.05 * tau  # Monte-Carlo std of the mean: 0.007 tau
    assert abs(std_error) < std_tolerance


@pytest.mark.parametrize('tau', [0.3, 1.0])
def test_convergence_orders_and_heun_versus_euler(tau):
    rms = {(method, steps): _gaussian_run(tau, method, steps)[2]
           for method, steps in [('euler', 20), ('euler', 50), ('euler', 100),
                                 ('heun', 10), ('heun', 25), ('heun', 50)]}
    assert 1.8 < rms['euler', 50] / rms['euler', 100] < 2.3     # first order (measured 2.0)
    assert rms['heun', 25] / rms['heun', 50] > 3.5              # second order (measured 4.4)
    # at equal cost Heun wins from ~50 evaluations on (49 vs 50; 99 vs 100) ...
    assert rms['heun', 25] < rms['euler', 50]
    assert rms['heun', 50] < 0.5 * rms['euler', 100]
    # ... but NOT with few steps on this Karras(0.002, 700, rho 7) schedule: 19 Heun
    # evaluations (10 steps) are worse than 20 Euler ones (measured 0.56 vs 0.21 at tau 0.3,
    # 0.41 vs 0.18 at tau 1), which is why the 'fast' preset is Euler.
    assert rms['heun', 10] > rms['euler', 20]
