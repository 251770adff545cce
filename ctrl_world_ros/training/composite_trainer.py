"""Training loop of the compositing world model: resumable, with a progress bar and plots.

Output folder::

    checkpoints/step_XXXXXXX/   EMA weights (a loadable model folder) + trainer_state.pt
    metrics.jsonl               one JSON line per logged step (loss, lr, s/step) and
                                per validation (val_loss)
    loss.png                    training and validation loss curves (rewritten at every
                                checkpoint)
    final/                      the EMA model after the last step

A stopped run continues from its newest checkpoint; a finished run is extended by
running it again with more ``steps`` (the cosine schedule is recomputed over the new
total, a warm restart of the learning rate from where it stood).
"""

from dataclasses import asdict, dataclass
import json
import math
from pathlib import Path
import shutil
import time
from typing import Dict, Optional

import numpy as np
import torch
from tqdm import tqdm

from ctrl_world_ros.model.composite.checkpoint import load_composite, save_composite
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.training.composite_data import CompositeSampler
from ctrl_world_ros.training.step_checkpoints import (
    restore_training_state, write_step_checkpoint)

STATE_FILE = 'trainer_state.pt'


@dataclass(frozen=True)
class CompositeTrainConfig:
    """Settings of a compositing-model training run.

    Attributes:
        steps: optimiser steps in all.
        batch_size: chunks per step.
        frames_per_sample: future frames per chunk in a step.
        learning_rate: peak AdamW learning rate.
        warmup_steps: linear warm-up steps.
        final_lr_fraction: learning rate at the end of the cosine, as a fraction of the peak.
        weight_decay: AdamW weight decay.
        ema_decay: EMA of the weights (the saved model), reached after a warm-up
            (:func:`ema_decay`).
        grad_clip: gradient norm clip.
        uncalibrated_fraction: samples drawn without calibration.
        checkpoint_every: steps between checkpoints.
        validate_every: steps between validation losses.
        validation_batches: batches of the fixed validation set.
        log_every: steps between metric lines.
        seed: seed of the weights and the sample order.

    """

    steps: int = 6000
    batch_size: int = 8
    frames_per_sample: int = 2
    learning_rate: float = 1e-3
    warmup_steps: int = 200
    final_lr_fraction: float = 0.05
    weight_decay: float = 0.01
    ema_decay: float = 0.998
    grad_clip: float = 1.0
    uncalibrated_fraction: float = 0.1
    checkpoint_every: int = 250
    validate_every: int = 500
    validation_batches: int = 4
    log_every: int = 25
    seed: int = 0

    def __post_init__(self) -> None:
        """Validate the fields."""
        for name in ('steps', 'batch_size', 'frames_per_sample', 'checkpoint_every',
                     'validate_every', 'validation_batches', 'log_every'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f'CompositeTrainConfig.{name} must be a positive int, got '
                                 f'{value!r}')
        if not 0 < self.learning_rate < 1:
            raise ValueError(f'learning_rate must be in (0, 1), got {self.learning_rate!r}')
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f'ema_decay must be in [0, 1), got {self.ema_decay!r}')
        if not 0.0 <= self.uncalibrated_fraction <= 1.0:
            raise ValueError(f'uncalibrated_fraction must be in [0, 1], got '
                             f'{self.uncalibrated_fraction!r}')
        if self.warmup_steps < 0 or not 0.0 <= self.final_lr_fraction <= 1.0:
            raise ValueError(f'warmup_steps must be >= 0 and final_lr_fraction in [0, 1], got '
                             f'{self.warmup_steps!r}, {self.final_lr_fraction!r}')


def learning_rate(config: CompositeTrainConfig, step: int) -> float:
    """Return the learning rate at ``step`` (linear warm-up, then cosine to the floor)."""
    if step < config.warmup_steps:
        return config.learning_rate * (step + 1) / config.warmup_steps
    span = max(1, config.steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps) / span)
    floor = config.final_lr_fraction
    return config.learning_rate * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


def ema_decay(config: CompositeTrainConfig, step: int) -> float:
    """Return the EMA decay at ``step``: ``min(ema_decay, (1 + step) / (10 + step))``.

    The warm-up keeps the random initial weights from lingering in the EMA of a short run.
    """
    return min(config.ema_decay, (1.0 + step) / (10.0 + step))


def latest_checkpoint(out: Path) -> Optional[Path]:
    """Return the newest finished checkpoint folder of a run, or None."""
    folders = sorted(p for p in (out / 'checkpoints').glob('step_*')
                     if p.is_dir() and not p.name.endswith('.partial'))
    return folders[-1] if folders else None


