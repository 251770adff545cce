"""The world-model trainer: EDM loss on windows of cached latents, AdamW, EMA, DDP.

``train_world_model`` optimises the UNet and the pose encoder (the VAE stays frozen; its
latents are cached) with :meth:`CtrlWorldModel.training_loss` on samples laid out as the
imagination engine lays out a chunk (:mod:`ctrl_world_ros.training.windows`). It scales
past one process with ``torchrun``: each rank draws its own samples, gradients are
averaged by ``DistributedDataParallel`` (gloo on CPU, NCCL on GPU), rank 0 writes.

Output folder layout::

    checkpoints/step_NNNNNNN/   checkpoint folder (EMA weights when EMA is on) +
                                training_state.pt (raw weights, optimiser, step; loaded
                                with ``torch.load(weights_only=True)``)
    metrics.jsonl               one JSON line per logged step
    validation/step_NNNNNNN.mp4 predicted | ground truth, per validation
    final/                      the last checkpoint folder (what gets shipped)
"""

from dataclasses import asdict, dataclass
import json
import os
from pathlib import Path
import shutil
import time
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from ctrl_world_ros.model.checkpoint import load_checkpoint, save_checkpoint
from ctrl_world_ros.model.sampler import get_sampler_preset
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.robot.validation import check_int
from ctrl_world_ros.rollout.history import HistoryConfig
from ctrl_world_ros.rollout.predictor import predict_future_latents
from ctrl_world_ros.training.latent_cache import LatentCache
from ctrl_world_ros.training.step_checkpoints import (
    restore_training_state, write_step_checkpoint)
from ctrl_world_ros.training.vae import learning_rate_at
from ctrl_world_ros.training.windows import valid_currents, window_frames

STATE_FILE = 'training_state.pt'
MIXED_PRECISION = ('auto', 'no', 'bf16', 'fp16')


@dataclass(frozen=True)
class TrainConfig:
    """Settings of the diffusion training.

    Attributes:
        steps: optimiser steps in total (a resumed run continues to this count).
        batch_size: samples per step and per process.
        learning_rate: AdamW peak learning rate (linear warm-up, cosine decay to 10%).
        warmup_steps: warm-up steps.
        cycle_steps: restart the schedule (warm-up and cosine) every this many steps
            (0: one cosine over all ``steps``). A run extended past its schedule with the
            old length as the cycle continues it with a second cycle.
        weight_decay: AdamW weight decay.
        grad_clip: gradient norm clip (the reference: 1.0).
        ema_decay: EMA decay of the weights that are saved (0: no EMA).
        mixed_precision: 'auto' (bf16 autocast on CUDA, none on CPU), 'no', 'bf16', 'fp16'.
        checkpoint_every: steps between checkpoints.
        validate_every: steps between validation losses and videos (0: never).
        log_every: steps between metric lines.
        seed: sampling seed (rank r uses seed + r).
        history_indices: stride-mode history picks (must match inference).
        sampler: sampler preset of the validation videos.

    """

    steps: int = 20000
    batch_size: int = 8
    learning_rate: float = 3e-4
    warmup_steps: int = 200
    cycle_steps: int = 0
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    mixed_precision: str = 'auto'
    checkpoint_every: int = 500
    validate_every: int = 1000
    log_every: int = 10
    seed: int = 0
    history_indices: Tuple[int, ...] = HistoryConfig().indices
    sampler: str = 'fast'

    def __post_init__(self) -> None:
        """Validate the fields."""
        for name, minimum in (('steps', 1), ('batch_size', 1), ('warmup_steps', 0),
                              ('cycle_steps', 0), ('checkpoint_every', 1),
                              ('validate_every', 0), ('log_every', 1), ('seed', 0)):
            check_int(name, getattr(self, name), minimum)
        if self.cycle_steps and self.warmup_steps >= self.cycle_steps:
            raise ValueError(f'warmup_steps ({self.warmup_steps}) must be shorter than '
                             f'cycle_steps ({self.cycle_steps})')
        if not self.learning_rate > 0 or not self.grad_clip > 0 or self.weight_decay < 0:
            raise ValueError('learning_rate and grad_clip must be > 0, weight_decay >= 0')
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f'ema_decay must be in [0, 1), got {self.ema_decay!r}')
        if self.mixed_precision not in MIXED_PRECISION:
            raise ValueError(f'mixed_precision must be one of {MIXED_PRECISION}, got '
                             f'{self.mixed_precision!r}')
        object.__setattr__(self, 'history_indices', tuple(self.history_indices))
        HistoryConfig(indices=self.history_indices)
        get_sampler_preset(self.sampler)


