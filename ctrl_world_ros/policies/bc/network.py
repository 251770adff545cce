"""The BC network: views, joints and instruction -> a chunk of DROID actions.

:class:`BCNetwork` maps one observation to a chunk of DROID actions:

- each view, resized to ``image_height x image_width`` (cv2 area interpolation), goes
  through one conv encoder shared by the views (stride-2 3x3 convs, GroupNorm, SiLU); a
  learned per-view embedding is added after the first stage so the shared encoder can
  tell the views apart; the last feature map is summarised by its spatial-softmax
  keypoints (expected x, y per channel) and its mean, then projected to
  ``view_features`` values per view;
- the joints are normalised as ``(q - DROID reset pose) / JOINT_SCALE`` and the gripper
  as ``2 g - 1``; with ``flange_input`` the flange pose from the joints (forward
  kinematics: position / PLANE_SCALE and the rotation's first two columns) joins them;
- the instruction is a bag of words: lower-case words looked up in ``vocabulary``
  (unknown words map to an ``<unk>`` token), embedded and mean-pooled; with ``film``
  it also scales and shifts the features of every conv stage;
- with ``blob_features``, the colour-blob features of the views
  (:mod:`~ctrl_world_ros.policies.blob_features`: per view, colour and blob slot the
  centroid, size and presence of the largest blobs, computed from the full-resolution
  images) join the input; ``use_images=False`` drops the conv encoder (features only);
  ``blob_heads`` instruction-driven colour selections are added: each head turns the
  instruction embedding into softmax weights over the colours and appends the weighted
  mean of the colours' blob features (e.g. "the red block" selects red's features);
- an MLP on the concatenation predicts ``chunk`` actions: 7 velocities through tanh
  (in [-1, 1]) and the gripper position through a sigmoid (0 open .. 1 closed).

The configuration and tokens: :mod:`~ctrl_world_ros.policies.bc.config`; the policy:
:mod:`~ctrl_world_ros.policies.bc.policy`.
"""

from typing import Optional, Tuple

import numpy as np
import torch

from ctrl_world_ros.policies.base import ACTION_DIM
from ctrl_world_ros.policies.bc.config import BCConfig, PAD_TOKEN
from ctrl_world_ros.policies.blob_features import PLANE_SCALE
from ctrl_world_ros.robot.description import ARM_DOF, DROID_RESET_POSE
from ctrl_world_ros.robot.kinematics import ForwardKinematics

JOINT_SCALE = 0.5
"""Joint normalisation: (q - DROID reset pose) / JOINT_SCALE, rad."""

FLANGE_FEATURES = 9
"""Inputs of ``flange_input``: position (3) and the rotation's first two columns (6)."""


def images_to_tensor(images: np.ndarray) -> torch.Tensor:
    """Return uint8 views [B, V, H, W, 3] as float [B, V, 3, H, W] in [0, 1]."""
    array = torch.from_numpy(np.ascontiguousarray(images))
    return array.permute(0, 1, 4, 2, 3).float().div_(255.0)