def plot_losses(metrics_path: Path, out_png: Path) -> None:
    """Draw the training loss (smoothed) and the validation loss of ``metrics.jsonl``."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    train, val = [], []
    for line in metrics_path.read_text().splitlines():
        record = json.loads(line)
        if 'loss' in record:
            train.append((record['step'], record['loss']))
        if 'val_loss' in record:
            val.append((record['step'], record['val_loss']))
    figure, axis = plt.subplots(figsize=(6, 3.5), dpi=110)
    if train:
        steps, losses = zip(*train)
        axis.plot(steps, losses, color='tab:blue', alpha=0.35, label='train (per log)')
        window = max(1, len(losses) // 20)
        smooth = np.convolve(losses, np.ones(window) / window, mode='valid')
        axis.plot(steps[window - 1:], smooth, color='tab:blue', label='train (smoothed)')
    if val:
        steps, losses = zip(*val)
        axis.plot(steps, losses, 'o-', color='tab:orange', label='validation')
    axis.set_xlabel('step')
    axis.set_ylabel('EDM loss on the change region')
    axis.set_yscale('log')
    axis.grid(alpha=0.3)
    axis.legend()
    figure.tight_layout()
    figure.savefig(out_png)
    plt.close(figure)


def train_composite(model: CompositeWorldModel, train: CompositeSampler,
                    val: Optional[CompositeSampler], out, config: CompositeTrainConfig,
                    progress: bool = True, metadata: Optional[Dict] = None) -> Path:
    """Train ``model`` into ``out`` (resuming from its newest checkpoint); return ``final/``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metadata = dict(metadata or {})
    ema = CompositeWorldModel(model.config).to(model.device)
    ema.load_state_dict(model.state_dict())
    ema.requires_grad_(False)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    step = 0
    latest = latest_checkpoint(out)
    if latest is not None:
        step = restore_training_state(latest / STATE_FILE, model, optimizer)
        ema.load_state_dict(load_composite(latest).state_dict())
    final = out / 'final'
    if step >= config.steps and (final / 'model.safetensors').is_file():
        return final
    generator = torch.Generator(device='cpu')
    val_batches = []
    if val is not None:
        val_rng = np.random.default_rng((config.seed, 999))
        val_batches = [val.sample(val_rng, config.batch_size)
                       for _ in range(config.validation_batches)]
    metrics = (out / 'metrics.jsonl').open('a')
    bar = tqdm(total=config.steps, initial=step, desc='train composite', unit='step',
               disable=not progress)
    model.train()
    started = time.time()
    losses = []
    try:
        while step < config.steps:
            rng = np.random.default_rng((config.seed, step))
            generator.manual_seed(config.seed * 1_000_003 + step)
            batch = train.sample(rng, config.batch_size)
            rate = learning_rate(config, step)
            for group in optimizer.param_groups:
                group['lr'] = rate
            loss = model.training_loss(batch.inputs, batch.target, generator)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            decay = ema_decay(config, step)
            with torch.no_grad():
                for target, source in zip(ema.parameters(), model.parameters()):
                    target.lerp_(source.detach(), 1.0 - decay)
            step += 1
            losses.append(float(loss.detach()))
            bar.update(1)
            bar.set_postfix(loss=f'{np.mean(losses[-25:]):.4f}')
            if step % config.log_every == 0:
                elapsed = time.time() - started
                started = time.time()
                metrics.write(json.dumps({'step': step, 'loss': float(np.mean(losses)),
                                          'lr': rate,
                                          's_per_step': elapsed / config.log_every}) + '\n')
                metrics.flush()
                losses = []
            if val_batches and (step % config.validate_every == 0 or step == config.steps):
                metrics.write(json.dumps({'step': step, 'val_loss': validation_loss(
                    ema, val_batches, config.seed)}) + '\n')
                metrics.flush()
            if step % config.checkpoint_every == 0 or step == config.steps:
                write_step_checkpoint(
                    out, step, model, optimizer, STATE_FILE,
                    lambda folder: save_composite(ema, folder, {
                        **metadata, 'step': step, 'train_config': asdict(config)}))
                plot_losses(out / 'metrics.jsonl', out / 'loss.png')
    finally:
        bar.close()
        metrics.close()
    if final.exists():
        shutil.rmtree(final)
    save_composite(ema, final, {**metadata, 'step': step, 'train_config': asdict(config)})
    return final


@torch.no_grad()
def validation_loss(model: CompositeWorldModel, batches, seed: int) -> float:
    """Return the mean loss of ``model`` over fixed batches (fixed noise)."""
    was_training = model.training
    model.eval()
    generator = torch.Generator(device='cpu')
    values = []
    for index, batch in enumerate(batches):
        generator.manual_seed(seed * 7919 + index)
        values.append(float(model.training_loss(batch.inputs, batch.target, generator)))
    model.train(was_training)
    return float(np.mean(values))
