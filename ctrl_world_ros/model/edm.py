"""EDM noise-level math for the Ctrl-World / SVD v-parameterisation (Karras et al. 2022).

A noisy sample at noise level ``sigma`` is ``x = x0 + sigma * eps`` with ``eps ~ N(0, I)``
(variance-exploding, no rescaling of ``x0``). The network ``F`` sees ``c_in * x`` and
``c_noise``; the denoiser is ``D(x; sigma) = c_skip * x + c_out * F(c_in * x; c_noise)``.
The coefficients below are EDM's with ``sigma_data = 1`` and the sign flipped on ``c_out``,
which makes ``F`` a v-prediction (the SVD / Ctrl-World convention).

All functions are pure and broadcast over any shape; sigmas are dimensionless (latent
units). Nothing here draws random numbers except :func:`sample_training_sigma`, which
draws only from the generator it is given.
"""

import math
import numbers
from typing import Optional, Tuple, Union

import torch

SigmaLike = Union[float, torch.Tensor]

#: SVD / Ctrl-World sampling range and Karras schedule exponent.
DEFAULT_SIGMA_MIN = 0.002
DEFAULT_SIGMA_MAX = 700.0
DEFAULT_RHO = 7.0
#: Ctrl-World training noise distribution: ln(sigma) ~ N(P_mean, P_std^2).
DEFAULT_P_MEAN = 0.7
DEFAULT_P_STD = 1.6


def _as_float_tensor(sigma: SigmaLike) -> torch.Tensor:
    tensor = torch.as_tensor(sigma)
    if not torch.is_floating_point(tensor):
        tensor = tensor.to(torch.get_default_dtype())
    return tensor


def append_dims(values: torch.Tensor, ndim: int) -> torch.Tensor:
    """Append trailing singleton dims so ``values`` [B] broadcasts against an ``ndim`` tensor.

    Args:
        values: [B] (or any shape with at most ``ndim`` dims), e.g. per-sample sigmas.
        ndim: the number of dims of the tensor to broadcast against, e.g. ``x.ndim``.

    Returns:
        ``values`` viewed as [B, 1, ..., 1] with ``ndim`` dims.

    """
    missing = ndim - values.ndim
    if missing < 0:
        raise ValueError(f'cannot append dims: tensor has {values.ndim} dims, target {ndim}')
    return values.reshape(values.shape + (1,) * missing)


def edm_preconditioning(
        sigma: SigmaLike) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Return the preconditioning ``(c_skip, c_out, c_in, c_noise)`` for noise level ``sigma``.

    ``c_skip = 1/(s^2+1)``, ``c_out = -s/sqrt(s^2+1)``, ``c_in = 1/sqrt(s^2+1)``,
    ``c_noise = ln(s)/4``; each has the shape of ``sigma`` (any shape, sigma > 0 for a
    finite ``c_noise``).
    """
    s = _as_float_tensor(sigma)
    variance = s * s + 1.0
    c_in = torch.rsqrt(variance)
    c_skip = 1.0 / variance
    c_out = -s * c_in
    c_noise = torch.log(s) / 4.0
    return c_skip, c_out, c_in, c_noise


def denoised_from_model_output(x: torch.Tensor, model_output: torch.Tensor,
                               sigma: SigmaLike) -> torch.Tensor:
    """Return the denoised estimate ``D = c_skip * x + c_out * F`` from the network output F.

    Args:
        x: [B, ...] noisy sample at noise level ``sigma``.
        model_output: [B, ...] the network's v-prediction ``F(c_in * x; c_noise)``.
        sigma: a scalar or [B] noise level (broadcast over the trailing dims of ``x``).

    Returns:
        [B, ...] the x0 estimate, in the dtype of the promoted inputs.

    """
    s = _as_float_tensor(sigma).to(x.device)
    if s.ndim > 0:
        s = append_dims(s, x.ndim)
    c_skip, c_out, _, _ = edm_preconditioning(s)
    return c_skip * x + c_out * model_output


def sample_training_sigma(batch: int, p_mean: float = DEFAULT_P_MEAN,
                          p_std: float = DEFAULT_P_STD,
                          generator: Optional[torch.Generator] = None,
                          device: Optional[Union[str, torch.device]] = None) -> torch.Tensor:
    """Draw [batch] training noise levels, lognormal: ``ln(sigma) ~ N(p_mean, p_std^2)``.

    Draws on ``generator``'s device when a generator is given and no device is named.
    Returns float32 sigmas of shape [batch].
    """
    if isinstance(batch, bool) or not isinstance(batch, numbers.Integral) or batch < 1:
        raise ValueError(f'batch must be an integer >= 1, got {batch!r}')
    if not math.isfinite(p_mean):
        raise ValueError(f'p_mean must be finite, got {p_mean!r}')
    if not (math.isfinite(p_std) and p_std >= 0.0):
        raise ValueError(f'p_std must be finite and >= 0, got {p_std!r}')
    if device is None and generator is not None:
        device = generator.device
    normal = torch.randn(int(batch), generator=generator, device=device, dtype=torch.float32)
    return torch.exp(normal * p_std + p_mean)


def training_loss_weight(sigma: SigmaLike) -> torch.Tensor:
    """Return the EDM loss weight ``(s^2+1)/s^2`` (= 1/c_out^2) for sigma > 0, any shape."""
    s = _as_float_tensor(sigma)
    return (s * s + 1.0) / (s * s)


def karras_sigmas(steps: int, sigma_min: float = DEFAULT_SIGMA_MIN,
                  sigma_max: float = DEFAULT_SIGMA_MAX, rho: float = DEFAULT_RHO,
                  device: Optional[Union[str, torch.device]] = None,
                  dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Return the [steps + 1] Karras sigmas: ``sigma_max`` down to ``sigma_min``, then 0.

    ``sigma_i = (sigma_max^(1/rho) + i/(steps-1) * (sigma_min^(1/rho) - sigma_max^(1/rho)))^rho``
    for ``i < steps`` (just ``sigma_max`` when ``steps == 1``), and ``sigma_steps = 0``.
    Computed in float64, returned in ``dtype`` on ``device``.
    """
    if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 1:
        raise ValueError(f'steps must be an integer >= 1, got {steps!r}')
    if not (math.isfinite(sigma_min) and math.isfinite(sigma_max)
            and 0.0 < sigma_min < sigma_max):
        raise ValueError(
            f'need 0 < sigma_min < sigma_max (finite), got sigma_min={sigma_min!r}, '
            f'sigma_max={sigma_max!r}')
    if not (math.isfinite(rho) and rho > 0.0):
        raise ValueError(f'rho must be finite and > 0, got {rho!r}')
    ramp = torch.linspace(0.0, 1.0, int(steps), dtype=torch.float64)
    max_inv_rho = sigma_max ** (1.0 / rho)
    min_inv_rho = sigma_min ** (1.0 / rho)
    sigmas = (max_inv_rho + ramp * (min_inv_rho - max_inv_rho)) ** rho
    sigmas = torch.cat([sigmas, sigmas.new_zeros(1)])
    return sigmas.to(device=device, dtype=dtype)
