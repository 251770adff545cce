"""Training the frame autoencoder of a small world model on cached frames.

The small configs use a plain KL autoencoder (``VAEConfig.kind == 'kl'``) that is trained
here, per view, on the frame cache: loss = L1 + MSE of the reconstruction of the
posterior sample + ``kl_weight`` * KL. With ``detail_weight`` > 0 both reconstruction
terms weight each pixel by ``1 + detail_weight * d / mean(d)``, where ``d`` is how far the
pixel is from its 5x5 neighbourhood's mean (largest over channels; :func:`detail_weights`):
small objects (a simulator block is 2-3 pixels at 64x96) and edges then count for more
than the flat table a plain mean is dominated by. Afterwards the latent scaling factor is set to
1 / std of the posterior means, so the diffusion model sees unit-variance latents (the
EDM preconditioning assumes ``sigma_data = 1``). The SVD VAE is never retrained here.
"""

from dataclasses import dataclass, replace
import math
from typing import Callable, Dict, Optional

import numpy as np
import torch
from tqdm import tqdm

from ctrl_world_ros.data.frame_cache import FrameCache
from ctrl_world_ros.model.world_model import CtrlWorldModel


@dataclass(frozen=True)
class VAETrainConfig:
    """Settings of the autoencoder training.

    Attributes:
        steps: optimiser steps.
        batch_size: single-view images per step.
        learning_rate: AdamW peak learning rate (linear warm-up, cosine decay to 10%).
        warmup_steps: warm-up steps.
        weight_decay: AdamW weight decay.
        kl_weight: weight of the KL term.
        grad_clip: gradient norm clip.
        seed: sampling and initialisation seed.
        scale_samples: images used to measure the latent scaling factor.
        detail_weight: extra weight of detailed pixels in the reconstruction loss (0: a
            plain mean; see the module doc).

    """

    steps: int = 2000
    batch_size: int = 32
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 0.0
    kl_weight: float = 1e-6
    grad_clip: float = 1.0
    seed: int = 0
    scale_samples: int = 2048
    detail_weight: float = 0.0

    def __post_init__(self) -> None:
        """Validate the fields."""
        for name in ('steps', 'batch_size', 'scale_samples'):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f'{name} must be an int >= 1, got {getattr(self, name)!r}')
        for name in ('learning_rate', 'grad_clip'):
            if not getattr(self, name) > 0:
                raise ValueError(f'{name} must be > 0, got {getattr(self, name)!r}')
        for name in ('warmup_steps', 'weight_decay', 'kl_weight', 'detail_weight'):
            if getattr(self, name) < 0:
                raise ValueError(f'{name} must be >= 0, got {getattr(self, name)!r}')


def learning_rate_at(step: int, peak: float, warmup: int, total: int,
                     cycle: int = 0) -> float:
    """Return the learning rate of ``step``: linear warm-up, cosine decay to 10% of peak.

    With ``cycle`` > 0 the schedule restarts (warm-up included) every ``cycle`` steps
    (cosine with warm restarts, SGDR); ``total`` is then unused.
    """
    if cycle:
        step, total = step % cycle, cycle
    if warmup and step < warmup:
        return peak * (step + 1) / warmup
    progress = min(max((step - warmup) / max(total - warmup, 1), 0.0), 1.0)
    return peak * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def detail_weights(images: torch.Tensor, detail_weight: float) -> torch.Tensor:
    """Return per-pixel loss weights [B, 1, H, W] of images [B, 3, H, W] (see module doc).

    The weights of an image with any detail average to 1 + ``detail_weight`` (the loss
    scale does not depend on how detailed it is); a flat image weighs 1 everywhere.
    """
    blurred = torch.nn.functional.avg_pool2d(images, 5, stride=1, padding=2,
                                             count_include_pad=False)
    detail = (images - blurred).abs().amax(dim=1, keepdim=True)  # [B, 1, H, W]
    detail = detail / detail.mean(dim=(2, 3), keepdim=True).clamp_min(1e-6)
    return 1.0 + detail_weight * detail


