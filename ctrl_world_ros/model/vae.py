"""Frame autoencoder: build the diffusers VAE of a :class:`VAEConfig`, encode and decode.

Images here are RGB in [-1, 1], [N, 3, H, W]; latents are the VAE latents multiplied by the
config's ``scaling_factor`` (the space the diffusion model works in), [N, C, h, w] with
``h = H / f``, ``w = W / f`` and ``f = 2 ** (len(block_out_channels) - 1)``.
"""

from typing import Optional

from diffusers import AutoencoderKL, AutoencoderKLTemporalDecoder
import torch
from torch import nn

from ctrl_world_ros.model.config import VAEConfig


def build_vae(config: VAEConfig) -> nn.Module:
    """Return a randomly initialised diffusers autoencoder for ``config``."""
    levels = len(config.block_out_channels)
    down = ('DownEncoderBlock2D',) * levels
    if config.kind == 'svd_temporal':
        return AutoencoderKLTemporalDecoder(
            in_channels=3, out_channels=3, down_block_types=down,
            block_out_channels=config.block_out_channels,
            layers_per_block=config.layers_per_block, latent_channels=config.latent_channels,
            sample_size=config.sample_size, scaling_factor=config.scaling_factor)
    return AutoencoderKL(
        in_channels=3, out_channels=3, down_block_types=down,
        up_block_types=('UpDecoderBlock2D',) * levels,
        block_out_channels=config.block_out_channels,
        layers_per_block=config.layers_per_block, latent_channels=config.latent_channels,
        norm_num_groups=config.norm_num_groups, sample_size=config.sample_size,
        scaling_factor=config.scaling_factor,
        mid_block_add_attention=config.mid_block_attention)


def encode_images(vae: nn.Module, config: VAEConfig, images: torch.Tensor,
                  generator: Optional[torch.Generator] = None,
                  sample: bool = False) -> torch.Tensor:
    """Encode images [N, 3, H, W] in [-1, 1] to scaled latents [N, C, H/f, W/f].

    Returns the posterior mean, or a posterior sample drawn with ``generator`` when
    ``sample`` is True (the reference samples).
    """
    images = images.to(dtype=vae.dtype)
    posterior = vae.encode(images).latent_dist
    latents = posterior.sample(generator=generator) if sample else posterior.mode()
    return latents * config.scaling_factor


def decode_latents(vae: nn.Module, config: VAEConfig, latents: torch.Tensor,
                   num_frames: int) -> torch.Tensor:
    """Decode scaled latents [N, C, h, w] to images [N, 3, h*f, w*f] in about [-1, 1].

    ``N`` is ``clips * num_frames``, clip-major: the SVD temporal decoder mixes the
    ``num_frames`` consecutive frames of each clip; the plain KL decoder ignores clips.
    """
    if latents.shape[0] % num_frames:
        raise ValueError(f'{latents.shape[0]} latents do not split into clips of '
                         f'{num_frames} frames')
    unscaled = latents.to(dtype=vae.dtype) / config.scaling_factor
    if config.kind == 'svd_temporal':
        return vae.decode(unscaled, num_frames=num_frames).sample
    return vae.decode(unscaled).sample
