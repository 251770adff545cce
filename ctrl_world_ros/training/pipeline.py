"""The whole training run of a recipe: frame cache, VAE, latent cache, diffusion training.

Each stage writes its output under ``out`` and is skipped when that output exists, so a
run interrupted anywhere continues where it stopped (the diffusion stage resumes from its
newest checkpoint)::

    frames/               frame cache (data.frame_cache)
    vae/                  checkpoint after the VAE stage (or the initial model)
    vae_metrics.jsonl     VAE training log
    latents.safetensors   latent cache (training.latent_cache)
    diffusion/            trainer output (training.trainer), diffusion/final is the result

Under ``torchrun`` rank 0 runs the cache and VAE stages while the other ranks wait.
"""

from dataclasses import replace
import json
from pathlib import Path
from typing import Optional, Sequence

import torch
import torch.distributed as dist

from ctrl_world_ros.data.episode_frames import find_episodes
from ctrl_world_ros.data.frame_cache import build_frame_cache, load_frame_cache
from ctrl_world_ros.model.checkpoint import load_checkpoint, save_checkpoint
from ctrl_world_ros.model.config import get_config
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.training.latent_cache import build_latent_cache, load_latent_cache, vae_hash
from ctrl_world_ros.training.recipes import Recipe
from ctrl_world_ros.training.trainer import init_distributed, train_world_model
from ctrl_world_ros.training.vae import train_vae


def initial_model(recipe: Recipe, init: Optional[Path],
                  vae_from: Optional[Path]) -> CtrlWorldModel:
    """Return the model a run starts from: ``init``, or the recipe's config (+ ``vae_from``)."""
    if init is not None:
        return load_checkpoint(init)
    if recipe.vae is None and vae_from is None:
        raise ValueError(f'recipe {recipe.name!r} trains no VAE: pass --vae-from (the vae/ '
                         'folder of a default run) or --init')
    torch.manual_seed(recipe.train.seed)
    model = CtrlWorldModel(get_config(recipe.model_config))
    if vae_from is None:
        return model
    source = load_checkpoint(vae_from)
    if source.config.vae != replace(model.config.vae,
                                    scaling_factor=source.config.vae.scaling_factor):
        raise ValueError(f'{vae_from}: its VAE is not the {recipe.model_config!r} VAE')
    config = replace(model.config, vae=source.config.vae)
    adopted = CtrlWorldModel(config)
    adopted.load_state_dict(model.state_dict())
    adopted.vae.load_state_dict(source.vae.state_dict())
    return adopted


def prepare_model(recipe: Recipe, data: Sequence, out: Path, init: Optional[Path] = None,
                  workers: int = 1, progress: bool = True,
                  vae_from: Optional[Path] = None) -> Path:
    """Run the cache and VAE stages; return the path of the latent cache.

    The VAE stage trains the recipe's autoencoder from scratch, except when fine-tuning
    (``init``): then the initial checkpoint's VAE is kept as it is, so its latents (and
    the diffusion model trained on them) stay valid.
    """
    frames_folder = out / 'frames'
    vae_folder = out / 'vae'
    latents_path = out / 'latents.safetensors'
    if vae_folder.is_dir():
        model = load_checkpoint(vae_folder)
    else:
        model = initial_model(recipe, init, vae_from)
    config = model.config
    if (frames_folder / 'episodes.json').is_file():
        frames = load_frame_cache(frames_folder)
    else:
        episodes = find_episodes(data)
        frames = build_frame_cache(episodes, frames_folder, config.view_height,
                                   config.view_width, workers=workers, progress=progress)
    if not vae_folder.is_dir():
        if recipe.vae is not None and init is None:  # a fine-tune keeps its VAE
            log_path = out / 'vae_metrics.jsonl'
            with open(log_path, 'a') as stream:
                def log(record):
                    if record['step'] % 25 == 0 or record['step'] == recipe.vae.steps:
                        stream.write(json.dumps(record) + '\n')
                        stream.flush()
                model = train_vae(model, frames, recipe.vae, progress=progress, log=log)
        save_checkpoint(model, vae_folder, metadata={'recipe': recipe.name, 'stage': 'vae'})
    if latents_path.is_file():
        try:
            load_latent_cache(latents_path, model)
        except ValueError:
            latents_path.unlink()  # encoded by an older VAE: rebuild below
    if not latents_path.is_file():
        build_latent_cache(model, frames, latents_path, progress=progress)
    return latents_path


def run_recipe(recipe: Recipe, data: Sequence, out, device: str = 'cpu',
               init: Optional[Path] = None, steps: Optional[int] = None, workers: int = 1,
               progress: bool = True, vae_from: Optional[Path] = None) -> Path:
    """Run every stage of ``recipe`` on ``data`` (episode files or folders) into ``out``.

    Args:
        recipe: what to train.
        data: MCAP episodes, DROID annotation files, or folders of them.
        out: the run folder (created; an existing one is resumed).
        device: torch device of the training.
        init: start from this checkpoint folder instead of random weights (fine-tuning;
            its VAE is kept, not trained again).
        steps: override the recipe's diffusion steps.
        workers: processes reading episodes for the frame cache.
        progress: show progress bars.
        vae_from: take the (trained) VAE of this checkpoint folder instead of training one.

    Returns:
        the final checkpoint folder.

    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if steps is not None:
        recipe = replace(recipe, train=replace(recipe.train, steps=steps))
    parallel = init_distributed(torch.device(device))
    if parallel.main:
        latents_path = prepare_model(recipe, data, out, init, workers, progress, vae_from)
    if parallel.world_size > 1:
        dist.barrier()
    latents_path = out / 'latents.safetensors'
    model = load_checkpoint(out / 'vae')
    cache = load_latent_cache(latents_path, model)
    metadata = {'recipe': recipe.name, 'vae_hash': vae_hash(model),
                'data': [str(d) for d in data], 'init': str(init) if init else '',
                'dataset': recipe.dataset.to_dict() if recipe.dataset else None}
    return train_world_model(model, cache, out / 'diffusion', recipe.train, device=device,
                             progress=progress, metadata=metadata)
