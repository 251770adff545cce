"""A fitted model of how DROID's arm tracks its joint targets (the lag of the real arm).

DROID sends the target q + 0.2 v to a hybrid joint/Cartesian impedance controller
each 1/15 s step; the arm moves only about a quarter of the way. The model, per chunk
of commands with the flange Jacobian J = J(q) at the chunk's first position:

- effective joint stiffness and damping of the controller
  ``K = diag(k_q) + J^T diag(k_x) J``, ``D = diag(d_q) + J^T diag(d_x) J`` (J of a
  tool point a fitted distance along the flange z axis), and the
  quasi-static drive of a command ``u_t = h(G v_t)`` with ``G = (D + c K)^-1 K``
  (the Cartesian terms couple the joints and make the gain pose-dependent);
- ``h``: a per-joint piecewise-linear input nonlinearity (friction dead zone, and
  with ``asymmetric`` a direction-dependent part, as gravity loads some joints),
  ``h(x) = x + sum_m w_m clip(x, -c_m, c_m) + sum_m p_m clip(x, 0, c_m)``;
- per-joint ARX lag of the arm's dynamics,
  ``dq_t = sum_k a_k dq_{t-k} + sum_j b_j u_{t-j}``; the unknown history before the
  chunk is the steady state of the first command (the arm is usually already moving
  at about the commanded rate).

Positions are q0 + cumulative dq. The parameters are fit to the chunk positions by
L-BFGS on a smoothed absolute error, the structure is chosen by held-out error, and
the result is saved as readable JSON.
"""

from dataclasses import asdict, dataclass, field
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple, TypeVar

import numpy as np
import torch

from ctrl_world_ros.robot.actions import ARM_DOF
from ctrl_world_ros.robot.adapters.base import CHUNK_STEPS
from ctrl_world_ros.robot.adapters.chunks import ChunkSet, extract_chunks, holdout_split
from ctrl_world_ros.robot.adapters.json_file import JsonFileAdapter
from ctrl_world_ros.robot.episode import RecordedEpisode
from ctrl_world_ros.robot.kinematics import ForwardKinematics

FORMAT = 'ctrl_world_ros.tracking_adapter'
"""Value of the ``format`` field of a tracking-adapter JSON file."""

FORMAT_VERSION = 1
"""Version of the tracking-adapter JSON layout."""

_DRIVE_SCALE = 5.0
"""Fixed scale of G v before the nonlinearity (keeps the knots in command units)."""

_JACOBIAN_STEP = 1e-6
"""Central-difference step of the flange Jacobian, rad."""


@dataclass(frozen=True)
class TrackingConfig:
    """Structure of the tracking model.

    Attributes:
        ar_order: number of past joint changes in the ARX lag (>= 0).
        input_order: number of current and past drives in the ARX lag (>= 1).
        knots: clip levels c_m of the dead-zone nonlinearity (positive, increasing);
            empty for a linear model.
        asymmetric: let the nonlinearity differ between positive and negative drives.
        hybrid: couple the joints through the Jacobian (the Cartesian impedance);
            False gives independent joints (G = identity).
        tool_offset: fit the distance of the Cartesian impedance's tool point along
            the flange z axis (else the flange itself); only with ``hybrid``.
        friction: where the nonlinearity acts: ``'torque'`` on the controller's joint
            torques K v (friction eats the weak torques of null-space motions), or
            ``'velocity'`` on the quasi-static joint rates G v.

    """

    ar_order: int = 2
    input_order: int = 3
    knots: Tuple[float, ...] = (0.05, 0.1, 0.2, 0.4)
    asymmetric: bool = True
    hybrid: bool = True
    tool_offset: bool = True
    friction: str = 'torque'

    def __post_init__(self) -> None:
        """Validate the orders and knots."""
        if not isinstance(self.ar_order, int) or self.ar_order < 0:
            raise ValueError(f'ar_order must be an int >= 0, got {self.ar_order!r}')
        if not isinstance(self.input_order, int) or self.input_order < 1:
            raise ValueError(f'input_order must be an int >= 1, got {self.input_order!r}')
        knots = tuple(float(k) for k in self.knots)
        if any(k <= 0 for k in knots) or list(knots) != sorted(set(knots)):
            raise ValueError(f'knots must be positive and increasing, got {self.knots!r}')
        object.__setattr__(self, 'knots', knots)
        if self.friction not in ('torque', 'velocity'):
            raise ValueError(f"friction must be 'torque' or 'velocity', got "
                             f'{self.friction!r}')
        for name in ('asymmetric', 'hybrid', 'tool_offset'):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f'{name} must be a bool, got {getattr(self, name)!r}')


