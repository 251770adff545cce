"""Fitting the impedance model (:mod:`~ctrl_world_ros.robot.adapters.impedance`) to DROID.

The parameters (a few per joint, about 50 in all) are fit by L-BFGS on a smoothed
absolute error of the chunk positions plus a weak pull toward a shared physical prior
(and, with ``shrink_weight``, of each per-joint parameter toward its mean over the
joints: the shipped file's recipe, which generalises best to unseen episodes);
chunks during which the controller was halted (every joint still to 1e-7 rad while
commanded) are left out of the fit. :func:`select_history` then chooses the observer's
history settings on the same episodes, and :func:`measure_command_phase` measures when
DROID's commands arrive from the recorded targets.
"""

from dataclasses import asdict, dataclass
import json
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np
import torch

from ctrl_world_ros.robot.actions import MAX_JOINT_DELTA_RAD, normalize_joint_velocity
from ctrl_world_ros.robot.adapters.chunks import ChunkSet, extract_chunks
from ctrl_world_ros.robot.adapters.evaluation import predict_chunks
from ctrl_world_ros.robot.adapters.gripper import GripperModel
from ctrl_world_ros.robot.adapters.impedance import (
    HISTORY_CANDIDATES, HistoryConfig, ImpedanceAdapter, ImpedanceConfig,
    ImpedanceModel, PRIOR, SHRUNK)
from ctrl_world_ros.robot.adapters.tracking import flange_frame, FlangeFrame
from ctrl_world_ros.robot.episode import RecordedEpisode
from ctrl_world_ros.robot.kinematics import ForwardKinematics

PathLike = Union[str, Path]
"""A file path given as a string or a Path."""

HALT_STILL_RAD = 1e-7
"""A step in which every joint moves less than this (rad) while commanded is a halt."""

HALT_COMMAND = 0.2
"""Smallest largest-|command| of a step that counts as commanded for halt detection."""


@dataclass(frozen=True)
class ImpedanceFitConfig:
    """How :func:`fit_impedance` fits.

    Attributes:
        max_iterations: L-BFGS iterations.
        loss_scale: the fit minimises mean sqrt(e^2 + s^2) of the position errors e,
            rad (about the mean absolute error, smooth below s); 0 gives least squares.
        prior_weight: weight of the squared distance of the parameters to the shared
            prior (:data:`PRIOR`) added to the loss; 0 turns it off.
        shrink_weight: weight of the squared spread of each per-joint log parameter
            (:data:`SHRUNK`) about its mean over the joints added to the loss: the
            joints' values are shrunk toward a common one; 0 turns it off.
        pose_bias_weight: ridge weight of the squared pose-dependent torque gains
            (``ImpedanceConfig.pose_bias``) added to the loss, on top of the prior.
        stride: start-step stride of the fit chunks.
        drop_halted: leave out chunks in which the controller was halted.
        episode_weights: weigh every episode the same in the loss (else every chunk).

    """

    max_iterations: int = 200
    loss_scale: float = 0.002
    prior_weight: float = 1e-5
    shrink_weight: float = 0.0
    pose_bias_weight: float = 0.0
    stride: int = 3
    drop_halted: bool = True
    episode_weights: bool = True

    def __post_init__(self) -> None:
        """Validate the budget and weights."""
        if not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise ValueError(f'max_iterations must be an int >= 1, got '
                             f'{self.max_iterations!r}')
        if not self.loss_scale >= 0:
            raise ValueError(f'loss_scale must be >= 0, got {self.loss_scale!r}')
        for name in ('prior_weight', 'shrink_weight', 'pose_bias_weight'):
            if not getattr(self, name) >= 0:
                raise ValueError(f'{name} must be >= 0, got {getattr(self, name)!r}')
        if not isinstance(self.stride, int) or self.stride < 1:
            raise ValueError(f'stride must be an int >= 1, got {self.stride!r}')
        for name in ('drop_halted', 'episode_weights'):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f'{name} must be a bool, got {getattr(self, name)!r}')


