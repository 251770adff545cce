"""Behaviour cloning of action chunks: training a :class:`BCPolicy` on demonstrations.

:func:`train_bc` fits a :class:`~ctrl_world_ros.policies.bc.BCNetwork` with AdamW
(linear warm-up, cosine decay), an L1 or MSE loss on the velocities plus a binary cross
entropy on the gripper, random shifts and colour jitter of the views; the same seed
gives the same weights (on the same machine and thread count). ``init`` fine-tunes an
existing policy. The torch thread count is the caller's. The demonstrations are read by
:mod:`ctrl_world_ros.training.demonstrations`.
"""

from dataclasses import asdict, dataclass, field
import json
import math
import sys
import time
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import numpy as np
import torch
from tqdm import tqdm

from ctrl_world_ros.policies.bc import BCConfig, BCNetwork, BCPolicy, images_to_tensor
from ctrl_world_ros.robot.description import ARM_DOF
from ctrl_world_ros.robot.validation import check_int
from ctrl_world_ros.training.demonstrations import BCDataset, DemoFilter, PathLike

LOSSES = ('l1', 'mse')

_EVAL_BATCH = 256


@dataclass(frozen=True)
class BCTrainConfig:
    """How :func:`train_bc` trains.

    Attributes:
        steps: optimiser steps.
        batch_size: samples (steps of episodes) per optimiser step.
        learning_rate: AdamW peak learning rate (linear warm-up, cosine decay to 0).
        warmup_steps: warm-up steps (at most steps // 2 are used).
        weight_decay: AdamW weight decay.
        grad_clip: gradient norm clip (0: none).
        loss: velocity loss, 'l1' or 'mse' (the gripper always uses binary cross entropy).
        gripper_weight: weight of the gripper loss.
        shift: augmentation: random shift of each view by up to +-shift pixels (0: none).
        jitter: augmentation: random brightness and contrast factors in 1 +- jitter (0: none).
        demo_filter: which recorded episodes :func:`load_demonstrations` keeps.
        validation_fraction: fraction of the episodes held out for the validation loss
            (at least one when > 0 and there are two episodes or more).
        validate_every: steps between validation losses (0: only at the end).
        log_every: steps between training-loss records.
        seed: seed of the initialisation, the batches, the augmentation and the split.

    """

    steps: int = 2000
    batch_size: int = 64
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 1e-2
    grad_clip: float = 1.0
    loss: str = 'l1'
    gripper_weight: float = 1.0
    shift: int = 2
    jitter: float = 0.1
    demo_filter: DemoFilter = field(default_factory=DemoFilter)
    validation_fraction: float = 0.1
    validate_every: int = 500
    log_every: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        """Validate every field."""
        for name, minimum in (('steps', 1), ('batch_size', 1), ('warmup_steps', 0),
                              ('shift', 0), ('validate_every', 0), ('log_every', 1),
                              ('seed', 0)):
            check_int(name, getattr(self, name), minimum)
        for name in ('learning_rate', 'weight_decay', 'grad_clip', 'gripper_weight',
                     'jitter', 'validation_fraction'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value < 0:
                raise ValueError(f'{name} must be a finite number >= 0, got {value!r}')
        if not self.learning_rate > 0:
            raise ValueError(f'learning_rate must be > 0, got {self.learning_rate!r}')
        if self.jitter >= 1:
            raise ValueError(f'jitter must be in [0, 1), got {self.jitter!r}')
        if self.validation_fraction >= 1:
            raise ValueError(f'validation_fraction must be in [0, 1), got '
                             f'{self.validation_fraction!r}')
        if self.loss not in LOSSES:
            raise ValueError(f'loss must be one of {LOSSES}, got {self.loss!r}')
        if isinstance(self.demo_filter, Mapping):
            object.__setattr__(self, 'demo_filter', DemoFilter(**self.demo_filter))
        if not isinstance(self.demo_filter, DemoFilter):
            raise ValueError(f'demo_filter must be a DemoFilter, got {self.demo_filter!r}')

    def to_dict(self) -> Dict[str, Any]:
        """Return a JSON-ready dict of the fields."""
        data = asdict(self)
        data['demo_filter'] = {key: list(value) if isinstance(value, tuple) else value
                               for key, value in data['demo_filter'].items()}
        return data


def augment_images(images: torch.Tensor, shift: int, jitter: float,
                   generator: torch.Generator) -> torch.Tensor:
    """Randomly shift (edge pixels repeated) and colour-jitter views [B, V, 3, H, W] in [0, 1].

    Each view of each sample gets its own integer shift in [-shift, shift] pixels and its
    own brightness and contrast factors in [1 - jitter, 1 + jitter].
    """
    batch, views, channels, height, width = images.shape
    x = images.reshape(batch * views, channels, height, width)
    count = len(x)
    if shift > 0:
        offsets = torch.randint(-shift, shift + 1, (count, 2), generator=generator)
        theta = torch.zeros(count, 2, 3)
        theta[:, 0, 0] = 1.0
        theta[:, 1, 1] = 1.0
        theta[:, 0, 2] = 2.0 * offsets[:, 0] / width
        theta[:, 1, 2] = 2.0 * offsets[:, 1] / height
        grid = torch.nn.functional.affine_grid(theta, list(x.shape), align_corners=False)
        x = torch.nn.functional.grid_sample(x, grid, mode='nearest', padding_mode='border',
                                            align_corners=False)
    if jitter > 0:
        factors = 1.0 + jitter * (2.0 * torch.rand(count, 2, generator=generator) - 1.0)
        mean = x.mean((1, 2, 3), keepdim=True)
        contrast = factors[:, 0, None, None, None]
        brightness = factors[:, 1, None, None, None]
        x = (((x - mean) * contrast + mean) * brightness).clamp(0.0, 1.0)
    return x.reshape(batch, views, channels, height, width)


def _batch(dataset: BCDataset, rows: np.ndarray, tokens: np.ndarray,
           config: BCConfig) -> Dict[str, Optional[torch.Tensor]]:
    return {'images': images_to_tensor(dataset.images[rows]) if config.use_images else None,
            'blobs': torch.from_numpy(dataset.blobs[rows]) if config.blob_features else None,
            'joints': torch.from_numpy(dataset.joints[rows]),
            'gripper': torch.from_numpy(dataset.gripper[rows]),
            'tokens': torch.from_numpy(tokens[dataset.episode[rows]]),
            'targets': torch.from_numpy(dataset.targets[rows]),
            'mask': torch.from_numpy(dataset.mask[rows].astype(np.float32))}


def _losses(network: BCNetwork, batch: Mapping[str, torch.Tensor], loss: str,
            gripper_weight: float) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Return (total, velocity, gripper) masked mean losses of one batch."""
    velocity, logit = network.heads(batch['images'], batch['joints'], batch['gripper'],
                                    batch['tokens'], batch['blobs'])
    targets, mask = batch['targets'], batch['mask']
    error = velocity - targets[..., :ARM_DOF]
    per_step = error.abs().mean(-1) if loss == 'l1' else error.square().mean(-1)
    gripper = torch.nn.functional.binary_cross_entropy_with_logits(
        logit, targets[..., ARM_DOF], reduction='none')
    count = mask.sum().clamp(min=1.0)
    velocity_loss = (per_step * mask).sum() / count
    gripper_loss = (gripper * mask).sum() / count
    return velocity_loss + gripper_weight * gripper_loss, velocity_loss, gripper_loss


def _tokens(dataset: BCDataset, config: BCConfig) -> np.ndarray:
    return np.stack([config.tokens(text) for text in dataset.instructions])


def bc_losses(policy: Union[BCPolicy, BCNetwork], dataset: BCDataset,
              train_config: BCTrainConfig = BCTrainConfig(),
              rows: Optional[np.ndarray] = None) -> Dict[str, float]:
    """Return the loss, velocity_loss and gripper_loss of ``policy`` on dataset steps.

    No augmentation; ``rows`` picks steps (default: all). Uses ``train_config.loss`` and
    ``gripper_weight``; the means count recorded (unmasked) actions only.
    """
    network = policy.network if isinstance(policy, BCPolicy) else policy
    dataset.check_config(network.config)
    rows = np.arange(len(dataset)) if rows is None else np.asarray(rows, np.int64)
    tokens = _tokens(dataset, network.config)
    totals = np.zeros(3)
    weight = 0.0
    was_training = network.training
    network.eval()
    with torch.no_grad():
        for first in range(0, len(rows), _EVAL_BATCH):
            batch = _batch(dataset, rows[first:first + _EVAL_BATCH], tokens, network.config)
            count = float(batch['mask'].sum())
            losses = _losses(network, batch, train_config.loss, train_config.gripper_weight)
            totals += count * np.array([float(v) for v in losses])
            weight += count
    network.train(was_training)
    totals /= max(weight, 1.0)
    return {'loss': float(totals[0]), 'velocity_loss': float(totals[1]),
            'gripper_loss': float(totals[2])}


def split_episodes(num_episodes: int, fraction: float, seed: int
                   ) -> Tuple[np.ndarray, np.ndarray]:
    """Return (train, validation) episode indexes: a seeded random ``fraction`` held out.

    At least one episode is held out when ``fraction`` > 0 and there are two or more;
    at least one always trains.
    """
    held = 0
    if fraction > 0 and num_episodes >= 2:
        held = min(num_episodes - 1, max(1, int(round(fraction * num_episodes))))
    order = np.random.default_rng((seed, 1)).permutation(num_episodes)
    return np.sort(order[held:]), np.sort(order[:held])


def _learning_rate_factor(step: int, total: int, warmup: int) -> float:
    warmup = min(warmup, total // 2)
    if step < warmup:
        return (step + 1) / (warmup + 1)
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def _write_log(log: Optional[PathLike], record: Mapping[str, Any]) -> None:
    if log is None:
        return
    with open(log, 'a') as stream:
        stream.write(json.dumps(record) + '\n')


def train_bc(dataset: BCDataset, bc_config: Optional[BCConfig] = None,
             train_config: BCTrainConfig = BCTrainConfig(), init: Optional[BCPolicy] = None,
             progress: bool = True, log: Optional[PathLike] = None
             ) -> Tuple[BCPolicy, List[Dict[str, Any]]]:
    """Train (or, from ``init``, fine-tune) a BC policy on ``dataset``.

    Args:
        dataset: demonstrations loaded for the policy's views, image size and chunk.
        bc_config: the architecture; an empty vocabulary is replaced by the dataset's.
            None: ``init``'s config, else ``BCConfig()``.
        train_config: the training settings.
        init: a policy to start from (its config must equal ``bc_config`` when both are
            given); it is not modified.
        progress: show a tqdm bar on stderr.
        log: a JSON-lines file each history record is appended to.

    Returns:
        The trained policy (its metadata: data, settings, steps, losses, wall time) and
        the history: records ``{'step', 'loss', 'velocity_loss', 'gripper_loss',
        'learning_rate'}`` (means over the last ``log_every`` steps) and validation
        records ``{'step', 'val_loss', 'val_velocity_loss', 'val_gripper_loss'}``
        (step 0 = before training).

    Raises:
        ValueError: a config that does not match ``init`` or the dataset.

    """
    if init is not None:
        if not isinstance(init, BCPolicy):
            raise ValueError(f'init must be a BCPolicy, got {type(init).__name__}')
        if bc_config is not None and bc_config != init.config:
            raise ValueError('bc_config differs from the config of init; fine-tuning keeps '
                             'the architecture (pass bc_config=None)')
        config = init.config
    else:
        config = bc_config if bc_config is not None else BCConfig()
        if not isinstance(config, BCConfig):
            raise ValueError(f'bc_config must be a BCConfig, got {config!r}')
        if not config.vocabulary:
            config = BCConfig.from_dict({**config.to_dict(),
                                         'vocabulary': list(dataset.vocabulary())})
    dataset.check_config(config)
    started = time.perf_counter()
    train_episodes, val_episodes = split_episodes(dataset.num_episodes,
                                                  train_config.validation_fraction,
                                                  train_config.seed)
    train_rows = np.flatnonzero(np.isin(dataset.episode, train_episodes))
    val_rows = np.flatnonzero(np.isin(dataset.episode, val_episodes))
    tokens = _tokens(dataset, config)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(train_config.seed)
        network = BCNetwork(config)
    if init is not None:
        network.load_state_dict(init.network.state_dict())
    optimizer = torch.optim.AdamW(network.parameters(), lr=train_config.learning_rate,
                                  weight_decay=train_config.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: _learning_rate_factor(
        step, train_config.steps, train_config.warmup_steps))
    generator = torch.Generator().manual_seed(train_config.seed)
    history: List[Dict[str, Any]] = []

    def validate(step: int) -> None:
        if len(val_rows):
            losses = bc_losses(network, dataset, train_config, val_rows)
            record = {'step': step, **{f'val_{k}': v for k, v in losses.items()}}
            history.append(record)
            _write_log(log, record)

    validate(0)
    network.train()
    sums = np.zeros(3)
    bar = tqdm(range(train_config.steps), desc='bc train', unit='step', file=sys.stderr,
               disable=not progress)
    for step in bar:
        picks = torch.randint(len(train_rows), (train_config.batch_size,), generator=generator)
        batch = _batch(dataset, train_rows[picks.numpy()], tokens, config)
        if config.use_images:
            batch['images'] = augment_images(batch['images'], train_config.shift,
                                             train_config.jitter, generator)
        losses = _losses(network, batch, train_config.loss, train_config.gripper_weight)
        optimizer.zero_grad()
        losses[0].backward()
        if train_config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(network.parameters(), train_config.grad_clip)
        optimizer.step()
        rate = schedule.get_last_lr()[0]
        schedule.step()
        sums += [float(value.detach()) for value in losses]
        done = step + 1
        if done % train_config.log_every == 0 or done == train_config.steps:
            count = done - (done - 1) // train_config.log_every * train_config.log_every
            means = sums / count
            record = {'step': done, 'loss': float(means[0]), 'velocity_loss': float(means[1]),
                      'gripper_loss': float(means[2]), 'learning_rate': float(rate)}
            history.append(record)
            _write_log(log, record)
            bar.set_postfix(loss=f'{means[0]:.4f}')
            sums[:] = 0.0
        if (train_config.validate_every and done % train_config.validate_every == 0
                and done != train_config.steps):
            validate(done)
            network.train()
    bar.close()
    validate(train_config.steps)
    network.eval()
    last_train = [r for r in history if 'loss' in r][-1]
    last_val = [r for r in history if 'val_loss' in r]
    metadata = {
        'data': {'episodes': dataset.num_episodes, 'steps': len(dataset),
                 'train_episodes': len(train_episodes), 'val_episodes': len(val_episodes),
                 'sources': list(dataset.sources)},
        'train': train_config.to_dict(), 'steps': train_config.steps,
        'final_loss': last_train['loss'],
        'final_val_loss': last_val[-1]['val_loss'] if last_val else None,
        'wall_s': time.perf_counter() - started,
        'init': None if init is None else {key: init.metadata.get(key) for key in (
            'steps', 'final_loss', 'final_val_loss')},
    }
    return BCPolicy(network, metadata), history
