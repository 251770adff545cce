"""A learned MLP adapter with the official adapter's input and output layout.

Input: the current joints q0 [7] (raw, rad) and 15 commands [15, 7] normalised per
joint to [-1, 1] by fixed bounds, ``2 (v - lo) / (hi - lo + 1e-8) - 1``, flattened
step-major (112 values). Output: 105 values in [-1, 1] decoded per joint to
cumulative joint deltas [15, 7], ``(out + 1) / 2 (dhi - dlo) + dlo``. The network is
``Linear(112, H), SiLU, Linear(H, H), SiLU, Linear(H, 105)``.

With ``residual`` the deltas are added to the prediction of a tracking model (see
:mod:`ctrl_world_ros.robot.adapters.tracking`) instead of to q0: the MLP learns what
the physical model misses. On a handful of episodes a network overfits within a few
epochs, so a residual network starts exactly at the tracking prediction (zero last
layer) and trains briefly; the defaults (H = 64, 10 epochs at 3e-4, mirrored chunks
added) were chosen by leave-one-episode-out error on the DROID train samples.
Weights are saved as safetensors with the configuration (and the tracking model, for
a residual MLP) in the file's metadata.
"""

from dataclasses import asdict, dataclass
import json
from pathlib import Path
import sys
from typing import Optional, Sequence, Tuple, Union

import numpy as np
from safetensors.torch import save_file
import torch
import tqdm

from ctrl_world_ros.robot.actions import ARM_DOF
from ctrl_world_ros.robot.adapters.base import CHUNK_STEPS, ChunkedAdapter
from ctrl_world_ros.robot.adapters.chunks import (ChunkSet, concatenate_chunks,
                                                  extract_chunks, holdout_split)
from ctrl_world_ros.robot.adapters.evaluation import joint_mae
from ctrl_world_ros.robot.adapters.tracking import TrackingAdapter
from ctrl_world_ros.robot.episode import RecordedEpisode
from ctrl_world_ros.robot.tensor_file import read_tensor_file

FORMAT = 'ctrl_world_ros.mlp_adapter'
"""Value of the ``format`` metadata field of an MLP-adapter safetensors file."""

FORMAT_VERSION = '1'
"""Version of the MLP-adapter file layout."""

INPUT_DIM = ARM_DOF + CHUNK_STEPS * ARM_DOF
"""Network input width: q0 (7) + 15 x 7 normalised velocities = 112."""

OUTPUT_DIM = CHUNK_STEPS * ARM_DOF
"""Network output width: 15 x 7 normalised cumulative deltas = 105."""

VELOCITY_LOW = (-0.4077107, -0.79047304, -0.47850373, -0.8666644, -0.6729502,
                -0.5602032, -0.692411)
"""Per-joint lower velocity bound of the official adapter's input normalisation."""

VELOCITY_HIGH = (0.4900636, 0.7259861, 0.45910007, 0.79220384, 0.69864315, 0.648198,
                 0.810115)
"""Per-joint upper velocity bound of the official adapter's input normalisation."""

_MIN_ONE_CYCLE_STEPS = 20
"""Fewest optimiser steps trained with the one-cycle schedule (else a constant rate)."""

PathLike = Union[str, Path]


def _check_bounds(name: str, low: Tuple[float, ...], high: Tuple[float, ...]) -> None:
    if len(low) != ARM_DOF or len(high) != ARM_DOF:
        raise ValueError(f'{name} bounds need {ARM_DOF} values each, got {low!r} and {high!r}')
    if not all(np.isfinite(lo) and np.isfinite(hi) and hi > lo for lo, hi in zip(low, high)):
        raise ValueError(f'{name} bounds must be finite with high > low, got {low!r} and '
                         f'{high!r}')