class WindowSampler:
    """Draws training samples (windows of frames) from the episodes of a latent cache."""

    def __init__(self, cache: LatentCache, episodes: Sequence[int], history: Sequence[int],
                 num_future: int, future_includes_current: bool) -> None:
        """Index every (episode, current frame) with a full future."""
        self._cache = cache
        self._history = tuple(history)
        self._num_future = num_future
        self._includes_current = future_includes_current
        windows = [(e, c) for e in episodes for c in valid_currents(
            cache.episode_length(e), num_future, future_includes_current)]
        if not windows:
            raise ValueError('no episode is long enough for one training window')
        self._windows = np.asarray(windows, np.int64)

    def __len__(self) -> int:
        """Return the number of distinct windows."""
        return len(self._windows)

    def window(self, index: int) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return window ``index``: latents [k+H, C, V*h, w] float32 and poses [k+H, 7]."""
        episode, current = self._windows[index]
        rows = self._cache.offsets[episode] + window_frames(
            int(current), self._history, self._num_future, self._includes_current)
        rows = torch.from_numpy(rows)
        return self._cache.latents[rows].float(), self._cache.poses[rows].float()

    def batch(self, rng: np.random.Generator, size: int) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return a random batch: latents [B, k+H, C, V*h, w] and poses [B, k+H, 7]."""
        picks = rng.integers(0, len(self._windows), size=size)
        items = [self.window(int(i)) for i in picks]
        return torch.stack([a for a, _ in items]), torch.stack([b for _, b in items])


class LossModule(torch.nn.Module):
    """Wraps a model so that ``forward`` is its training loss (what DDP synchronises)."""

    def __init__(self, model: CtrlWorldModel) -> None:
        """Hold ``model``."""
        super().__init__()
        self.model = model

    def forward(self, latents: torch.Tensor, poses: torch.Tensor,
                generator: torch.Generator) -> torch.Tensor:
        """Return ``model.training_loss(latents, poses, generator)``."""
        return self.model.training_loss(latents, poses, generator=generator)


def _trainable(model: CtrlWorldModel) -> List[torch.nn.Parameter]:
    """Return the parameters the diffusion training updates: everything but the VAE."""
    vae = {id(p) for p in model.vae.parameters()}
    text = getattr(model, 'text_encoder', None)
    frozen = vae | ({id(p) for p in text.parameters()} if text is not None else set())
    return [p for p in model.parameters() if id(p) not in frozen]


def precision_mode(config: TrainConfig, device: torch.device) -> str:
    """Return the resolved mixed precision: 'no', 'bf16' or 'fp16' ('auto': bf16 on CUDA)."""
    if config.mixed_precision == 'auto':
        return 'bf16' if device.type == 'cuda' else 'no'
    return config.mixed_precision


def _autocast(config: TrainConfig, device: torch.device):
    mode = precision_mode(config, device)
    if mode == 'no':
        return torch.autocast(device.type, enabled=False)
    return torch.autocast(device.type, dtype=torch.bfloat16 if mode == 'bf16' else torch.float16)


