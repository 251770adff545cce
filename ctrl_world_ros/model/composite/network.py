"""The compositing network: a small UNet over the stacked views with a full-resolution head.

Input per frame [C_in, V*H, W] (noisy target, candidates, masks) and one conditioning
vector per frame (its pose token plus the noise level: frame-level conditioning). The
stem downsamples by ``stem_factor`` with a strided convolution; convolutions and the
attention at the coarsest level span the stacked views, so the views are predicted
jointly. A strided transposed convolution brings the decoder's features back to full
resolution, where a small head reads them beside the full-resolution inputs and outputs
one logit per candidate and the generated pixels' denoiser output (3 channels).
"""

from typing import Tuple

import torch
from torch import nn
import torch.nn.functional as F

from ctrl_world_ros.model.composite.config import CompositeConfig

IMAGE_INPUTS = 4
"""RGB inputs of the network: the noisy target and the static, carried, memory candidates."""
MASK_INPUTS = 5
"""Mask inputs: arm now, arm at the target, change gate, memory valid, calibrated."""
POSE_FEATURES = 7 + 7 + 6 + 1
"""Per-frame pose features: target pose, current pose (normalised), delta, frame offset."""


def input_channels(config: CompositeConfig) -> int:
    """Return C_in: the RGB and mask inputs, plus the arm candidate and its mask if offered."""
    return 3 * IMAGE_INPUTS + MASK_INPUTS + (4 if config.use_arm_warp else 0)


def _groups(channels: int) -> int:
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv twice with FiLM from the frame's conditioning vector."""

    def __init__(self, in_channels: int, out_channels: int, token_dim: int) -> None:
        """Build the convolutions and the FiLM projection."""
        super().__init__()
        self.norm1 = nn.GroupNorm(_groups(in_channels), in_channels)
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        self.norm2 = nn.GroupNorm(_groups(out_channels), out_channels)
        self.film = nn.Linear(token_dim, 2 * out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.skip = (nn.Conv2d(in_channels, out_channels, 1) if in_channels != out_channels
                     else nn.Identity())
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)

    def forward(self, x: torch.Tensor, token: torch.Tensor) -> torch.Tensor:
        """Map x [N, C_in, h, w] with token [N, D] to [N, C_out, h, w]."""
        h = self.conv1(F.silu(self.norm1(x)))
        scale, shift = self.film(token)[:, :, None, None].chunk(2, dim=1)
        h = F.silu(self.norm2(h) * (1 + scale) + shift)
        return self.skip(x) + self.conv2(h)