@dataclass(frozen=True)
class TrackingFitConfig:
    """How :func:`fit_tracking` fits and selects a tracking model.

    Attributes:
        candidates: model structures to try; the one with the lowest held-out error
            is refit on all chunks of all episodes.
        selection: ``'episodes'``: held-out error by leave-one-episode-out (each
            episode's chunks scored by a fit on the others; needs >= 2 episodes);
            ``'tail'``: fit on the head of each episode, score on its tail.
        holdout_fraction: tail of each episode held out by ``'tail'`` selection and
            by the head-only model of :func:`fit_tracking_with_holdout`.
        max_iterations: L-BFGS iterations per fit.
        loss_scale: the fit minimises mean sqrt(e^2 + s^2) of the position errors e,
            rad (about the mean absolute error, smooth below s); 0 gives least squares.

    """

    candidates: Tuple[TrackingConfig, ...] = (
        TrackingConfig(ar_order=1, input_order=2, friction='torque'),
        TrackingConfig(ar_order=1, input_order=2, friction='velocity'),
        TrackingConfig(ar_order=2, input_order=3, friction='torque'),
        TrackingConfig(ar_order=2, input_order=3, friction='velocity'),
    )
    selection: str = 'episodes'
    holdout_fraction: float = 0.2
    max_iterations: int = 300
    loss_scale: float = 0.002

    def __post_init__(self) -> None:
        """Validate the candidates and budget."""
        if not self.candidates or not all(isinstance(c, TrackingConfig)
                                          for c in self.candidates):
            raise ValueError(f'candidates must be TrackingConfigs, got {self.candidates!r}')
        if self.selection not in ('episodes', 'tail'):
            raise ValueError(f"selection must be 'episodes' or 'tail', got "
                             f'{self.selection!r}')
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f'holdout_fraction must be in (0, 1), got '
                             f'{self.holdout_fraction!r}')
        if not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise ValueError(f'max_iterations must be an int >= 1, got '
                             f'{self.max_iterations!r}')
        if not self.loss_scale >= 0:
            raise ValueError(f'loss_scale must be >= 0, got {self.loss_scale!r}')


class FlangeFrame(NamedTuple):
    """Flange Jacobian and z axis at M joint positions (base frame).

    Attributes:
        jacobian: [M, 6, 7] geometric Jacobian (linear m/rad, then angular rad/rad).
        z_axis: [M, 3] unit z axis of the flange.

    """

    jacobian: torch.Tensor
    z_axis: torch.Tensor


def flange_frame(fk: ForwardKinematics, q: torch.Tensor) -> FlangeFrame:
    """Flange Jacobian and z axis at q [M, 7], rad (see :class:`FlangeFrame`).

    The Jacobian is a central difference of :meth:`ForwardKinematics.flange_matrix`.
    """
    q = q.to(dtype=torch.float64)
    count = q.shape[0]
    offsets = torch.eye(ARM_DOF, dtype=torch.float64) * _JACOBIAN_STEP
    probes = torch.cat([q[:, None] + offsets, q[:, None] - offsets], dim=1)
    matrices = fk.flange_matrix(probes.reshape(-1, ARM_DOF)).reshape(count, 2, ARM_DOF, 4, 4)
    plus, minus = matrices[:, 0], matrices[:, 1]
    linear = (plus[..., :3, 3] - minus[..., :3, 3]) / (2 * _JACOBIAN_STEP)
    centre = fk.flange_matrix(q)
    rotation = centre[:, None, :3, :3]
    skew = (plus[..., :3, :3] - minus[..., :3, :3]) / (2 * _JACOBIAN_STEP) @ \
        rotation.transpose(-1, -2)
    angular = torch.stack([skew[..., 2, 1] - skew[..., 1, 2], skew[..., 0, 2] - skew[..., 2, 0],
                           skew[..., 1, 0] - skew[..., 0, 1]], dim=-1) / 2
    jacobian = torch.cat([linear, angular], dim=-1).transpose(1, 2)
    return FlangeFrame(jacobian, centre[:, :3, 2])