@dataclass(frozen=True)
class Distributed:
    """This process's place in a torchrun job (rank 0 of 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1

    @property
    def main(self) -> bool:
        """Return True on rank 0 (the one that writes)."""
        return self.rank == 0


def init_distributed(device: torch.device) -> Distributed:
    """Join the torchrun process group when WORLD_SIZE > 1."""
    world_size = int(os.environ.get('WORLD_SIZE', '1'))
    if world_size <= 1:
        return Distributed()
    if not dist.is_initialized():
        dist.init_process_group('nccl' if device.type == 'cuda' else 'gloo')
    return Distributed(rank=dist.get_rank(), world_size=dist.get_world_size())


def latest_checkpoint(out: Path) -> Optional[Path]:
    """Return the newest ``checkpoints/step_*`` folder holding a training state, or None."""
    folders = sorted((out / 'checkpoints').glob('step_*'))
    complete = [f for f in folders if (f / STATE_FILE).is_file()]
    return complete[-1] if complete else None


def _update_ema(targets: Sequence[torch.Tensor], sources: Sequence[torch.Tensor],
                decay: float) -> None:
    with torch.no_grad():
        for target, source in zip(targets, sources):
            target.lerp_(source.detach(), 1.0 - decay)


def validation_loss(model: CtrlWorldModel, sampler: WindowSampler, batches: int,
                    batch_size: int, seed: int) -> float:
    """Return the mean EDM loss over fixed validation batches (seeded noise and windows)."""
    rng = np.random.default_rng(seed)
    generator = torch.Generator(device=model.device).manual_seed(seed)
    total = 0.0
    with torch.no_grad():
        for _ in range(batches):
            latents, poses = sampler.batch(rng, batch_size)
            total += float(model.training_loss(latents.to(model.device), poses.to(model.device),
                                               generator=generator))
    return total / batches


def validation_video(model: CtrlWorldModel, sampler: WindowSampler, path: Path,
                     sampler_preset: str, seed: int, windows: int = 2) -> Path:
    """Write an mp4 of predicted | ground-truth future frames for a few fixed windows."""
    config = model.config
    k = config.num_history
    rng = np.random.default_rng(seed)
    generator = torch.Generator(device=model.device).manual_seed(seed)
    frames = []
    for _ in range(windows):
        latents, poses = sampler.window(int(rng.integers(len(sampler))))
        latents = latents[None].to(model.device)
        condition = latents[:, k if config.future_includes_current else k - 1]
        predicted = predict_future_latents(model, get_sampler_preset(sampler_preset),
                                           history=latents[:, :k], condition=condition,
                                           poses=poses[None], generator=generator)
        with torch.no_grad():
            both = model.decode_views(torch.cat([predicted.float(), latents[:, k:]]))
        images = (both.clamp(0, 1) * 255).round().byte().permute(0, 1, 2, 4, 5, 3).cpu().numpy()
        for index in range(images.shape[1]):  # [2, H, V, h, w, 3]
            rows = [np.concatenate(list(images[which, index]), axis=1) for which in (0, 1)]
            frames.append(np.concatenate(rows, axis=0))
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'mp4v'), 5, (width, height))
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def train_world_model(model: CtrlWorldModel, cache: LatentCache, out, config: TrainConfig,
                      device: str = 'cpu', progress: bool = True,
                      metadata: Optional[Dict] = None) -> Path:
    """Train (or resume training of) ``model`` on ``cache``; return the final checkpoint.

    Resumes from the newest checkpoint in ``out`` when there is one. ``metadata`` is stored
    in every checkpoint (e.g. the recipe and the dataset seeds).
    """
    if len(config.history_indices) != model.config.num_history:
        raise ValueError(f'history_indices {config.history_indices} pick '
                         f'{len(config.history_indices)} frames, the model takes '
                         f'{model.config.num_history}')
    out = Path(out)
    device = torch.device(device)
    parallel = init_distributed(device)
    if device.type == 'cuda' and parallel.world_size > 1:
        device = torch.device('cuda', int(os.environ.get('LOCAL_RANK', '0')))
    model = model.to(device)
    model.vae.requires_grad_(False)
    trainable = _trainable(model)
    for parameter in trainable:
        parameter.requires_grad_(True)
    ema = None
    if config.ema_decay > 0:
        ema = CtrlWorldModel(model.config).to(device)
        ema.load_state_dict(model.state_dict())
        ema.requires_grad_(False)
        ema.eval()
    ema_targets = _trainable(ema) if ema is not None else []
    optimizer = torch.optim.AdamW(trainable, lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    step = 0
    resume_from = latest_checkpoint(out)
    if resume_from is not None:
        step = restore_training_state(resume_from / STATE_FILE, model, optimizer)
        if ema is not None:
            ema.load_state_dict(load_checkpoint(resume_from).state_dict())
    mc = model.config
    sampler = WindowSampler(cache, cache.episodes_of_split('train') or list(
        range(cache.num_episodes)), config.history_indices, mc.num_future,
        mc.future_includes_current)
    val_episodes = cache.episodes_of_split('val')
    val_sampler = WindowSampler(cache, val_episodes, config.history_indices, mc.num_future,
                                mc.future_includes_current) if val_episodes else None
    network: torch.nn.Module = LossModule(model)
    if parallel.world_size > 1:
        # Cross-attention over a frame's single pose token is softmax over one key, so
        # its query/key projections (and norm2) never get gradients: tell DDP.
        network = torch.nn.parallel.DistributedDataParallel(
            network, device_ids=[device.index] if device.type == 'cuda' else None,
            find_unused_parameters=True)
    rng = np.random.default_rng((config.seed, parallel.rank, step))
    generator = torch.Generator(device=device).manual_seed(
        config.seed * 1000003 + parallel.rank * 7919 + step)
    metadata = dict(metadata or {}, world_size=parallel.world_size)
    if parallel.main:
        out.mkdir(parents=True, exist_ok=True)
    log_path = out / 'metrics.jsonl'
    bar = tqdm(total=config.steps, initial=step, desc='train world model', unit='step',
               disable=not (progress and parallel.main))
    started = time.monotonic()
    # fp16 needs loss scaling (gradients underflow otherwise); a no-op for bf16 and fp32.
    scaler = torch.amp.GradScaler(device.type,
                                  enabled=precision_mode(config, device) == 'fp16')
    model.train()
    while step < config.steps:
        for group in optimizer.param_groups:
            group['lr'] = learning_rate_at(step, config.learning_rate, config.warmup_steps,
                                           config.steps, config.cycle_steps)
        latents, poses = sampler.batch(rng, config.batch_size)
        with _autocast(config, device):
            loss = network(latents.to(device), poses.to(device), generator)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(trainable, config.grad_clip)
        scaler.step(optimizer)  # skips the step when fp16 gradients overflowed
        scaler.update()
        if ema is not None:
            _update_ema(ema_targets, trainable, config.ema_decay)
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f'{loss.item():.4f}')
        if not parallel.main:
            continue
        record = None
        if step % config.log_every == 0 or step == config.steps:
            record = {'step': step, 'loss': loss.item(), 'grad_norm': float(grad_norm),
                      'lr': optimizer.param_groups[0]['lr'],
                      'elapsed_s': round(time.monotonic() - started, 1)}
        if val_sampler is not None and config.validate_every and (
                step % config.validate_every == 0 or step == config.steps):
            evaluated = ema if ema is not None else model
            evaluated.eval()
            record = record or {'step': step}
            record['val_loss'] = validation_loss(evaluated, val_sampler, 4,
                                                 config.batch_size, config.seed)
            validation_video(evaluated, val_sampler,
                             out / 'validation' / f'step_{step:07d}.mp4', config.sampler,
                             config.seed)
            model.train()
        if record is not None:
            with open(log_path, 'a') as stream:
                stream.write(json.dumps(record) + '\n')
        if step % config.checkpoint_every == 0 or step == config.steps:
            write_step_checkpoint(
                out, step, model, optimizer, STATE_FILE,
                lambda folder: save_checkpoint(
                    ema if ema is not None else model, folder,
                    metadata={**metadata, 'step': step, 'ema': ema is not None,
                              'train_config': asdict(config)}))
    bar.close()
    final = out / 'final'
    if parallel.main:
        source = latest_checkpoint(out)
        if final.exists():
            shutil.rmtree(final)
        shutil.copytree(source, final, ignore=shutil.ignore_patterns(STATE_FILE))
    if parallel.world_size > 1:
        dist.barrier()
    return final
