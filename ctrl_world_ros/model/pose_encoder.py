"""Per-frame pose tokens: normalised 7-D poses through a 3-layer MLP, plus optional text.

One token per frame: ``MLP(normalise(pose_f)) (+ text)``. The MLP is
``Linear(7, hidden) - SiLU - Linear(hidden, hidden) - SiLU - Linear(hidden, D)``, held in
``action_encode`` so that the official checkpoint's ``action_encoder.action_encode.{0,2,4}``
tensors load without renaming. The text embedding ([B, 512], CLIP ``text_embeds``) is tiled
along the feature axis to width D (the reference repeats it twice to 1024) and added to
every token of its sample.
"""

import importlib.util
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import torch
from torch import nn

from ctrl_world_ros.model.droid_stats import normalise_pose


def check_poses(poses: torch.Tensor, pose_dim: int) -> None:
    """Raise ValueError unless ``poses`` is a finite float tensor [B, F, pose_dim]."""
    if not isinstance(poses, torch.Tensor):
        raise ValueError(f'poses must be a torch.Tensor [B, F, {pose_dim}], got {type(poses)}')
    if poses.ndim != 3 or poses.shape[-1] != pose_dim:
        raise ValueError(
            f'poses must have shape [B, F, {pose_dim}], got {tuple(poses.shape)}')
    if not torch.is_floating_point(poses):
        raise ValueError(f'poses must be a floating tensor, got dtype {poses.dtype}')
    if poses.device.type != 'meta' and not bool(torch.isfinite(poses).all()):
        raise ValueError('poses contain NaN or Inf')


def tile_features(embedding: torch.Tensor, width: int) -> torch.Tensor:
    """Tile [B, E] along the feature axis to [B, width] (repeat ``ceil(width/E)`` times, cut).

    For E = 512 and width = 1024 this is the reference's ``[e, e]`` concatenation.
    """
    repeats = -(-width // embedding.shape[-1])
    return embedding.repeat(1, repeats)[:, :width]


class PoseEncoder(nn.Module):
    """Encode raw poses [B, F, pose_dim] into frame tokens [B, F, token_dim]."""

    def __init__(self, pose_dim: int, hidden_dim: int, token_dim: int,
                 pose_low: Sequence[float], pose_high: Sequence[float],
                 text_dim: Optional[int] = None):
        """Create the MLP; ``text_dim`` is the text embedding width, None for no text."""
        super().__init__()
        self.pose_dim = pose_dim
        self.token_dim = token_dim
        self.text_dim = text_dim
        # Plain tuples rather than buffers: they stay out of the state dict (the official
        # checkpoint has none) and survive construction on the meta device.
        self.pose_low: Tuple[float, ...] = tuple(float(v) for v in pose_low)
        self.pose_high: Tuple[float, ...] = tuple(float(v) for v in pose_high)
        self.action_encode = nn.Sequential(
            nn.Linear(pose_dim, hidden_dim),
            nn.SiLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.SiLU(),
            nn.Linear(hidden_dim, token_dim),
        )
        # The reference initialises the two hidden layers with Kaiming (fan_in, relu).
        for index in (0, 2):
            nn.init.kaiming_normal_(self.action_encode[index].weight, mode='fan_in',
                                    nonlinearity='relu')

    @property
    def text_enabled(self) -> bool:
        """Return True when a text embedding may (and should) be added."""
        return self.text_dim is not None

    def normalise(self, poses: torch.Tensor) -> torch.Tensor:
        """Map raw poses [B, F, pose_dim] to [-1, 1] (float32) with the configured stats."""
        check_poses(poses, self.pose_dim)
        return normalise_pose(poses.float(), self.pose_low, self.pose_high)

    def forward(self, poses: torch.Tensor,
                text_embedding: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Return tokens [B, F, token_dim] for raw poses [B, F, pose_dim].

        ``text_embedding`` [B, text_dim] is tiled to ``token_dim`` and added to every token;
        passing one to an encoder built without text raises ValueError.
        """
        weight = self.action_encode[0].weight
        normalised = self.normalise(poses).to(device=weight.device, dtype=weight.dtype)
        tokens = self.action_encode(normalised)
        if text_embedding is None:
            return tokens
        if not self.text_enabled:
            raise ValueError('this model was built without text conditioning '
                             '(config.text.encoder_path is None); pass text_embedding=None')
        batch = poses.shape[0]
        if text_embedding.shape != (batch, self.text_dim):
            raise ValueError(f'text_embedding must have shape [{batch}, {self.text_dim}], '
                             f'got {tuple(text_embedding.shape)}')
        if text_embedding.device.type != 'meta' and not bool(
                torch.isfinite(text_embedding).all()):
            raise ValueError('text_embedding contains NaN or Inf')
        text = tile_features(text_embedding.to(device=tokens.device, dtype=tokens.dtype),
                             self.token_dim)
        return tokens + text[:, None, :]


class ClipTextEmbedder:
    """CLIP text encoder read from a local folder: strings -> ``text_embeds`` [B, 512].

    Needs the optional ``transformers`` package; the folder must hold a
    ``CLIPTextModelWithProjection`` and its tokenizer (e.g. a saved
    openai/clip-vit-base-patch32). Nothing is downloaded. The constructor only checks that
    both are there (so a bad config fails when the model is built); the weights are read
    on first use. Not an ``nn.Module`` on purpose: the frozen text encoder stays out of the
    world model's state dict.
    """

    def __init__(self, encoder_path: str):
        """Check that transformers and the folder exist (ImportError / FileNotFoundError)."""
        if importlib.util.find_spec('transformers') is None:
            raise ImportError(
                f'text conditioning (text.encoder_path={encoder_path!r}) needs the optional '
                f'"transformers" package, which is not importable here; install it or set '
                f'text.encoder_path to None')
        self.path = Path(encoder_path).expanduser()
        if not self.path.is_dir():
            raise FileNotFoundError(f'text encoder folder not found: {self.path}')
        self._tokenizer = None
        self._encoder = None

    def _load(self) -> None:
        import transformers

        self._tokenizer = transformers.AutoTokenizer.from_pretrained(
            str(self.path), local_files_only=True, use_fast=False)
        self._encoder = transformers.CLIPTextModelWithProjection.from_pretrained(
            str(self.path), local_files_only=True)
        self._encoder.requires_grad_(False)
        self._encoder.eval()

    @torch.no_grad()
    def __call__(self, texts: List[str], device: Optional[torch.device] = None) -> torch.Tensor:
        """Return float32 ``text_embeds`` [len(texts), 512] on ``device``."""
        if self._encoder is None:
            self._load()
        if device is not None:
            self._encoder.to(device)
        inputs = self._tokenizer(list(texts), padding='max_length', truncation=True,
                                 return_tensors='pt')
        inputs = inputs.to(self._encoder.device)
        return self._encoder(**inputs).text_embeds.float()