_State = TypeVar('_State')


def simulate_chunks(fk: ForwardKinematics, q0: torch.Tensor, commands: torch.Tensor,
                    model: Callable[[torch.Tensor, torch.Tensor, FlangeFrame, Optional[_State]],
                                    Tuple[torch.Tensor, _State]],
                    state: Optional[_State] = None) -> Tuple[torch.Tensor, Optional[_State]]:
    """Run ``model`` chunk by chunk over commands [M, N, 7] from q0 [M, 7] (torch).

    Each 15-step chunk starts at the last predicted position, with the flange frame
    (Jacobian, no gradient) at that position; ``model(start, chunk, frame, state)`` returns
    the chunk's positions [M, n, 7] and the state the next chunk starts from. Returns
    positions [M, N, 7] and the final state.
    """
    out = []
    start = q0
    for first in range(0, commands.shape[1], CHUNK_STEPS):
        with torch.no_grad():
            frame = flange_frame(fk, start.detach())
        positions, state = model(start, commands[:, first:first + CHUNK_STEPS], frame, state)
        out.append(positions)
        start = positions[:, -1]
    return torch.cat(out, dim=1), state


class TrackingModel(torch.nn.Module):
    """The tracking model's parameters and its differentiable chunk simulation."""

    def __init__(self, config: TrackingConfig) -> None:
        """Initialise the parameters of ``config`` (about the measured 0.048 gain)."""
        super().__init__()
        self.config = config
        na, nb, nk = config.ar_order, config.input_order, len(config.knots)
        feedback = 0.5 if na else 0.0
        gain = 0.048 / _DRIVE_SCALE if config.hybrid else 0.048
        self.register_buffer('knots', torch.tensor(config.knots, dtype=torch.float64))
        self.a = torch.nn.Parameter(torch.full((na, ARM_DOF), feedback / max(na, 1),
                                               dtype=torch.float64))
        self.b = torch.nn.Parameter(torch.full((nb, ARM_DOF), gain * (1 - feedback) / nb,
                                               dtype=torch.float64))
        self.w = torch.nn.Parameter(torch.zeros(nk, ARM_DOF, dtype=torch.float64))
        self.p = torch.nn.Parameter(torch.zeros(nk if config.asymmetric else 0, ARM_DOF,
                                                dtype=torch.float64))
        self.log_kq = torch.nn.Parameter(torch.zeros(ARM_DOF, dtype=torch.float64))
        self.log_kx = torch.nn.Parameter(torch.zeros(6, dtype=torch.float64))
        self.log_dq = torch.nn.Parameter(torch.zeros(ARM_DOF, dtype=torch.float64))
        self.log_dx = torch.nn.Parameter(torch.zeros(6, dtype=torch.float64))
        self.log_c = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))
        self.tool = torch.nn.Parameter(torch.tensor(0.1 if config.tool_offset else 0.0,
                                                    dtype=torch.float64))
        frozen = []
        if not config.hybrid:
            frozen = ['log_kq', 'log_kx', 'log_dq', 'log_dx', 'log_c', 'tool']
        elif not config.tool_offset:
            frozen = ['tool']
        for name in frozen:
            getattr(self, name).requires_grad_(False)

    def controller(self, frame: FlangeFrame) -> Tuple[torch.Tensor, torch.Tensor]:
        """Stiffness K and admittance (D + c K)^-1, each [M, 7, 7], at M flange frames."""
        count = frame.jacobian.shape[0]
        if not self.config.hybrid:
            eye = torch.eye(ARM_DOF, dtype=torch.float64).expand(count, ARM_DOF, ARM_DOF)
            return eye, eye
        linear, angular = frame.jacobian[:, :3], frame.jacobian[:, 3:]
        linear = linear + self.tool * torch.cross(
            angular, frame.z_axis[:, :, None].expand_as(angular), dim=1)
        jacobian = torch.cat([linear, angular], dim=1)
        jt = jacobian.transpose(1, 2)
        stiffness = torch.diag_embed(self.log_kq.exp()) + jt @ torch.diag(self.log_kx.exp()) \
            @ jacobian
        damping = torch.diag_embed(self.log_dq.exp()) + jt @ torch.diag(self.log_dx.exp()) \
            @ jacobian
        eye = torch.eye(ARM_DOF, dtype=torch.float64).expand(count, ARM_DOF, ARM_DOF)
        return stiffness, torch.linalg.solve(damping + self.log_c.exp() * stiffness, eye)

    def drive(self, frame: FlangeFrame, velocities: torch.Tensor) -> torch.Tensor:
        """Drives u [M, N, 7] of commands [M, N, 7] (module doc; friction as configured)."""
        stiffness, admittance = self.controller(frame)
        scale = _DRIVE_SCALE if self.config.hybrid else 1.0
        if self.config.friction == 'torque':
            torque = torch.einsum('mij,mnj->mni', stiffness, velocities) * scale
            return torch.einsum('mij,mnj->mni', admittance, self.nonlinearity(torque))
        gain = admittance @ stiffness
        return self.nonlinearity(torch.einsum('mij,mnj->mni', gain, velocities) * scale)

    def nonlinearity(self, x: torch.Tensor) -> torch.Tensor:
        """Per-joint dead zone h(x) [..., 7] of drives x [..., 7]."""
        if not len(self.config.knots):
            return x
        clipped = torch.stack([torch.clamp(x, -c, c) for c in self.config.knots], dim=-2)
        out = x + (clipped * self.w).sum(dim=-2)
        if self.config.asymmetric:
            positive = torch.stack([torch.clamp(x, 0.0, c) for c in self.config.knots],
                                   dim=-2)
            out = out + (positive * self.p).sum(dim=-2)
        return out

    def steady_gain(self) -> torch.Tensor:
        """Per-joint steady-state ratio [7] of joint change per step to drive."""
        return self.b.sum(0) / (1 - self.a.sum(0))

    def forward(self, q0: torch.Tensor, velocities: torch.Tensor, frame: FlangeFrame,
                history: Optional[Tuple[List[torch.Tensor], List[torch.Tensor]]] = None
                ) -> Tuple[torch.Tensor, Tuple[List[torch.Tensor], List[torch.Tensor]]]:
        """Simulate commands [M, N, 7] from q0 [M, 7] with the flange frames at q0.

        Returns positions [M, N, 7] and the ARX history (past joint changes, past
        drives) to continue from; ``history`` None starts from the steady state of
        the first command.
        """
        drive = self.drive(frame, velocities)
        na, nb = self.config.ar_order, self.config.input_order
        if history is None:
            first = drive[:, 0]
            changes = [self.steady_gain() * first] * na
            drives = [first] * (nb - 1)
        else:
            changes, drives = list(history[0]), list(history[1])
        steps = []
        for t in range(velocities.shape[1]):
            drives.append(drive[:, t])
            change = sum(self.b[j] * drives[-1 - j] for j in range(nb))
            for k in range(na):
                change = change + self.a[k] * changes[-1 - k]
            changes.append(change)
            steps.append(change)
        positions = q0[:, None] + torch.cumsum(torch.stack(steps, dim=1), dim=1)
        keep_changes = changes[len(changes) - na:] if na else []
        keep_drives = drives[len(drives) - (nb - 1):] if nb > 1 else []
        return positions, (keep_changes, keep_drives)

    def parameters_dict(self) -> Dict[str, list]:
        """Return the fitted parameters as nested lists (for JSON)."""
        return {name: p.detach().cpu().numpy().tolist() for name, p in self.named_parameters()}

    def load_parameters_dict(self, params: Dict[str, list]) -> None:
        """Set the parameters from :meth:`parameters_dict` output (shapes checked)."""
        expected = dict(self.named_parameters())
        if set(params) != set(expected):
            raise ValueError(f'tracking parameters {sorted(params)} differ from the '
                             f'expected {sorted(expected)}')
        with torch.no_grad():
            for name, param in expected.items():
                value = torch.as_tensor(np.asarray(params[name], dtype=np.float64))
                if value.shape != param.shape:
                    raise ValueError(f'tracking parameter {name!r} has shape '
                                     f'{list(value.shape)}, expected {list(param.shape)}')
                param.copy_(value)


