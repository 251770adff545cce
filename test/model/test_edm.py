"""EDM preconditioning, training noise and the Karras schedule (ctrl_world_ros.model.edm)."""

import math

import pytest
import torch

from ctrl_world_ros.model.edm import (append_dims, denoised_from_model_output,
                                      edm_preconditioning, karras_sigmas,
                                      sample_training_sigma, training_loss_weight)


@pytest.mark.parametrize('steps', [1, 2, 10, 50])
def test_karras_sigmas_length_endpoints_monotone(steps):
    sigmas = karras_sigmas(steps)
    assert sigmas.shape == (steps + 1,)
    assert sigmas.dtype == torch.float32
    assert sigmas[-1].item() == 0.0
    assert sigmas[0].item() == pytest.approx(700.0, rel=1e-6)
    if steps >= 2:
        assert sigmas[-2].item() == pytest.approx(0.002, rel=1e-5)
    assert torch.all(sigmas[1:] < sigmas[:-1])


def test_karras_sigmas_follow_the_rho_formula():
    steps, sigma_min, sigma_max, rho = 7, 0.01, 80.0, 3.0
    sigmas = karras_sigmas(steps, sigma_min, sigma_max, rho, dtype=torch.float64)
    for i in range(steps):
        expected = (sigma_max ** (1 / rho)
                    + i / (steps - 1) * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))) ** rho
        assert sigmas[i].item() == pytest.approx(expected, rel=1e-12)
    assert karras_sigmas(1).tolist() == [700.0, 0.0]


@pytest.mark.parametrize('kwargs, match', [
    ({'steps': 0}, 'steps must be an integer >= 1, got 0'),
    ({'steps': -3}, 'got -3'),
    ({'steps': 2.5}, 'got 2.5'),
    ({'steps': True}, 'got True'),
    ({'steps': 5, 'sigma_min': 0.0}, 'sigma_min=0.0'),
    ({'steps': 5, 'sigma_min': -1.0}, 'sigma_min=-1.0'),
    ({'steps': 5, 'sigma_min': 800.0}, 'sigma_max=700.0'),
    ({'steps': 5, 'sigma_max': float('inf')}, 'sigma_max=inf'),
    ({'steps': 5, 'rho': 0.0}, 'rho must be finite and > 0, got 0.0'),
])
def test_karras_sigmas_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        karras_sigmas(**kwargs)


def test_preconditioning_values_at_sigma_one():
    c_skip, c_out, c_in, c_noise = edm_preconditioning(1.0)
    assert c_skip.item() == pytest.approx(0.5)
    assert c_out.item() == pytest.approx(-1 / math.sqrt(2))
    assert c_in.item() == pytest.approx(1 / math.sqrt(2))
    assert c_noise.item() == pytest.approx(0.0)


def test_preconditioning_identities_and_broadcasting():
    sigma = torch.logspace(-3, math.log10(700.0), 41, dtype=torch.float64).reshape(1, 41, 1)
    c_skip, c_out, c_in, c_noise = edm_preconditioning(sigma)
    for coefficient in (c_skip, c_out, c_in, c_noise):
        assert coefficient.shape == sigma.shape
    torch.testing.assert_close(c_skip + c_out ** 2, torch.ones_like(sigma))  # unit target std
    torch.testing.assert_close(c_in ** 2, c_skip)
    torch.testing.assert_close(c_out, -sigma * c_in)
    torch.testing.assert_close(c_noise, torch.log(sigma) / 4)
    assert edm_preconditioning(2)[0].dtype == torch.get_default_dtype()  # ints promoted


def test_model_output_is_a_v_prediction():
    """The ideal F for x = x0 + s*eps is SVD's v = alpha*eps - sigma_vp*x0 (VP: z = c_in*x)."""
    generator = torch.Generator().manual_seed(0)
    x0 = torch.randn(4, 3, 5, generator=generator, dtype=torch.float64)
    eps = torch.randn(4, 3, 5, generator=generator, dtype=torch.float64)
    sigma = torch.tensor([0.01, 0.5, 3.0, 300.0], dtype=torch.float64)
    s = append_dims(sigma, 3)
    x = x0 + s * eps
    alpha, sigma_vp = 1 / torch.sqrt(1 + s ** 2), s / torch.sqrt(1 + s ** 2)
    v = alpha * eps - sigma_vp * x0
    torch.testing.assert_close(denoised_from_model_output(x, v, sigma), x0)
    c_skip, c_out, c_in, _ = edm_preconditioning(s)
    torch.testing.assert_close(c_in * x, alpha * x0 + sigma_vp * eps)  # the network input
    torch.testing.assert_close((x0 - c_skip * x) / c_out, v)           # the training target


def test_denoiser_reduces_to_identity_as_sigma_goes_to_zero():
    generator = torch.Generator().manual_seed(1)
    x = torch.randn(2, 5, 4, generator=generator, dtype=torch.float64)
    model_output = torch.randn(2, 5, 4, generator=generator, dtype=torch.float64)  # any bounded F
    previous = None
    for sigma in (1e-2, 1e-4, 1e-6):
        error = (denoised_from_model_output(x, model_output, sigma) - x).abs().max().item()
        assert error < 3 * 4.0 * sigma + 1e-12  # |c_skip - 1| ~ s^2, |c_out| ~ s
        if previous is not None:
            assert error < previous
        previous = error


def test_training_loss_weight_is_inverse_squared_c_out():
    sigma = torch.tensor([0.002, 0.1, 1.0, 10.0, 700.0], dtype=torch.float64)
    _, c_out, _, _ = edm_preconditioning(sigma)
    torch.testing.assert_close(training_loss_weight(sigma), 1 / c_out ** 2)
    assert training_loss_weight(1.0).item() == pytest.approx(2.0)


def test_training_sigma_is_lognormal_and_deterministic():
    sigma = sample_training_sigma(200_000, generator=torch.Generator().manual_seed(0))
    assert sigma.shape == (200_000,) and sigma.dtype == torch.float32
    assert torch.all(sigma > 0)
    log_sigma = sigma.double().log()
    assert log_sigma.mean().item() == pytest.approx(0.7, abs=0.02)
    assert log_sigma.std().item() == pytest.approx(1.6, abs=0.02)
    again = sample_training_sigma(8, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again, sample_training_sigma(8, generator=torch.Generator().manual_seed(3)))
    other = sample_training_sigma(8, p_mean=0.0, p_std=0.5,
                                  generator=torch.Generator().manual_seed(3))
    assert not torch.equal(again, other)


@pytest.mark.parametrize('kwargs, match', [
    ({'batch': 0}, 'batch must be an integer >= 1, got 0'),
    ({'batch': 2.0}, 'got 2.0'),
    ({'batch': 4, 'p_std': -1.0}, 'p_std must be finite and >= 0, got -1.0'),
    ({'batch': 4, 'p_mean': float('nan')}, 'p_mean must be finite, got nan'),
])
def test_training_sigma_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sample_training_sigma(**kwargs)


def test_append_dims():
    assert append_dims(torch.ones(3), 5).shape == (3, 1, 1, 1, 1)
    with pytest.raises(ValueError, match='tensor has 2 dims, target 1'):
        append_dims(torch.ones(2, 2), 1)