def _sample_views(frames: FrameCache, rows: np.ndarray, rng: np.random.Generator,
                  count: int) -> torch.Tensor:
    """Return ``count`` random single views [count, 3, H, W] in [-1, 1] from ``rows``."""
    picked = np.sort(rng.choice(rows, size=count, replace=len(rows) < count))
    views = rng.integers(0, frames.frames.shape[1], size=count)
    images = np.stack([frames.frames[row, view] for row, view in zip(picked, views)])
    return torch.from_numpy(images).permute(0, 3, 1, 2).float() / 127.5 - 1.0


def train_vae(model: CtrlWorldModel, frames: FrameCache, config: VAETrainConfig,
              split: Optional[str] = 'train', progress: bool = True,
              log: Optional[Callable[[Dict], None]] = None) -> CtrlWorldModel:
    """Train ``model``'s VAE on the cached frames; return the model with the new scale.

    Returns a new :class:`CtrlWorldModel` whose config carries the measured scaling
    factor, holding the trained VAE and ``model``'s other weights.
    """
    if model.config.vae.kind != 'kl':
        raise ValueError(f'only the small KL autoencoder is trained here, the config has '
                         f'{model.config.vae.kind!r}')
    episodes = frames.episodes_of_split(split)
    if not episodes:
        raise ValueError(f'the frame cache has no {split!r} episodes')
    rows = np.concatenate([np.arange(frames.offsets[e], frames.offsets[e + 1])
                           for e in episodes])
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    vae = model.vae
    vae.requires_grad_(True)
    vae.train()
    optimizer = torch.optim.AdamW(vae.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    bar = tqdm(range(config.steps), desc='train vae', unit='step', disable=not progress)
    for step in bar:
        for group in optimizer.param_groups:
            group['lr'] = learning_rate_at(step, config.learning_rate, config.warmup_steps,
                                           config.steps)
        images = _sample_views(frames, rows, rng, config.batch_size).to(model.device)
        posterior = vae.encode(images).latent_dist
        reconstruction = vae.decode(posterior.sample()).sample
        error = reconstruction - images
        mse = (error ** 2).mean()
        if config.detail_weight:
            weights = detail_weights(images, config.detail_weight)
            loss = ((error.abs() + error ** 2) * weights).mean() / weights.mean()
        else:
            loss = error.abs().mean() + mse
        l1 = error.abs().mean()
        kl = posterior.kl().mean()
        loss = loss + config.kl_weight * kl
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), config.grad_clip)
        optimizer.step()
        psnr = float(10.0 * torch.log10(4.0 / mse.detach().clamp_min(1e-10)))
        bar.set_postfix(l1=f'{l1.item():.4f}', psnr=f'{psnr:.1f}')
        if log is not None:
            log({'stage': 'vae', 'step': step + 1, 'loss': loss.item(), 'l1': l1.item(),
                 'psnr': psnr, 'kl': kl.item(), 'lr': optimizer.param_groups[0]['lr']})
    vae.eval()
    vae.requires_grad_(False)
    scale = measure_scaling_factor(model, frames, rows, rng, config.scale_samples)
    new_config = replace(model.config, vae=replace(model.config.vae, scaling_factor=scale))
    trained = CtrlWorldModel(new_config)
    trained.load_state_dict(model.state_dict())
    return trained.to(model.device)


def measure_scaling_factor(model: CtrlWorldModel, frames: FrameCache, rows: np.ndarray,
                           rng: np.random.Generator, count: int) -> float:
    """Return 1 / std of the VAE posterior means over ``count`` random cached views."""
    means = []
    with torch.no_grad():
        for start in range(0, count, 256):
            images = _sample_views(frames, rows, rng, min(256, count - start))
            means.append(model.vae.encode(images.to(model.device)).latent_dist.mode().cpu())
    std = float(torch.cat(means).std())
    if not std > 0:
        raise ValueError('the VAE latents have zero spread; the autoencoder collapsed')
    return 1.0 / std