class TrackingAdapter(JsonFileAdapter):
    """The fitted tracking model (module doc) as an adapter.

    Any N: the ARX state carries over from step to step; the Jacobian is refreshed
    at the predicted position every 15 steps (the chunk length it was fit on).
    """

    name = 'tracking'
    file_format = FORMAT
    file_version = FORMAT_VERSION
    file_kind = 'tracking adapter'

    def __init__(self, model: TrackingModel, metadata: Optional[dict] = None,
                 fk: Optional[ForwardKinematics] = None) -> None:
        """Wrap a fitted :class:`TrackingModel` (``metadata``: fit summary, free form)."""
        self.model = model.eval()
        self.metadata = dict(metadata or {})
        self._fk = fk or ForwardKinematics()

    @property
    def config(self) -> TrackingConfig:
        """Return the model structure."""
        return self.model.config

    def simulate(self, q0: torch.Tensor, velocities: torch.Tensor) -> torch.Tensor:
        """Differentiable positions [M, N, 7] from q0 [M, 7], velocities [M, N, 7] (torch)."""
        return simulate_chunks(self._fk, q0, velocities, self.model)[0]

    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, N, 7] from validated q0 [B, 7] and velocities [B, N, 7]."""
        with torch.no_grad():
            positions = self.simulate(torch.from_numpy(q0), torch.from_numpy(velocities))
        return positions.numpy()

    def _json_fields(self) -> dict:
        """Return the JSON-ready config and parameters."""
        return {
            'config': asdict(self.config),
            'parameters': self.model.parameters_dict(),
        }

    @classmethod
    def _from_json_fields(cls, data: dict, source: str) -> 'TrackingAdapter':
        """Build from the config and parameters fields."""
        config = dict(data['config'])
        config['knots'] = tuple(config.get('knots', ()))
        model = TrackingModel(TrackingConfig(**config))
        model.load_parameters_dict(data['parameters'])
        return cls(model, data.get('metadata'))

    @classmethod
    def fit(cls, episodes: Sequence[RecordedEpisode],
            config: TrackingFitConfig = TrackingFitConfig()) -> 'TrackingAdapter':
        """Fit on DROID episodes; see :func:`fit_tracking`."""
        return fit_tracking(episodes, config)


@dataclass(frozen=True)
class _Prepared:
    """Chunks as tensors, with the Jacobian at each chunk start."""

    q0: torch.Tensor
    velocities: torch.Tensor
    targets: torch.Tensor
    frame: FlangeFrame = field(repr=False)


def _prepare(chunks: ChunkSet, fk: ForwardKinematics) -> _Prepared:
    q0 = torch.from_numpy(chunks.q0)
    with torch.no_grad():
        frame = flange_frame(fk, q0)
    return _Prepared(q0, torch.from_numpy(chunks.velocities),
                     torch.from_numpy(chunks.targets), frame)


def _fit_model(config: TrackingConfig, data: _Prepared,
               fit: TrackingFitConfig) -> TrackingModel:
    model = TrackingModel(config)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=fit.max_iterations,
                                  line_search_fn='strong_wolfe', tolerance_grad=1e-12,
                                  tolerance_change=1e-15)
    scale = fit.loss_scale

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        positions, _ = model(data.q0, data.velocities, data.frame)
        squared = (positions - data.targets) ** 2
        loss = torch.mean(torch.sqrt(squared + scale ** 2) if scale > 0 else squared)
        loss.backward()
        return loss

    optimizer.step(closure)
    return model.eval()


def _mae(model: TrackingModel, data: _Prepared) -> float:
    with torch.no_grad():
        positions, _ = model(data.q0, data.velocities, data.frame)
    return float(torch.mean(torch.abs(positions - data.targets)))


def _heldout_scores(episodes: Sequence[RecordedEpisode], config: TrackingFitConfig,
                    fk: ForwardKinematics) -> List[float]:
    """Held-out joint MAE (rad) of each candidate, pooled over the held-out chunks."""
    if config.selection == 'episodes':
        if len(episodes) < 2:
            raise ValueError(f'leave-one-episode-out selection needs >= 2 episodes, got '
                             f'{len(episodes)} (use the tail selection)')
        splits = []
        for index in range(len(episodes)):
            rest = [e for k, e in enumerate(episodes) if k != index]
            splits.append((extract_chunks(rest, stride=1), extract_chunks([episodes[index]])))
    else:
        splits = [holdout_split(episodes, config.holdout_fraction)]
    splits = [(_prepare(fit, fk), _prepare(held, fk)) for fit, held in splits
              if len(fit) and len(held)]
    if not splits:
        raise ValueError('episodes too short for a held-out split (no 15-step chunk)')
    scores = []
    for candidate in config.candidates:
        total = count = 0.0
        for fit_data, held_data in splits:
            size = held_data.targets.numel()
            total += _mae(_fit_model(candidate, fit_data, config), held_data) * size
            count += size
        scores.append(total / count)
    return scores


def fit_tracking_with_holdout(episodes: Sequence[RecordedEpisode],
                              config: TrackingFitConfig = TrackingFitConfig()
                              ) -> Tuple[TrackingAdapter, TrackingAdapter]:
    """Fit a tracking adapter; also return the selected structure fit on episode heads.

    Each candidate structure is scored by its held-out error (``config.selection``);
    the best is refit on all chunks (every start step) of all episodes. The adapter's
    ``metadata`` records the candidates' held-out errors and the final training error
    (joint MAE over 15-step chunks every 5th step, rad).

    Returns:
        (adapter fit on everything, the same structure fit on the first
        1 - ``holdout_fraction`` of each episode); the second gives honest held-out
        errors on the episode tails to models built on top of it.

    Raises:
        ValueError: too few episodes or chunks for the held-out split.

    """
    fk = ForwardKinematics()
    scores = _heldout_scores(episodes, config, fk)
    best = config.candidates[int(np.argmin(scores))]
    everything = _prepare(extract_chunks(episodes, stride=1), fk)
    if everything.targets.numel() == 0:
        raise ValueError('no 15-step chunk in the episodes')
    model = _fit_model(best, everything, config)
    train_mae = _mae(model, _prepare(extract_chunks(episodes), fk))
    metadata = {
        'fit_episodes': [str(e.episode_id) for e in episodes],
        'selection': config.selection,
        'loss_scale': config.loss_scale,
        'candidates': [{'config': asdict(c), 'heldout_joint_mae_rad': s}
                       for c, s in zip(config.candidates, scores)],
        'heldout_joint_mae_rad': min(scores),
        'train_joint_mae_rad': train_mae,
    }
    return TrackingAdapter(model, metadata, fk), fit_tracking_heads(episodes, best, config)


def fit_tracking_heads(episodes: Sequence[RecordedEpisode], structure: TrackingConfig,
                       config: TrackingFitConfig = TrackingFitConfig()) -> TrackingAdapter:
    """Fit ``structure`` on the first 1 - ``holdout_fraction`` of each episode only.

    The base model for honest held-out errors, on the episode tails, of models built
    on top of a tracking model (a residual MLP).

    Raises:
        ValueError: no 15-step chunk in the episode heads.

    """
    fk = ForwardKinematics()
    head, _ = holdout_split(episodes, config.holdout_fraction)
    if len(head) == 0:
        raise ValueError('episodes too short for a held-out split (no 15-step chunk)')
    model = _fit_model(structure, _prepare(head, fk), config)
    return TrackingAdapter(model, {'fit': 'episode heads only',
                                   'holdout_fraction': config.holdout_fraction}, fk)


def fit_tracking(episodes: Sequence[RecordedEpisode],
                 config: TrackingFitConfig = TrackingFitConfig()) -> TrackingAdapter:
    """Fit a tracking adapter on DROID episodes (see :func:`fit_tracking_with_holdout`).

    Raises:
        ValueError: too few episodes or chunks for the held-out split.

    """
    return fit_tracking_with_holdout(episodes, config)[0]


def fit_tracking_structure(episodes: Sequence[RecordedEpisode], structure: TrackingConfig,
                           config: TrackingFitConfig = TrackingFitConfig()
                           ) -> TrackingAdapter:
    """Fit one given ``structure`` on all chunks (every start step), no selection.

    The refit of cross-validation folds: the structure was already chosen.

    Raises:
        ValueError: no 15-step chunk in the episodes.

    """
    fk = ForwardKinematics()
    everything = _prepare(extract_chunks(episodes, stride=1), fk)
    if everything.targets.numel() == 0:
        raise ValueError('no 15-step chunk in the episodes')
    model = _fit_model(structure, everything, config)
    return TrackingAdapter(model, {'fit_episodes': [str(e.episode_id) for e in episodes],
                                   'structure': 'given (no selection)',
                                   'loss_scale': config.loss_scale}, fk)