class _SpatialSummary(torch.nn.Module):
    """Feature map [N, C, h, w] -> spatial-softmax keypoints and mean, [N, 3 C]."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        count, channels, height, width = features.shape
        weights = torch.softmax(features.flatten(2), dim=-1).view(count, channels, height,
                                                                  width)
        ys = torch.linspace(-1.0, 1.0, height, dtype=features.dtype, device=features.device)
        xs = torch.linspace(-1.0, 1.0, width, dtype=features.dtype, device=features.device)
        x = (weights.sum(2) * xs).sum(-1)
        y = (weights.sum(3) * ys).sum(-1)
        return torch.cat([x, y, features.mean((2, 3))], dim=1)


class BCNetwork(torch.nn.Module):
    """Views, joints, gripper and instruction tokens -> a chunk of DROID actions.

    Args:
        config: the architecture (validated).

    """

    def __init__(self, config: BCConfig) -> None:
        """Build the layers of ``config`` (weights initialised by torch's global RNG)."""
        super().__init__()
        if not isinstance(config, BCConfig):
            raise ValueError(f'config must be a BCConfig, got {config!r}')
        self.config = config
        self.register_buffer('joint_center', torch.tensor(np.array(DROID_RESET_POSE),
                                                          dtype=torch.float32),
                             persistent=False)
        stages = []
        previous = 3
        for channels in config.channels if config.use_images else ():
            groups = next(g for g in (8, 4, 2, 1) if channels % g == 0)
            stages.append(torch.nn.Sequential(
                torch.nn.Conv2d(previous, channels, 3, stride=2, padding=1),
                torch.nn.GroupNorm(groups, channels)))
            previous = channels
        self.stages = torch.nn.ModuleList(stages)
        self.view_embedding = self.film = self.view_projection = None
        if config.use_images:
            self.view_embedding = torch.nn.Embedding(len(config.views), config.channels[0])
            torch.nn.init.normal_(self.view_embedding.weight, std=0.1)
            self.film = torch.nn.ModuleList(
                torch.nn.Linear(config.word_dim, 2 * channels) for channels in config.channels
            ) if config.film else None
            for layer in self.film or ():  # start as the identity: scale 1, shift 0
                torch.nn.init.zeros_(layer.weight)
                torch.nn.init.zeros_(layer.bias)
            self.view_projection = torch.nn.Linear(3 * previous, config.view_features)
        self.summary = _SpatialSummary()
        self.word_embedding = torch.nn.Embedding(len(config.vocabulary) + 2, config.word_dim,
                                                 padding_idx=PAD_TOKEN)
        image_features = len(config.views) * config.view_features if config.use_images else 0
        self.color_heads = torch.nn.Linear(config.word_dim, config.blob_heads
                                           * len(config.blob_colors)) \
            if config.blob_heads else None
        selected = config.blob_heads * config.blob_dim // len(config.blob_colors)
        self.kinematics = ForwardKinematics(dtype=torch.float32) if config.flange_input \
            else None
        fused = (image_features + config.blob_dim + selected + ARM_DOF + 1 + config.word_dim
                 + (FLANGE_FEATURES if config.flange_input else 0))
        self.head = torch.nn.Sequential(
            torch.nn.LayerNorm(fused), torch.nn.Linear(fused, config.hidden), torch.nn.SiLU(),
            torch.nn.Linear(config.hidden, config.hidden), torch.nn.SiLU(),
            torch.nn.Linear(config.hidden, config.chunk * ACTION_DIM))

    def parameter_count(self) -> int:
        """Return the number of parameters."""
        return sum(p.numel() for p in self.parameters())

    def encode_views(self, images: torch.Tensor, words: torch.Tensor) -> torch.Tensor:
        """Return per-view features [B, V * view_features].

        Args:
            images: [B, V, 3, H, W] float in [0, 1].
            words: [B, word_dim] instruction embeddings (:meth:`encode_words`).

        """
        batch, views = images.shape[:2]
        if views != len(self.config.views):
            raise ValueError(f'expected {len(self.config.views)} views, got {views}')
        x = (images.flatten(0, 1) - 0.5) / 0.25
        ids = torch.arange(views, device=images.device).repeat(batch)
        for number, stage in enumerate(self.stages):
            x = stage(x)
            if number == 0:
                x = x + self.view_embedding(ids)[:, :, None, None]
            if self.film is not None:
                scale, shift = self.film[number](words).repeat_interleave(views, 0).chunk(2, 1)
                x = x * (1.0 + scale[:, :, None, None]) + shift[:, :, None, None]
            x = torch.nn.functional.silu(x)
        features = torch.nn.functional.silu(self.view_projection(self.summary(x)))
        return features.view(batch, -1)

    def select_colors(self, blobs: torch.Tensor, words: torch.Tensor) -> torch.Tensor:
        """Return the instruction's colour selections [B, heads * V * blob_count * 4].

        Args:
            blobs: [B, blob_dim] blob features.
            words: [B, word_dim] instruction embeddings (:meth:`encode_words`).

        """
        config = self.config
        colors = len(config.blob_colors)
        per_color = blobs.view(len(blobs), len(config.views), colors, -1)
        weights = torch.softmax(self.color_heads(words).view(len(blobs), -1, colors), dim=-1)
        selected = torch.einsum('bhc,bvcf->bhvf', weights, per_color)
        return selected.flatten(1)

    def encode_words(self, tokens: torch.Tensor) -> torch.Tensor:
        """Return the mean word embedding [B, word_dim] of tokens [B, max_words] (0 = pad)."""
        present = (tokens != PAD_TOKEN).to(self.word_embedding.weight.dtype)
        total = (self.word_embedding(tokens) * present[..., None]).sum(1)
        return total / present.sum(1, keepdim=True).clamp(min=1.0)

    def heads(self, images: Optional[torch.Tensor], joints: torch.Tensor,
              gripper: torch.Tensor, tokens: torch.Tensor,
              blobs: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return velocities [B, chunk, 7] in [-1, 1] and gripper logits [B, chunk].

        Args:
            images: [B, V, 3, H, W] float in [0, 1], views in ``config.views`` order
                (ignored, may be None, without ``use_images``).
            joints: [B, 7] joint positions, rad.
            gripper: [B] gripper positions, 0 open .. 1 closed.
            tokens: [B, max_words] int64 instruction tokens (:meth:`BCConfig.tokens`).
            blobs: [B, blob_dim] blob features (:meth:`BCConfig.blobs`); needed with
                ``blob_features``, else ignored.

        """
        flange = None
        if self.kinematics is not None:
            with torch.no_grad():
                matrix = self.kinematics.flange_matrix(joints.float()).to(joints.dtype)
            flange = torch.cat([matrix[:, :3, 3] / PLANE_SCALE,
                                matrix[:, :3, :2].flatten(1)], dim=1)
        joints = (joints - self.joint_center) / JOINT_SCALE
        state = torch.cat([joints, (2.0 * gripper - 1.0)[:, None]], dim=1)
        if flange is not None:
            state = torch.cat([state, flange], dim=1)
        words = self.encode_words(tokens)
        parts = [self.encode_views(images, words)] if self.config.use_images else []
        if self.config.blob_features:
            if blobs is None or tuple(blobs.shape) != (len(joints), self.config.blob_dim):
                raise ValueError(f'expected blob features [{len(joints)}, '
                                 f'{self.config.blob_dim}], got '
                                 f'{None if blobs is None else tuple(blobs.shape)}')
            blobs = blobs.to(joints.dtype)
            parts.append(blobs)
            if self.color_heads is not None:
                parts.append(self.select_colors(blobs, words))
        fused = torch.cat(parts + [state, words], dim=1)
        out = self.head(fused).view(-1, self.config.chunk, ACTION_DIM)
        return torch.tanh(out[..., :ARM_DOF]), out[..., ARM_DOF]

    def forward(self, images: Optional[torch.Tensor], joints: torch.Tensor,
                gripper: torch.Tensor, tokens: torch.Tensor,
                blobs: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Return actions [B, chunk, 8]: velocities in [-1, 1], gripper in [0, 1].

        Arguments as :meth:`heads`.
        """
        velocity, logit = self.heads(images, joints, gripper, tokens, blobs)
        return torch.cat([velocity, torch.sigmoid(logit)[..., None]], dim=-1)