def measure_command_phase(paths: Sequence[PathLike]) -> float:
    """Measure when DROID's commands arrive, from annotation files' recorded targets.

    DROID records the target it sent, ``action.joint_position = q_c + 0.2 v`` with
    q_c the joints when the command arrived. Fitting ``q_c - q[t] = phase (q[t+1] -
    q[t])`` by least squares over all steps gives the fraction of a step from the
    observation t to the command's arrival.

    Raises:
        ValueError: a file without the 15 Hz joint, velocity and target fields, or no
            motion to fit on.

    """
    numerator = denominator = 0.0
    for path in paths:
        data = json.loads(Path(path).read_text(encoding='utf-8'))
        try:
            q = np.asarray(data['observation.state.joint_position'], dtype=np.float64)
            v = np.asarray(data['action.joint_velocity'], dtype=np.float64)
            target = np.asarray(data['action.joint_position'], dtype=np.float64)
        except KeyError as error:
            raise ValueError(f'{path}: no 15 Hz field {error} (droid_subset layout '
                             'needed)') from error
        arrived = target - MAX_JOINT_DELTA_RAD * normalize_joint_velocity(v)
        step = (q[1:] - q[:-1]).ravel()
        offset = (arrived[:-1] - q[:-1]).ravel()
        numerator += float(step @ offset)
        denominator += float(step @ step)
    if denominator <= 0.0:
        raise ValueError('no joint motion to measure the command phase on')
    return numerator / denominator


def halted_chunks(chunks: ChunkSet) -> np.ndarray:
    """Return a bool [M] mask of the chunks with a halted step (module doc)."""
    positions = np.concatenate([chunks.q0[:, None], chunks.targets], axis=1)
    still = np.abs(np.diff(positions, axis=1)).max(axis=2) < HALT_STILL_RAD
    commanded = np.abs(chunks.velocities).max(axis=2) > HALT_COMMAND
    return (still & commanded).any(axis=1)


def _select(chunks: ChunkSet, keep: np.ndarray) -> ChunkSet:
    return ChunkSet(chunks.q0[keep], chunks.velocities[keep], chunks.targets[keep],
                    chunks.episode[keep], chunks.start[keep])


def _loss(model: ImpedanceModel, q0: torch.Tensor, commands: torch.Tensor,
          targets: torch.Tensor, frame: FlangeFrame, weights: torch.Tensor,
          fit: ImpedanceFitConfig) -> torch.Tensor:
    positions, _ = model(q0, commands, frame)
    squared = (positions - targets) ** 2
    scale = fit.loss_scale
    per_chunk = torch.mean(torch.sqrt(squared + scale ** 2) if scale > 0 else squared,
                           dim=(1, 2))
    loss = torch.mean(per_chunk * weights)
    if fit.prior_weight > 0:
        penalty = sum(torch.sum((p - PRIOR[name][0]) ** 2)
                      for name, p in model.named_parameters() if p.requires_grad)
        loss = loss + fit.prior_weight * penalty
    if fit.shrink_weight > 0:
        spread = sum(torch.sum((p - p.mean()) ** 2) for name, p in model.named_parameters()
                     if name in SHRUNK and p.requires_grad)
        loss = loss + fit.shrink_weight * spread
    if fit.pose_bias_weight > 0 and model.bias_gain.requires_grad:
        loss = loss + fit.pose_bias_weight * torch.sum(model.bias_gain ** 2)
    return loss