@dataclass(frozen=True)
class MLPConfig:
    """Architecture and normalisation of a :class:`JointDeltaMLP`.

    Attributes:
        hidden: width H of the two hidden layers.
        velocity_low: [7] input velocity bounds (normalised to -1).
        velocity_high: [7] input velocity bounds (normalised to +1).
        delta_low: [7] output bounds, rad (decoded from -1).
        delta_high: [7] output bounds, rad (decoded from +1).
        residual: the deltas are added to a tracking model's prediction, not to q0.
        yaw_invariant: ignore q0 of joint 1 (a rotation about the vertical axis, which
            gravity does not see) by feeding 0 in its place.

    """

    hidden: int = 64
    velocity_low: Tuple[float, ...] = VELOCITY_LOW
    velocity_high: Tuple[float, ...] = VELOCITY_HIGH
    delta_low: Tuple[float, ...] = (-0.05,) * ARM_DOF
    delta_high: Tuple[float, ...] = (0.05,) * ARM_DOF
    residual: bool = True
    yaw_invariant: bool = True

    def __post_init__(self) -> None:
        """Validate the width and bounds (stored as float tuples)."""
        if not isinstance(self.hidden, int) or self.hidden < 1:
            raise ValueError(f'hidden must be an int >= 1, got {self.hidden!r}')
        for name in ('velocity_low', 'velocity_high', 'delta_low', 'delta_high'):
            object.__setattr__(self, name, tuple(float(x) for x in getattr(self, name)))
        _check_bounds('velocity', self.velocity_low, self.velocity_high)
        _check_bounds('delta', self.delta_low, self.delta_high)
        for name in ('residual', 'yaw_invariant'):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f'{name} must be a bool, got {getattr(self, name)!r}')


class JointDeltaMLP(torch.nn.Module):
    """q0 [B, 7] + velocities [B, 15, 7] -> cumulative joint deltas [B, 15, 7], rad.

    The bounds are buffers outside the state dict: the state dict holds only
    ``net.0.*``, ``net.2.*`` and ``net.4.*`` (the official adapter's keys).
    """

    def __init__(self, config: MLPConfig, dtype: torch.dtype = torch.float32) -> None:
        """Build the network of ``config`` in ``dtype`` (weights initialised by torch)."""
        super().__init__()
        self.config = config
        hidden = config.hidden
        self.net = torch.nn.Sequential(
            torch.nn.Linear(INPUT_DIM, hidden), torch.nn.SiLU(),
            torch.nn.Linear(hidden, hidden), torch.nn.SiLU(),
            torch.nn.Linear(hidden, OUTPUT_DIM)).to(dtype)
        for name in ('velocity_low', 'velocity_high', 'delta_low', 'delta_high'):
            self.register_buffer(name, torch.tensor(getattr(config, name), dtype=dtype),
                                 persistent=False)
        mask = torch.ones(ARM_DOF, dtype=dtype)
        if config.yaw_invariant:
            mask[0] = 0.0
        self.register_buffer('q0_mask', mask, persistent=False)

    def encode(self, q0: torch.Tensor, velocities: torch.Tensor) -> torch.Tensor:
        """Network input [B, 112] from q0 [B, 7] and velocities [B, 15, 7]."""
        dtype = self.velocity_low.dtype
        span = self.velocity_high - self.velocity_low + 1e-8
        normalised = 2 * (velocities.to(dtype) - self.velocity_low) / span - 1
        return torch.cat([q0.to(dtype) * self.q0_mask, normalised.flatten(1)], dim=1)

    def decode(self, out: torch.Tensor) -> torch.Tensor:
        """Cumulative deltas [B, 15, 7], rad, from network outputs [B, 105]."""
        out = out.reshape(-1, CHUNK_STEPS, ARM_DOF)
        return (out + 1) / 2 * (self.delta_high - self.delta_low) + self.delta_low

    def forward(self, q0: torch.Tensor, velocities: torch.Tensor) -> torch.Tensor:
        """Cumulative deltas [B, 15, 7], rad (in the module's dtype)."""
        return self.decode(self.net(self.encode(q0, velocities)))


@dataclass(frozen=True)
class MLPTrainConfig:
    """How :func:`train_mlp` trains.

    Attributes:
        epochs: passes over the training chunks.
        batch_size: chunks per AdamW step.
        learning_rate: peak AdamW learning rate (one cycle: 10 % warm-up, cosine decay).
        weight_decay: AdamW weight decay.
        seed: seed of the initialisation and the shuffling.
        mirror: add the mirror image of every chunk (see :meth:`ChunkSet.mirrored`).
        holdout_fraction: tail of each episode held out to report the held-out error;
            0 skips that extra run.
        progress: show a tqdm progress bar on stderr.

    """

    epochs: int = 10
    batch_size: int = 64
    learning_rate: float = 3e-4
    weight_decay: float = 1e-2
    seed: int = 0
    mirror: bool = True
    holdout_fraction: float = 0.2
    progress: bool = True

    def __post_init__(self) -> None:
        """Validate the budget and rates."""
        for name in ('epochs', 'batch_size'):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f'{name} must be an int >= 1, got {value!r}')
        if not self.learning_rate > 0:
            raise ValueError(f'learning_rate must be > 0, got {self.learning_rate!r}')
        if not self.weight_decay >= 0:
            raise ValueError(f'weight_decay must be >= 0, got {self.weight_decay!r}')
        if not isinstance(self.seed, int):
            raise ValueError(f'seed must be an int, got {self.seed!r}')
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ValueError(f'holdout_fraction must be in [0, 1), got '
                             f'{self.holdout_fraction!r}')


