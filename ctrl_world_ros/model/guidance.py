"""Classifier-free guidance with a per-frame linear ramp (Ctrl-World / SVD style).

The guidance weight rises linearly over the generated frames, ``w = linspace(min, max, F)``
(the first generated frame gets ``min``, the last ``max``), and the guided estimate is
``x0 = x0_u + w[f] * (x0_c - x0_u)`` per frame ``f``.

Where it is applied: the reference pipeline combines the two branches on the raw network
output (the v-prediction ``F``) before the scheduler turns it into ``x0``; here it is applied
to the denoised ``x0``. Both are the same: for one noise level both branches share ``x`` and
``(c_skip, c_out)``, so ``D_u + w (D_c - D_u) = c_skip x + c_out (F_u + w (F_c - F_u))`` (the
``c_skip x`` terms cancel in the difference). ``test_sampler.py`` checks it numerically.
"""

import dataclasses
import math
import numbers
from typing import Any, Callable, Mapping, Optional, Union

import torch

#: ``denoise(x [B, F, ...], sigma [B], cond) -> x0 [B, F, ...]``.
DenoiseFn = Callable[[torch.Tensor, torch.Tensor, Any], torch.Tensor]

CFG_MODES = ('batched', 'separate')


def guidance_ramp(num_frames: int, min_scale: float, max_scale: float,
                  device: Optional[Union[str, torch.device]] = None,
                  dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Return the [num_frames] per-frame guidance weights ``linspace(min_scale, max_scale)``.

    A single frame gets ``min_scale`` (as ``torch.linspace`` does).
    """
    if isinstance(num_frames, bool) or not isinstance(num_frames, numbers.Integral) \
            or num_frames < 1:
        raise ValueError(f'num_frames must be an integer >= 1, got {num_frames!r}')
    for name, value in (('min_scale', min_scale), ('max_scale', max_scale)):
        if not math.isfinite(float(value)):
            raise ValueError(f'{name} must be finite, got {value!r}')
    return torch.linspace(float(min_scale), float(max_scale), int(num_frames),
                          device=device, dtype=dtype)


def is_unguided(min_scale: float, max_scale: float) -> bool:
    """Return True when every frame's weight is 1: guidance is just the conditional model."""
    return float(min_scale) == 1.0 and float(max_scale) == 1.0


def apply_guidance(uncond_out: torch.Tensor, cond_out: torch.Tensor,
                   weights: torch.Tensor) -> torch.Tensor:
    """Combine the branches: ``uncond_out + w[f] * (cond_out - uncond_out)``.

    Args:
        uncond_out: [B, F, ...] unconditional estimate (x0 or network output).
        cond_out: [B, F, ...] conditional estimate, same shape.
        weights: [F] per-frame guidance weights (see :func:`guidance_ramp`).

    Returns:
        [B, F, ...] the guided estimate.

    """
    if uncond_out.shape != cond_out.shape:
        raise ValueError(f'branch shapes differ: uncond {tuple(uncond_out.shape)}, '
                         f'cond {tuple(cond_out.shape)}')
    if cond_out.ndim < 2 or weights.shape != (cond_out.shape[1],):
        raise ValueError(f'weights of shape {tuple(weights.shape)} do not match the frame dim '
                         f'of an output of shape {tuple(cond_out.shape)} (expected [B, F, ...])')
    w = weights.to(device=cond_out.device, dtype=cond_out.dtype)
    w = w.reshape((1, -1) + (1,) * (cond_out.ndim - 2))
    return uncond_out + w * (cond_out - uncond_out)


def concat_batch(first: Any, second: Any, batch: int, where: str = 'cond') -> Any:
    """Concatenate two condition structures along the leading batch dim (``first`` first).

    Tensors ([batch, ...] each) are concatenated to [2 * batch, ...]; mappings, lists,
    tuples and dataclass instances are handled field by field; ``None`` and other values
    must be equal in both and are passed through.
    """
    if isinstance(first, torch.Tensor) or isinstance(second, torch.Tensor):
        if not (isinstance(first, torch.Tensor) and isinstance(second, torch.Tensor)):
            raise ValueError(f'{where}: a tensor in one condition and a {type(second).__name__} '
                             f'/ {type(first).__name__} in the other')
        for tensor in (first, second):
            if tensor.ndim < 1 or tensor.shape[0] != batch:
                raise ValueError(f'{where}: tensor of shape {tuple(tensor.shape)} has no leading '
                                 f'batch dim of size {batch}')
        return torch.cat([first, second], dim=0)
    if isinstance(first, Mapping):
        if not isinstance(second, Mapping) or set(first) != set(second):
            raise ValueError(f'{where}: cond and uncond have different keys')
        return {key: concat_batch(first[key], second[key], batch, f'{where}[{key!r}]')
                for key in first}
    if isinstance(first, (list, tuple)):
        if type(first) is not type(second) or len(first) != len(second):
            raise ValueError(f'{where}: cond and uncond sequences differ in type or length')
        items = [concat_batch(a, b, batch, f'{where}[{i}]')
                 for i, (a, b) in enumerate(zip(first, second))]
        return type(first)(items) if not hasattr(first, '_fields') else type(first)(*items)
    if dataclasses.is_dataclass(first) and not isinstance(first, type):
        if type(first) is not type(second):
            raise ValueError(f'{where}: cond is a {type(first).__name__}, uncond a '
                             f'{type(second).__name__}')
        changes = {field.name: concat_batch(getattr(first, field.name),
                                            getattr(second, field.name), batch,
                                            f'{where}.{field.name}')
                   for field in dataclasses.fields(first) if field.init}
        return dataclasses.replace(first, **changes)
    if first != second:
        raise ValueError(f'{where}: non-tensor values differ between cond and uncond '
                         f'({first!r} vs {second!r}); use cfg_mode="separate"')
    return first


class GuidedDenoiser:
    """Classifier-free-guided denoiser ``(x [B, F, ...], sigma [B]) -> x0 [B, F, ...]``.

    Wraps a conditional denoiser ``denoise_fn(x, sigma, cond)``. With both scales equal to
    1 it calls ``denoise_fn(x, sigma, cond)`` once and never touches ``uncond``. Otherwise
    ``mode='batched'`` runs ONE forward on the batch ``[uncond; cond]`` (unconditional half
    first, as the reference does) and splits it; ``mode='separate'`` runs two forwards
    (unconditional, then conditional). Frame weights: :func:`guidance_ramp` over dim 1 of x.
    """

    def __init__(self, denoise_fn: DenoiseFn, cond: Any = None, uncond: Any = None,
                 min_scale: float = 1.0, max_scale: float = 1.0, mode: str = 'batched'):
        """Store the denoiser, the two conditions and the guidance settings (validated)."""
        if not callable(denoise_fn):
            raise ValueError(f'denoise_fn must be callable, got {denoise_fn!r}')
        if mode not in CFG_MODES:
            raise ValueError(f'mode must be one of {CFG_MODES}, got {mode!r}')
        guidance_ramp(1, min_scale, max_scale)  # validates the scales
        self.denoise_fn = denoise_fn
        self.cond = cond
        self.uncond = uncond
        self.min_scale = float(min_scale)
        self.max_scale = float(max_scale)
        self.mode = mode
        if not self.unguided and uncond is None:
            raise ValueError(
                f'guidance scales ({self.min_scale}, {self.max_scale}) need an unconditional '
                'condition: pass uncond, or set both scales to 1')

    @property
    def unguided(self) -> bool:
        """Return True when guidance is off (both scales 1): one conditional forward per call."""
        return is_unguided(self.min_scale, self.max_scale)

    @property
    def forwards_per_call(self) -> int:
        """Return the number of ``denoise_fn`` calls one evaluation makes (1 or 2)."""
        return 2 if (not self.unguided and self.mode == 'separate') else 1

    def weights(self, num_frames: int, device: Optional[Union[str, torch.device]] = None,
                dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Return the [num_frames] per-frame guidance weights."""
        return guidance_ramp(num_frames, self.min_scale, self.max_scale, device, dtype)

    def __call__(self, x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """Return the guided x0 [B, F, ...] for the noisy x [B, F, ...] at sigma [B]."""
        if self.unguided:
            return self.denoise_fn(x, sigma, self.cond)
        if x.ndim < 2:
            raise ValueError(f'guided denoising needs x of shape [B, F, ...], got '
                             f'{tuple(x.shape)}')
        batch = x.shape[0]
        if self.mode == 'batched':
            both = self.denoise_fn(torch.cat([x, x]), torch.cat([sigma, sigma]),
                                   concat_batch(self.uncond, self.cond, batch))
            if both.shape[0] != 2 * batch:
                raise ValueError(f'denoise_fn returned batch {both.shape[0]} for an input batch '
                                 f'of {2 * batch}')
            x0_uncond, x0_cond = both[:batch], both[batch:]
        else:
            x0_uncond = self.denoise_fn(x, sigma, self.uncond)
            x0_cond = self.denoise_fn(x, sigma, self.cond)
        # combine in at least the precision of x (the float32 ODE state under autocast)
        dtype = torch.promote_types(x0_cond.dtype, x.dtype)
        x0_uncond, x0_cond = x0_uncond.to(dtype), x0_cond.to(dtype)
        weights = self.weights(x.shape[1], device=x0_cond.device, dtype=dtype)
        return apply_guidance(x0_uncond, x0_cond, weights)
