"""The fitted impedance model blended with the official Ctrl-World adapter (``blend``).

The two predict the arm differently: the impedance model (:mod:`.impedance`) is the
controller's physics fit on the 9 DROID episodes here, the official network was
trained on far more of DROID. Their errors on an unseen episode are far from equal
and only partly shared, so their weighted mean ``w q_fitted + (1 - w) q_official``
is closer to the measured joints than either (leave-one-episode-out, docs/results.md).
The weight is chosen by cross-validation (:data:`BLEND_WEIGHT`); the gripper follows
the fitted model's gripper dynamics.
"""

from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np

from ctrl_world_ros.robot.adapters.base import JointVelocityAdapter
from ctrl_world_ros.robot.adapters.chunks import ChunkSet

BLEND_WEIGHT = 0.45
"""Weight of the fitted impedance model in the shipped blend: the weight of
:data:`WEIGHT_GRID` with the lowest mean leave-one-episode-out joint MAE over the 9
DROID folds (a nested selection, each fold's weight by an inner leave-one-episode-out
on its own episodes, picks 0.35 to 0.5; docs/results.md)."""

WEIGHT_GRID: Tuple[float, ...] = tuple(round(0.05 * i, 2) for i in range(21))
"""Weights scored on every cross-validation fold (0, 0.05, ..., 1)."""


@dataclass(frozen=True)
class BlendConfig:
    """How the two predictions are mixed.

    Attributes:
        weight: weight of the fitted adapter, in [0, 1]; the official adapter gets
            ``1 - weight``.

    """

    weight: float = BLEND_WEIGHT

    def __post_init__(self) -> None:
        """Validate the weight."""
        if isinstance(self.weight, bool) or not isinstance(self.weight, (int, float)) or \
                not 0.0 <= self.weight <= 1.0:
            raise ValueError(f'blend weight must be a number in [0, 1], got {self.weight!r}')


class BlendAdapter(JointVelocityAdapter):
    """Weighted mean of a fitted adapter's and the official adapter's joint predictions.

    Attributes:
        fitted: the fitted adapter (the shipped ``impedance`` by default).
        official: the official Ctrl-World adapter (or any other second adapter).
        config: the blend weight.

    """

    name = 'blend'

    def __init__(self, fitted: JointVelocityAdapter, official: JointVelocityAdapter,
                 config: BlendConfig = BlendConfig()) -> None:
        """Blend ``fitted`` (weight ``config.weight``) with ``official``."""
        if not isinstance(config, BlendConfig):
            raise ValueError(f'config must be a BlendConfig, got {type(config).__name__}')
        self.fitted = fitted
        self.official = official
        self.config = config

    @property
    def weight(self) -> float:
        """Return the weight of the fitted adapter."""
        return float(self.config.weight)

    @property
    def metadata(self) -> dict:
        """Return the fitted adapter's metadata with the blend weight."""
        return {**getattr(self.fitted, 'metadata', {}), 'blend_weight': self.weight}

    def predictions(self, q0: np.ndarray, velocities: np.ndarray
                    ) -> Tuple[np.ndarray, np.ndarray]:
        """Return the fitted and the official positions for the same inputs."""
        return self.fitted.predict(q0, velocities), self.official.predict(q0, velocities)

    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, N, 7] from validated q0 [B, 7] and velocities [B, N, 7]."""
        fitted, official = self.predictions(q0, velocities)
        return self.weight * fitted + (1.0 - self.weight) * official

    def predict_gripper(self, g0: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """Gripper positions [..., N] of the fitted adapter's gripper model.

        Raises:
            AttributeError: the fitted adapter models no gripper.

        """
        if not hasattr(self.fitted, 'predict_gripper'):
            raise AttributeError(f'{self.fitted!r} models no gripper')
        return self.fitted.predict_gripper(g0, commands)

    def weight_errors(self, chunks: ChunkSet,
                      weights: Sequence[float] = WEIGHT_GRID) -> Tuple[float, ...]:
        """Return the joint MAE, rad, over ``chunks`` of the blend at each of ``weights``.

        Raises:
            ValueError: no chunk, or a weight outside [0, 1].

        """
        if len(chunks) == 0:
            raise ValueError('no chunk to evaluate on')
        for weight in weights:
            BlendConfig(weight)
        fitted, official = self.predictions(chunks.q0, chunks.velocities)
        return tuple(float(np.mean(np.abs(w * fitted + (1.0 - w) * official - chunks.targets)))
                     for w in weights)

    def __repr__(self) -> str:
        """Return the kinds blended and the weight."""
        return (f'BlendAdapter(fitted={self.fitted.name!r}, official={self.official.name!r}, '
                f'weight={self.weight})')


def nested_weight_selection(fold_errors: Sequence[Sequence[float]],
                            weights: Sequence[float] = WEIGHT_GRID) -> dict:
    """Choose the blend weight of each fold on the other folds (a nested selection).

    Args:
        fold_errors: per fold, the held-out joint MAE at each of ``weights``
            (:meth:`BlendAdapter.weight_errors`).
        weights: the weights scored.

    Returns:
        ``{'joint_mae_rad': mean over folds of each fold's error at its weight,
        'folds': [{'weight', 'joint_mae_rad'}, ...], 'weight_all_folds': the weight
        with the lowest mean over all folds, 'joint_mae_rad_all_folds': that mean}``.
        The other folds' errors come from refits that saw the held-out episode (a
        fully nested selection would refit on 2 episodes fewer), so the figure is
        close to, not exactly, an unseen episode's.

    Raises:
        ValueError: fewer than two folds, or rows of another length than ``weights``.

    """
    errors = np.asarray(fold_errors, dtype=np.float64)
    if errors.ndim != 2 or errors.shape[0] < 2 or errors.shape[1] != len(weights):
        raise ValueError(f'expected >= 2 folds of {len(weights)} errors, got shape '
                         f'{list(errors.shape)}')
    folds = []
    for k in range(errors.shape[0]):
        others = np.delete(errors, k, axis=0).mean(axis=0)
        best = int(np.argmin(others))
        folds.append({'weight': float(weights[best]), 'joint_mae_rad': float(errors[k, best])})
    mean = errors.mean(axis=0)
    return {
        'joint_mae_rad': float(np.mean([f['joint_mae_rad'] for f in folds])),
        'folds': folds,
        'weight_all_folds': float(weights[int(np.argmin(mean))]),
        'joint_mae_rad_all_folds': float(mean.min()),
    }