class SelfAttention(nn.Module):
    """Multi-head self-attention over all cells of the coarsest grid (every view)."""

    def __init__(self, channels: int, heads: int) -> None:
        """Build the projections."""
        super().__init__()
        self.norm = nn.GroupNorm(_groups(channels), channels)
        self.attention = nn.MultiheadAttention(channels, heads, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map x [N, C, h, w] to the same shape (residual)."""
        n, c, h, w = x.shape
        tokens = self.norm(x).flatten(2).transpose(1, 2)
        out, _ = self.attention(tokens, tokens, tokens, need_weights=False)
        return x + out.transpose(1, 2).reshape(n, c, h, w)


class CompositeNetwork(nn.Module):
    """The UNet: [N, C_in, V*H, W] + features [N, POSE_FEATURES] + c_noise [N]."""

    def __init__(self, config: CompositeConfig) -> None:
        """Build the layers for ``config``."""
        super().__init__()
        self.config = config
        w0, w1, w2 = config.widths
        factor = config.stem_factor
        dim = config.token_dim
        channels = input_channels(config)
        self.token = nn.Sequential(nn.Linear(POSE_FEATURES + 1, dim), nn.SiLU(),
                                   nn.Linear(dim, dim), nn.SiLU())
        # A strided conv = pixel-unshuffle by ``factor`` + a 1x1 conv (one oneDNN call).
        self.stem = nn.Conv2d(channels, w0, factor, stride=factor)
        self.enc0 = ResBlock(w0, w0, dim)
        self.down1 = nn.Conv2d(w0, w1, 3, stride=2, padding=1)
        self.enc1 = ResBlock(w1, w1, dim)
        self.down2 = nn.Conv2d(w1, w2, 3, stride=2, padding=1)
        self.mid1 = ResBlock(w2, w2, dim)
        self.attention = SelfAttention(w2, config.attention_heads)
        self.mid2 = ResBlock(w2, w2, dim)
        self.up1 = nn.Conv2d(w2, w1, 3, padding=1)
        self.dec1 = ResBlock(2 * w1, w1, dim)
        self.up0 = nn.Conv2d(w1, w0, 3, padding=1)
        self.dec0 = ResBlock(2 * w0, w0, dim)
        self.out = nn.ConvTranspose2d(w0, config.head_channels, factor, stride=factor)
        head = config.head_channels
        self.head_mix = nn.Conv2d(head + channels, 2 * head, 1)
        self.head_out = nn.Conv2d(2 * head, len(config.candidates) + 3, 3, padding=1)
        nn.init.zeros_(self.head_out.weight)
        nn.init.zeros_(self.head_out.bias)
        # NHWC convolutions are about twice as fast on CPU (oneDNN).
        self.to(memory_format=torch.channels_last)

    def condition(self, inputs: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return the layers' share of the inputs that stay fixed while a chunk is denoised.

        The stem and the head's first convolution are linear in their inputs, so the part
        of them that reads the candidates and masks is computed once per chunk.

        Args:
            inputs: [N, C_in - 3, V*H, W], every input but the noisy target.

        Returns:
            The stem's share [N, w0, V*H / f, W / f] and the head's [N, 2 head, V*H, W]
            (channels-last tensors, as the network's output).

        """
        inputs = inputs.contiguous(memory_format=torch.channels_last)
        head = self.config.head_channels
        stem = F.conv2d(inputs, self.stem.weight[:, 3:], self.stem.bias,
                        stride=self.config.stem_factor)
        mix = F.conv2d(inputs, self.head_mix.weight[:, head + 3:], self.head_mix.bias)
        return stem, mix

    def forward(self, noisy: torch.Tensor, conditioned: Tuple[torch.Tensor, torch.Tensor],
                features: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
        """Return [N, K + 3, V*H, W]: the K candidates' logits, then the generated F.

        Args:
            noisy: [N, 3, V*H, W] the scaled noisy target (first of the C_in inputs,
                :func:`input_channels`).
            conditioned: :meth:`condition` of the other inputs.
            features: [N, POSE_FEATURES] per-frame pose features.
            c_noise: [N] EDM noise conditioning ln(sigma) / 4.

        """
        stem_share, mix_share = conditioned
        head = self.config.head_channels
        token = self.token(torch.cat([features, c_noise[:, None]], dim=1))
        noisy = noisy.contiguous(memory_format=torch.channels_last)
        stem = F.conv2d(noisy, self.stem.weight[:, :3], None,
                        stride=self.config.stem_factor) + stem_share
        x0 = self.enc0(stem, token)
        x1 = self.enc1(self.down1(x0), token)
        x2 = self.mid1(self.down2(x1), token)
        x2 = self.mid2(self.attention(x2), token)
        u1 = self.up1(F.interpolate(x2, scale_factor=2.0, mode='nearest'))
        u1 = self.dec1(torch.cat([u1, x1], dim=1), token)
        u0 = self.up0(F.interpolate(u1, scale_factor=2.0, mode='nearest'))
        u0 = self.dec0(torch.cat([u0, x0], dim=1), token)
        features_full = self.out(F.silu(u0))
        weight = self.head_mix.weight
        mixed = F.silu(F.conv2d(features_full, weight[:, :head])
                       + F.conv2d(noisy, weight[:, head:head + 3]) + mix_share)
        return self.head_out(mixed)
