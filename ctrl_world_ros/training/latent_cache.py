"""Latent pre-extraction: every episode frame encoded once by the model's VAE.

Training the diffusion model only needs latents, so (like the reference code) the frames
are encoded once and cached. A cache is one safetensors file:

* ``latents`` [N, C, V*h, w] float16: stacked-view scaled latents of every frame;
* ``poses`` [N, 7] float32: the frames' poses (xyz m, euler rad, gripper);
* ``offsets`` [E + 1] int64: episode e owns rows ``offsets[e]:offsets[e + 1]``;
* ``steps`` [N] int64: control step of each frame in its episode;

and its header metadata holds the episode sources, splits and instructions (JSON), the
VAE's hash and the model config name, so a cache built with another VAE is refused.
"""

from dataclasses import dataclass
import hashlib
import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np
from safetensors import safe_open
from safetensors.torch import save_file
import torch
from tqdm import tqdm

from ctrl_world_ros.data.frame_cache import FrameCache
from ctrl_world_ros.model.world_model import CtrlWorldModel

PathLike = Union[str, Path]
CACHE_FORMAT = 'ctrl_world_latent_cache/1'


def vae_hash(model: CtrlWorldModel) -> str:
    """Return a short SHA-256 of the VAE weights and scaling factor (identifies a cache)."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.vae.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().float().numpy().tobytes())
    digest.update(repr(model.config.vae.scaling_factor).encode())
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class LatentCache:
    """A loaded latent cache (see the module docstring for the arrays)."""

    latents: torch.Tensor
    poses: torch.Tensor
    offsets: np.ndarray
    steps: np.ndarray
    sources: Sequence[str]
    splits: Sequence[str]
    instructions: Sequence[str]
    vae_hash: str
    model_name: str

    @property
    def num_episodes(self) -> int:
        """Return E."""
        return len(self.offsets) - 1

    def episode_length(self, episode: int) -> int:
        """Return the number of frames of episode ``episode``."""
        return int(self.offsets[episode + 1] - self.offsets[episode])

    def episodes_of_split(self, split: Optional[str]) -> List[int]:
        """Return the episode indices of a split (None: all)."""
        return [e for e in range(self.num_episodes) if split is None or self.splits[e] == split]


def encode_frames(model: CtrlWorldModel, frames: np.ndarray,
                  batch_size: int = 32) -> torch.Tensor:
    """Encode [F, V, H, W, 3] uint8 frames to stacked latents [F, C, V*h, w] (posterior mean)."""
    chunks = []
    with torch.no_grad():
        for start in range(0, frames.shape[0], batch_size):
            batch = torch.from_numpy(np.array(frames[start:start + batch_size]))
            chunks.append(model.encode_views(
                batch.permute(0, 1, 4, 2, 3).to(model.device)).float().cpu())
    return torch.cat(chunks)


def build_latent_cache(model: CtrlWorldModel, frames: FrameCache, out: PathLike,
                       batch_size: int = 64, progress: bool = True) -> Path:
    """Encode every cached frame with ``model``'s VAE and write the cache file ``out``.

    A model of V views takes the first V cached views (a single-view model: exterior_1).
    """
    config = model.config
    if config.num_views > frames.frames.shape[1]:
        raise ValueError(f'the model takes {config.num_views} views, the frame cache holds '
                         f'{frames.frames.shape[1]}')
    if frames.view_size != (config.view_height, config.view_width):
        raise ValueError(f'the frame cache holds {frames.view_size} views, the model takes '
                         f'{(config.view_height, config.view_width)}')
    model.eval()
    latents = []
    bar = tqdm(total=frames.frames.shape[0], desc='encode latents', unit='frame',
               disable=not progress)
    for start in range(0, frames.frames.shape[0], batch_size):
        batch = frames.frames[start:start + batch_size, :config.num_views]
        latents.append(encode_frames(model, batch, batch_size).half())
        bar.update(len(batch))
    bar.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tensors = {'latents': torch.cat(latents).contiguous(),
               'poses': torch.from_numpy(np.ascontiguousarray(frames.poses, np.float32)),
               'offsets': torch.from_numpy(frames.offsets.astype(np.int64)),
               'steps': torch.from_numpy(frames.steps.astype(np.int64))}
    metadata = {'format': CACHE_FORMAT, 'vae_hash': vae_hash(model), 'model': config.name,
                'sources': json.dumps(list(frames.sources)),
                'splits': json.dumps(list(frames.splits)),
                'instructions': json.dumps(list(frames.instructions))}
    partial = out.with_name(out.name + '.partial')
    save_file(tensors, str(partial), metadata=metadata)
    partial.replace(out)
    return out


def load_latent_cache(path: PathLike, model: Optional[CtrlWorldModel] = None) -> LatentCache:
    """Load a cache; with ``model``, refuse one encoded by another VAE.

    A cache of more views than ``model`` takes is cut to its first ``num_views`` views, so
    the single-view ablation trains on the default run's three-view cache.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no latent cache at {path}')
    tensors: Dict[str, torch.Tensor] = {}
    with safe_open(str(path), framework='pt') as handle:
        metadata = handle.metadata() or {}
        if metadata.get('format') != CACHE_FORMAT:
            raise ValueError(f'{path} is not a {CACHE_FORMAT} file')
        for key in ('latents', 'poses', 'offsets', 'steps'):
            tensors[key] = handle.get_tensor(key)
    if model is not None and metadata['vae_hash'] != vae_hash(model):
        raise ValueError(f'{path} was encoded by another VAE (hash {metadata["vae_hash"]}, '
                         f'this model has {vae_hash(model)}); rebuild the cache')
    if model is not None:
        tensors['latents'] = _first_views(tensors['latents'], model, path)
    return LatentCache(latents=tensors['latents'], poses=tensors['poses'],
                       offsets=tensors['offsets'].numpy(), steps=tensors['steps'].numpy(),
                       sources=json.loads(metadata['sources']),
                       splits=json.loads(metadata['splits']),
                       instructions=json.loads(metadata['instructions']),
                       vae_hash=metadata['vae_hash'], model_name=metadata['model'])


def _first_views(latents: torch.Tensor, model: CtrlWorldModel, path: Path) -> torch.Tensor:
    """Return the stacked latents [N, C, V*h, w] of ``model``'s first ``num_views`` views."""
    config = model.config
    height = config.num_views * config.latent_height
    if latents.shape[2] % config.latent_height or latents.shape[2] < height:
        raise ValueError(f'{path}: latents of height {latents.shape[2]} do not hold '
                         f'{config.num_views} views of latent height {config.latent_height}')
    return latents[:, :, :height] if latents.shape[2] > height else latents
