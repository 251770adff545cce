"""Frame-level cross-attention for the stock diffusers spatio-temporal UNet.

The world model passes ``encoder_hidden_states`` of shape [B, F, D] (one pose token per
frame) to diffusers' ``UNetSpatioTemporalConditionModel``, which repeats it per frame to
[B*F, F, D]: row ``i`` holds all F tokens of sample ``i // F`` and belongs to frame
``i % F``. The official Ctrl-World code instead vendors the UNet and reshapes the tokens to
[B*F, 1, D], so that

* each frame's spatial cross-attention (``transformer_blocks.*.attn2``) sees only its own
  token, and
* the temporal cross-attention (``temporal_transformer_blocks.*.attn2``) gets diffusers'
  ``time_context``, built from the first frame's row of every sample: with one token per
  row that is the token of frame 0 (the oldest history frame), for every frame and pixel.

The processors below reproduce both on the stock UNet. With a single key the softmax
weight is exactly 1, so the attention output is the projected value of that token,
broadcast over the queries: the query and key projections drop out (and are skipped).
"""

from typing import Dict, Optional

import torch
from torch import nn

SPATIAL_SUFFIX = 'attn2.processor'
TEMPORAL_MARKER = 'temporal_transformer_blocks'


def _single_token_attention(attn: nn.Module, hidden_states: torch.Tensor,
                            token: torch.Tensor) -> torch.Tensor:
    """Cross-attention of queries [R, L, C] to one key/value token [R, 1, D] -> [R, L, C]."""
    if hidden_states.ndim != 3:
        raise ValueError(f'frame cross-attention expects hidden states [R, L, C], got '
                         f'{tuple(hidden_states.shape)}')
    residual = hidden_states
    if attn.norm_cross:
        token = attn.norm_encoder_hidden_states(token)
    value = attn.to_v(token)
    out = attn.to_out[0](value)
    out = attn.to_out[1](out)
    out = out.to(hidden_states.dtype).expand(-1, hidden_states.shape[1], -1)
    if attn.residual_connection:
        out = out + residual
    return out / attn.rescale_output_factor


class FrameTokenAttnProcessor:
    """Spatial cross-attention: row ``i`` of [B*F, L, C] attends only to token ``i % F``.

    ``encoder_hidden_states`` is diffusers' per-frame repeat [B*F, F, D] of the tokens.
    """

    def __call__(self, attn: nn.Module, hidden_states: torch.Tensor,
                 encoder_hidden_states: Optional[torch.Tensor] = None,
                 attention_mask: Optional[torch.Tensor] = None,
                 temb: Optional[torch.Tensor] = None, **kwargs) -> torch.Tensor:
        """Return the attention output [B*F, L, C]."""
        tokens = _checked_tokens(encoder_hidden_states, attention_mask, hidden_states)
        rows, num_frames = tokens.shape[:2]
        if rows % num_frames:
            raise ValueError(f'spatial cross-attention got {rows} rows for {num_frames} '
                             f'frame tokens; rows must be batch x frames')
        index = torch.arange(rows, device=tokens.device) % num_frames
        own = tokens[torch.arange(rows, device=tokens.device), index][:, None, :]
        return _single_token_attention(attn, hidden_states, own)


class FirstFrameTokenAttnProcessor:
    """Temporal cross-attention as in the official model: attend to frame 0's token only.

    ``encoder_hidden_states`` is diffusers' ``time_context`` [B*h*w, F, D] (the F tokens of
    each sample); the official [B*F, 1, D] layout leaves only token 0 there.
    """

    def __call__(self, attn: nn.Module, hidden_states: torch.Tensor,
                 encoder_hidden_states: Optional[torch.Tensor] = None,
                 attention_mask: Optional[torch.Tensor] = None,
                 temb: Optional[torch.Tensor] = None, **kwargs) -> torch.Tensor:
        """Return the attention output [B*h*w, F, C]."""
        tokens = _checked_tokens(encoder_hidden_states, attention_mask, hidden_states)
        return _single_token_attention(attn, hidden_states, tokens[:, :1])


def _checked_tokens(tokens: Optional[torch.Tensor], mask: Optional[torch.Tensor],
                    hidden_states: torch.Tensor) -> torch.Tensor:
    if tokens is None or tokens.ndim != 3:
        shape = None if tokens is None else tuple(tokens.shape)
        raise ValueError(f'frame cross-attention needs tokens [R, F, D], got {shape}')
    if mask is not None:
        raise ValueError('frame cross-attention does not take an attention mask')
    if tokens.shape[0] != hidden_states.shape[0]:
        raise ValueError(f'{tokens.shape[0]} token rows for {hidden_states.shape[0]} '
                         f'hidden-state rows')
    return tokens


def frame_attention_processors(unet: nn.Module) -> Dict[str, object]:
    """Return the full processor map of ``unet`` with every cross-attention replaced.

    Spatial ``attn2`` modules get :class:`FrameTokenAttnProcessor`, temporal ones
    :class:`FirstFrameTokenAttnProcessor`; self-attention keeps its current processor.
    """
    processors = dict(unet.attn_processors)
    spatial, temporal = FrameTokenAttnProcessor(), FirstFrameTokenAttnProcessor()
    for name in processors:
        if name.endswith(SPATIAL_SUFFIX):
            processors[name] = temporal if TEMPORAL_MARKER in name else spatial
    return processors


def install_frame_attention(unet: nn.Module) -> int:
    """Install the frame-level processors on ``unet`` (in place); return how many attn2."""
    processors = frame_attention_processors(unet)
    unet.set_attn_processor(processors)
    return sum(isinstance(p, (FrameTokenAttnProcessor, FirstFrameTokenAttnProcessor))
               for p in processors.values())