class MLPAdapter(ChunkedAdapter):
    """A trained :class:`JointDeltaMLP` as an adapter (fixed 15-step horizon)."""

    name = 'mlp'

    def __init__(self, module: JointDeltaMLP, tracking: Optional[TrackingAdapter] = None,
                 metadata: Optional[dict] = None) -> None:
        """Wrap a network; a residual network needs its ``tracking`` base model.

        Raises:
            ValueError: a residual network without a tracking model.

        """
        if module.config.residual and tracking is None:
            raise ValueError('a residual MLP adapter needs its tracking model')
        self.module = module.eval()
        self.tracking = tracking if module.config.residual else None
        self.metadata = dict(metadata or {})

    @property
    def config(self) -> MLPConfig:
        """Return the network's configuration."""
        return self.module.config

    def base_positions(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Return the positions [B, 15, 7] the deltas are added to (tracking or q0)."""
        return _base_positions(self.tracking, q0, velocities)

    def _predict_chunk(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, 15, 7] from q0 [B, 7] and velocities [B, 15, 7]."""
        with torch.no_grad():
            deltas = self.module(torch.from_numpy(q0), torch.from_numpy(velocities))
        return self.base_positions(q0, velocities) + deltas.double().numpy()

    def save(self, path: PathLike) -> Path:
        """Write weights and configuration to a safetensors file at ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        metadata = {
            'format': FORMAT,
            'version': FORMAT_VERSION,
            'config': json.dumps(asdict(self.config)),
            'fit': json.dumps(self.metadata),
        }
        if self.tracking is not None:
            metadata['tracking'] = json.dumps(self.tracking.to_json())
        tensors = {k: v.detach().contiguous() for k, v in self.module.state_dict().items()}
        save_file(tensors, str(path), metadata=metadata)
        return path

    @classmethod
    def load(cls, path: PathLike) -> 'MLPAdapter':
        """Read an adapter written by :meth:`save`.

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: not an MLP-adapter safetensors file, or malformed.

        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f'no MLP adapter file at {path}')
        tensors, metadata = read_tensor_file(path, FORMAT, 'an MLP-adapter file')
        if metadata.get('version') != FORMAT_VERSION:
            raise ValueError(f'{path}: unsupported version {metadata.get("version")!r}')
        try:
            config = MLPConfig(**json.loads(metadata['config']))
            tracking = None
            if 'tracking' in metadata:
                tracking = TrackingAdapter.from_json(json.loads(metadata['tracking']),
                                                     f'{path} (tracking)')
            module = JointDeltaMLP(config, dtype=tensors['net.0.weight'].dtype)
            module.load_state_dict(tensors)
            fit = json.loads(metadata.get('fit', '{}'))
        except (KeyError, TypeError, RuntimeError, json.JSONDecodeError) as error:
            raise ValueError(f'{path}: malformed MLP adapter ({error})') from error
        return cls(module, tracking, fit)


def _base_positions(tracking: Optional[TrackingAdapter], q0: np.ndarray,
                    velocities: np.ndarray) -> np.ndarray:
    """Tracking prediction [B, N, 7] (each chunk from its own q0), or q0 repeated."""
    if tracking is None:
        return np.repeat(q0[:, None, :], velocities.shape[1], axis=1)
    return tracking.predict(q0, velocities)


def _delta_bounds(targets: np.ndarray) -> Tuple[Tuple[float, ...], Tuple[float, ...]]:
    """Output bounds [7] each, rad: +-the per-joint largest |training target|.

    Symmetric, so that a zero network output decodes to a zero delta.
    """
    peak = np.maximum(np.abs(targets).max(axis=(0, 1)), 1e-3)
    return tuple(float(-x) for x in peak), tuple(float(x) for x in peak)