def fit_impedance_chunks(chunks: ChunkSet, config: ImpedanceConfig = ImpedanceConfig(),
                         fit: ImpedanceFitConfig = ImpedanceFitConfig(),
                         fk: Optional[ForwardKinematics] = None) -> ImpedanceModel:
    """Fit an impedance model to chunks (all of them; no halt filtering here).

    Raises:
        ValueError: no chunk.

    """
    if len(chunks) == 0:
        raise ValueError('no 15-step chunk to fit the impedance model on')
    fk = fk or ForwardKinematics()
    q0 = torch.from_numpy(chunks.q0)
    commands = torch.from_numpy(normalize_joint_velocity(chunks.velocities))
    targets = torch.from_numpy(chunks.targets)
    with torch.no_grad():
        frame = flange_frame(fk, q0)
    model = ImpedanceModel(config, fk)
    weights = torch.ones(len(chunks), dtype=torch.float64)
    if fit.episode_weights:  # every episode weighs the same, as in cross-validation
        counts = np.bincount(chunks.episode)
        present = np.count_nonzero(counts)
        weights = torch.from_numpy(len(chunks) / (present * counts[chunks.episode]))
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=fit.max_iterations,
                                  line_search_fn='strong_wolfe', tolerance_grad=1e-12,
                                  tolerance_change=1e-14, history_size=20)

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = _loss(model, q0, commands, targets, frame, weights, fit)
        loss.backward()
        return loss

    optimizer.step(closure)
    return model.eval()


def fit_impedance(episodes: Sequence[RecordedEpisode], config: ImpedanceConfig = ImpedanceConfig(),
                  fit: ImpedanceFitConfig = ImpedanceFitConfig()) -> ImpedanceAdapter:
    """Fit an impedance adapter on DROID episodes (chunks every ``fit.stride`` steps).

    The gripper model is chosen on the same episodes. The adapter's ``metadata``
    records the fit episodes and settings, the chunks left out as halted, and the
    training error (joint MAE over 15-step chunks every 5th step, rad).

    Raises:
        ValueError: no 15-step chunk in the episodes (after leaving out halts).

    """
    fk = ForwardKinematics()
    chunks = extract_chunks(episodes, stride=fit.stride)
    halted = halted_chunks(chunks) if fit.drop_halted else np.zeros(len(chunks), dtype=bool)
    model = fit_impedance_chunks(_select(chunks, ~halted), config, fit, fk)
    adapter = ImpedanceAdapter(model, fk=fk, gripper=GripperModel.fit(episodes))
    evaluation = extract_chunks(episodes)
    train_mae = float(np.mean(np.abs(adapter.predict(evaluation.q0, evaluation.velocities)
                                     - evaluation.targets)))
    adapter.metadata.update({
        'fit_episodes': [str(e.episode_id) for e in episodes],
        'fit': asdict(fit),
        'fit_chunks': int((~halted).sum()),
        'halted_chunks_left_out': int(halted.sum()),
        'train_joint_mae_rad': train_mae,
    })
    return adapter


def select_history(adapter: ImpedanceAdapter, episodes: Sequence[RecordedEpisode],
                   candidates: Sequence[HistoryConfig] = HISTORY_CANDIDATES
                   ) -> ImpedanceAdapter:
    """Choose the history settings with the lowest joint MAE on ``episodes``.

    Scores each candidate on the episodes' 15-step chunks (every 5th start), each
    chunk given up to the candidates' largest ``steps`` of what came before it
    (:func:`~ctrl_world_ros.robot.adapters.evaluation.predict_chunks`); the episodes
    are typically the ones the adapter was fit on (no held-out data is looked at).

    Returns:
        the adapter with the chosen settings (the model shared); its metadata's
        ``history_selection`` holds every candidate's error.

    Raises:
        ValueError: no candidate, or no 15-step chunk in the episodes.

    """
    if not candidates:
        raise ValueError('no history candidate to choose from')
    chunks = extract_chunks(episodes)
    if len(chunks) == 0:
        raise ValueError('no 15-step chunk to choose the history settings on')
    steps = max(c.steps for c in candidates)
    errors = [float(np.mean(np.abs(predict_chunks(adapter.with_history(c), chunks, episodes,
                                                  steps) - chunks.targets)))
              for c in candidates]
    best = adapter.with_history(candidates[int(np.argmin(errors))])
    best.metadata = {**best.metadata, 'history_selection': [
        {**asdict(c), 'joint_mae_rad': e} for c, e in zip(candidates, errors)]}
    return best