def _train(chunks: ChunkSet, config: MLPConfig, train: MLPTrainConfig,
           tracking: Optional[TrackingAdapter], label: str) -> MLPAdapter:
    """Train one network on ``chunks`` (every start step; mirrored if configured)."""
    if train.mirror:
        chunks = concatenate_chunks([chunks, chunks.mirrored()])
    base = _base_positions(tracking if config.residual else None, chunks.q0,
                           chunks.velocities)
    residual = chunks.targets - base
    low, high = _delta_bounds(residual)
    config = MLPConfig(**{**asdict(config), 'delta_low': low, 'delta_high': high})
    generator = torch.Generator().manual_seed(train.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(train.seed)
        module = JointDeltaMLP(config)
    if config.residual:
        # start exactly at the tracking model: a zero output is a zero residual
        torch.nn.init.zeros_(module.net[4].weight)
        torch.nn.init.zeros_(module.net[4].bias)
    q0 = torch.from_numpy(chunks.q0)
    velocities = torch.from_numpy(chunks.velocities)
    target = torch.from_numpy(residual).to(torch.float32)
    optimizer = torch.optim.AdamW(module.parameters(), lr=train.learning_rate,
                                  weight_decay=train.weight_decay)
    steps = train.epochs * -(-len(chunks) // train.batch_size)
    if steps >= _MIN_ONE_CYCLE_STEPS:
        schedule = torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=train.learning_rate, total_steps=steps, pct_start=0.1,
            anneal_strategy='cos')
    else:  # too few steps for a warm-up phase: a constant rate
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    module.train()
    bar = tqdm.tqdm(range(train.epochs), desc=label, unit='epoch', file=sys.stderr,
                    disable=not train.progress, leave=False)
    for _ in bar:
        order = torch.randperm(len(chunks), generator=generator)
        total = 0.0
        for first in range(0, len(chunks), train.batch_size):
            index = order[first:first + train.batch_size]
            loss = torch.mean(torch.abs(module(q0[index], velocities[index]) - target[index]))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            total += float(loss.detach()) * len(index)
        bar.set_postfix(l1_rad=f'{total / len(chunks):.4f}')
    return MLPAdapter(module.eval(), tracking)


def train_mlp(episodes: Sequence[RecordedEpisode], config: MLPConfig = MLPConfig(),
              train: MLPTrainConfig = MLPTrainConfig(),
              tracking: Optional[TrackingAdapter] = None,
              heldout_tracking: Optional[TrackingAdapter] = None) -> MLPAdapter:
    """Train an MLP adapter on DROID episodes (chunks at every start step).

    With ``holdout_fraction`` > 0 a first network is trained on the head of each
    episode and scored on the tail (the held-out error); the returned network is then
    trained on all chunks with the same settings. Deterministic on CPU for a seed.

    Args:
        episodes: DROID episodes (the fit data).
        config: architecture; its delta bounds are replaced by the training targets'.
        train: training settings.
        tracking: base model of a residual network (required when ``config.residual``).
        heldout_tracking: base model of the held-out run, fit on the episode heads only
            (see :func:`fit_tracking_with_holdout`); None uses ``tracking``, whose fit
            may have seen the held-out tails (the metadata says which).

    Raises:
        ValueError: a residual config without a tracking model, or no chunk to train on.

    """
    if config.residual and tracking is None:
        raise ValueError('a residual MLP needs a tracking model (train one first)')
    metadata = {'fit_episodes': [str(e.episode_id) for e in episodes],
                'train': asdict(train)}
    if train.holdout_fraction > 0:
        head, tail = holdout_split(episodes, train.holdout_fraction)
        if len(head) == 0 or len(tail) == 0:
            raise ValueError(f'episodes too short for a held-out split: {len(head)} fit '
                             f'and {len(tail)} held-out chunks')
        base = heldout_tracking if heldout_tracking is not None else tracking
        held = _train(head, config, train, base, 'mlp (held-out run)')
        metadata['heldout_joint_mae_rad'] = joint_mae(held, tail)
        if config.residual:
            metadata['heldout_base_joint_mae_rad'] = joint_mae(base, tail)
            metadata['heldout_base'] = ('fit on episode heads' if heldout_tracking is not None
                                        else 'fit on whole episodes (saw the tails)')
    everything = extract_chunks(episodes, stride=1)
    if len(everything) == 0:
        raise ValueError('no 15-step chunk in the episodes')
    adapter = _train(everything, config, train, tracking, 'mlp')
    metadata['train_joint_mae_rad'] = joint_mae(adapter, extract_chunks(episodes))
    adapter.metadata.update(metadata)
    return adapter
