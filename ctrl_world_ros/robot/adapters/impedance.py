"""A physical model of the Franka arm under DROID's joint-velocity control (``impedance``).

How DROID drives the arm: each 1/15 s control step the command v (rescaled as in
:func:`ctrl_world_ros.robot.actions.normalize_joint_velocity`) sets the joint target
``T = q + 0.2 v``, q being the arm's position when the command arrives, and the hybrid
joint/Cartesian impedance controller pulls the arm toward T until the next command.
DROID's recorded targets (``action.joint_position``) show that a command arrives
about 94 % of a step after the observation it answers (``command_phase``): the joint
change up to the next observation is driven mostly by the command before.

The model integrates, per joint-space state (q, w = dq/dt),

- ``M dw/dt = K (T - q) - D w + tau_payload - friction``, ``dq/dt = w``;
- ``K = diag(k_q) + J^T diag(k_x) J`` and ``D = diag(d_q) + J^T diag(d_x) J``: the
  controller's joint and Cartesian stiffness and damping, J the Jacobian of a tool
  point a fitted distance along the flange z axis, at the chunk's first position;
- ``M = diag(m)``: the arm's effective joint inertia;
- Coulomb friction ``f_c`` per joint, time-stepped so that a joint whose drive stays
  below its friction sticks (the dead zone of small commands);
- ``tau_payload = J_p^T (0, 0, -F) + tau_0``: an uncompensated weight F at a point of
  the tool axis (makes lifting slower than lowering) and constant joint torque
  offsets ``tau_0`` (gravity-model and cable errors), optionally affine in the joint
  positions, ``tau_0 + B (q - q_ready)`` (the gravity-model error linearised about
  the Franka ready pose :data:`READY_POSE`, ``pose_bias``);
- optionally a per-joint acceleration limit ``a_max`` (a smooth saturation of the
  velocity change per substep).

J and the payload torque are refreshed at the predicted position every
``frame_refresh`` control steps (the controller recomputes them at 1 kHz).

Each control step is split at the command's arrival into two segments integrated by
semi-implicit Euler with ``substeps`` substeps each. The arm's velocity at a chunk's
start is unknown to an adapter that sees q0 only: the model first runs
``warmup_steps`` steps of the chunk's first command from rest (DROID commands change
slowly, so the arm is usually already moving at about that command's pace). Given
what came before the chunk (an :class:`~ctrl_world_ros.robot.adapters.base.AdapterHistory`)
and a :class:`HistoryConfig` with ``steps`` P > 0, the model instead follows the last
P real commands from the position P steps back (warmed up from rest with the oldest
of them) as a state observer: after each simulated step it moves the position to the
measured one (the target offset kept) and corrects the velocity by ``gain`` times the
position error per control period, and it starts the chunk from q0 with the velocity
and target offset it ends with. With ``disturbance``, it also estimates a constant
external joint torque from how the measured positions of those P steps depart from
an open-loop simulation of them (ridge least squares on the torque's linearised
effect) and applies it through the observer and the chunk (a disturbance observer:
contact forces, a held object's weight). Where the history's positions are the
model's own predictions, the estimate and the observer's corrections are about 0
(exactly 0 when the history simulation reproduces them).

The gripper (:class:`~ctrl_world_ros.robot.adapters.gripper.GripperModel`) follows its
position command after a delay of whole steps, closing a fraction of the remaining gap
per step at most a rate limit.

The parameters (a few per joint, about 50 in all) are fit on DROID episodes by
:mod:`~ctrl_world_ros.robot.adapters.impedance_fit`; the result is readable JSON.
"""

from dataclasses import asdict, dataclass
from functools import partial
import math
from typing import Dict, List, NamedTuple, Optional, Tuple

import numpy as np
import torch

from ctrl_world_ros.robot.actions import (ARM_DOF, CONTROL_HZ, MAX_JOINT_DELTA_RAD,
                                          normalize_joint_velocity)
from ctrl_world_ros.robot.adapters.base import AdapterHistory
from ctrl_world_ros.robot.adapters.gripper import GripperModel
from ctrl_world_ros.robot.adapters.json_file import JsonFileAdapter
from ctrl_world_ros.robot.adapters.tracking import flange_frame, FlangeFrame, simulate_chunks
from ctrl_world_ros.robot.kinematics import ForwardKinematics

FORMAT = 'ctrl_world_ros.impedance_adapter'
"""Value of the ``format`` field of an impedance-adapter JSON file."""

FORMAT_VERSION = 1
"""Version of the impedance-adapter JSON layout."""

CARTESIAN_DOF = 6
"""Cartesian impedance axes (x, y, z, then rotations about x, y, z)."""

PRIOR: Dict[str, Tuple[float, int]] = {
    'log_kq': (math.log(150.0), ARM_DOF),
    'log_dq': (math.log(25.0), ARM_DOF),
    'log_m': (0.0, ARM_DOF),
    'log_fc': (math.log(2.0), ARM_DOF),
    'log_kx': (math.log(100.0), CARTESIAN_DOF),
    'log_dx': (math.log(15.0), CARTESIAN_DOF),
    'tool': (0.1, 1),
    'force': (0.0, 1),
    'payload_offset': (0.1, 1),
    'torque_bias': (0.0, ARM_DOF),
    'log_amax': (math.log(30.0), ARM_DOF),
    'bias_gain': (0.0, ARM_DOF * ARM_DOF),
}
"""Shared prior (initial value, size) of each parameter: stiffness per unit inertia in
1/s^2, damping in 1/s, friction in rad/s^2 per unit inertia, metres, log values."""

SHRUNK = ('log_kq', 'log_dq', 'log_fc', 'log_amax')
"""Per-joint log parameters that ``impedance_fit.ImpedanceFitConfig.shrink_weight`` pulls
toward their mean over the joints (stiffness, damping and friction per unit inertia, the
acceleration limit)."""

_OPTIONAL = {'payload': ('force', 'payload_offset'), 'torque_bias': ('torque_bias',),
             'acceleration_limit': ('log_amax',), 'pose_bias': ('bias_gain',)}
"""Parameters that only a model with the named structure option uses."""

READY_POSE = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
"""The Franka ready pose, rad: the reference of the pose-dependent torque offsets."""

DISTURBANCE_PROBE = 1e-3
"""Torque step of the finite differences of the disturbance estimate (model units)."""


@dataclass(frozen=True)
class ImpedanceConfig:
    """Structure of the impedance model.

    Attributes:
        command_phase: fraction of a control step from an observation to the arrival
            of the command answering it, in (0, 1).
        substeps: integration substeps per segment (two segments per control step).
        warmup_steps: steps of the first command simulated from rest before a chunk.
        hybrid: add the Cartesian impedance (joint coupling through the Jacobian);
            False gives independent joints.
        payload: add an uncompensated weight at a point of the tool axis.
        torque_bias: add constant joint torque offsets.
        acceleration_limit: saturate each joint's acceleration at a fitted limit.
        pose_bias: make the torque offsets affine in the joint positions (a fitted
            7 x 7 gain about :data:`READY_POSE`, ridge-regularised by
            ``impedance_fit.ImpedanceFitConfig.pose_bias_weight``).
        frame_refresh: recompute the Jacobian and payload torque at the predicted
            position every this many control steps (0: only at the chunk start).

    """

    command_phase: float = 0.94  # measure_command_phase on the DROID samples: 0.94
    substeps: int = 2
    warmup_steps: int = 3
    hybrid: bool = True
    payload: bool = True
    torque_bias: bool = True
    acceleration_limit: bool = False
    pose_bias: bool = False
    frame_refresh: int = 5

    def __post_init__(self) -> None:
        """Validate the timing and integration settings."""
        if not 0.0 < self.command_phase < 1.0:
            raise ValueError(f'command_phase must be in (0, 1), got {self.command_phase!r}')
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f'substeps must be an int >= 1, got {self.substeps!r}')
        if not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            raise ValueError(f'warmup_steps must be an int >= 0, got {self.warmup_steps!r}')
        for name in ('hybrid', 'payload', 'torque_bias', 'acceleration_limit', 'pose_bias'):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f'{name} must be a bool, got {getattr(self, name)!r}')
        if not isinstance(self.frame_refresh, int) or self.frame_refresh < 0:
            raise ValueError(f'frame_refresh must be an int >= 0, got {self.frame_refresh!r}')
        if self.payload and not self.hybrid:
            raise ValueError('payload needs hybrid=True (it acts through the Jacobian)')


class Segment(NamedTuple):
    """Update terms of one integration segment at M chunk starts (see ``segments``).

    Attributes:
        velocity: [M, 7, 7] ``(M + h D)^-1 M``.
        drive: [M, 7, 7] ``h (M + h D)^-1 K``.
        bias: [M, 7] ``h (M + h D)^-1 tau_payload``.
        friction: [7] friction velocity loss per substep, rad/s.
        accel: [7] largest velocity change per substep, rad/s, or None.
        step: the substep h, s.

    """

    velocity: torch.Tensor
    drive: torch.Tensor
    bias: torch.Tensor
    friction: torch.Tensor
    accel: Optional[torch.Tensor]
    step: torch.Tensor


class ImpedanceModel(torch.nn.Module):
    """The impedance model's parameters and its differentiable chunk simulation."""

    def __init__(self, config: ImpedanceConfig = ImpedanceConfig(),
                 fk: Optional[ForwardKinematics] = None) -> None:
        """Initialise the parameters of ``config`` at the shared prior."""
        super().__init__()
        self.config = config
        self._fk = fk
        for name, (value, size) in PRIOR.items():
            shape = (size,) if size > 1 else ()
            self.register_parameter(name, torch.nn.Parameter(
                torch.full(shape, value, dtype=torch.float64)))
        frozen = [p for option, names in _OPTIONAL.items() if not getattr(config, option)
                  for p in names]
        if not config.hybrid:  # each joint's inertia only scales its other parameters
            frozen += ['log_kx', 'log_dx', 'tool', 'log_m']
        for name in frozen:
            getattr(self, name).requires_grad_(False)

    def inertia(self) -> torch.Tensor:
        """Return the joint inertias [7], normalised to a geometric mean of 1.

        Scaling inertia, stiffness, damping and friction together changes nothing; the
        normalisation removes that direction from the fit.
        """
        return torch.exp(self.log_m - self.log_m.mean())

    def _controller(self, frame: FlangeFrame, q: torch.Tensor,
                    disturbance: Optional[torch.Tensor] = None
                    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Stiffness K, damping D [M, 7, 7] and payload torque [M, 7] at M frames at q.

        ``disturbance`` [M, 7] (or None) is an external joint torque added to the payload
        torque, in the model's units (stiffness per unit inertia x rad, rad/s^2).
        """
        count = frame.jacobian.shape[0]
        stiffness = torch.diag(self.log_kq.exp()).expand(count, ARM_DOF, ARM_DOF)
        damping = torch.diag(self.log_dq.exp()).expand(count, ARM_DOF, ARM_DOF)
        torque = torch.zeros(count, ARM_DOF, dtype=torch.float64)
        if self.config.hybrid:
            linear, angular = frame.jacobian[:, :3], frame.jacobian[:, 3:]
            lever = torch.cross(angular, frame.z_axis[:, :, None].expand_as(angular), dim=1)
            jacobian = torch.cat([linear + self.tool * lever, angular], dim=1)
            jt = jacobian.transpose(1, 2)
            stiffness = stiffness + jt @ (self.log_kx.exp()[:, None] * jacobian)
            damping = damping + jt @ (self.log_dx.exp()[:, None] * jacobian)
            if self.config.payload:
                torque = -self.force * (linear + self.payload_offset * lever)[:, 2]
        if self.config.torque_bias:
            torque = torque + self.torque_bias
        if self.config.pose_bias:
            offset = q.to(torch.float64) - torch.tensor(READY_POSE, dtype=torch.float64)
            torque = torque + offset @ self.bias_gain.reshape(ARM_DOF, ARM_DOF).T
        if disturbance is not None:
            torque = torque + disturbance
        return stiffness, damping, torque

    def segments(self, frame: FlangeFrame, q: torch.Tensor,
                 disturbance: Optional[torch.Tensor] = None) -> Tuple[Segment, Segment]:
        """Update matrices of the two segments of a control step, at M frames at q [M, 7].

        Semi-implicit Euler with step h: ``w+ = (M + h D)^-1 (M w + h (K e + tau))``,
        then friction and the acceleration limit; ``q+ = q + h w+``. ``disturbance``
        [M, 7] or None: an external torque added to tau (:meth:`_controller`).
        """
        stiffness, damping, torque = self._controller(frame, q, disturbance)
        inertia = self.inertia()
        friction = self.log_fc.exp() / inertia
        accel = self.log_amax.exp() if self.config.acceleration_limit else None
        out = []
        phase = self.config.command_phase
        for fraction in (phase, 1.0 - phase):
            step = torch.tensor(fraction / (CONTROL_HZ * self.config.substeps),
                                dtype=torch.float64)
            inverse = torch.linalg.inv(torch.diag(inertia) + step * damping)
            out.append(Segment(
                velocity=inverse * inertia, drive=step * inverse @ stiffness,
                bias=step * torch.einsum('mij,mj->mi', inverse, torque),
                friction=friction * step, accel=None if accel is None else accel * step,
                step=step))
        return out[0], out[1]

    def _integrate(self, q: torch.Tensor, w: torch.Tensor, target: torch.Tensor,
                   segment: Segment) -> Tuple[torch.Tensor, torch.Tensor]:
        for _ in range(self.config.substeps):
            free = torch.einsum('mij,mj->mi', segment.velocity, w) + \
                torch.einsum('mij,mj->mi', segment.drive, target - q) + segment.bias
            if segment.accel is not None:
                free = w + segment.accel * torch.tanh((free - w) / segment.accel)
            w = torch.sign(free) * torch.relu(free.abs() - segment.friction)
            q = q + segment.step * w
        return q, w

    def control_step(self, state: Tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                     command: torch.Tensor, segments: Tuple[Segment, Segment]
                     ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Advance (q, w, target) by one control step whose command [M, 7] is given."""
        q, w, target = state
        q, w = self._integrate(q, w, target, segments[0])
        target = q + MAX_JOINT_DELTA_RAD * command
        q, w = self._integrate(q, w, target, segments[1])
        return q, w, target

    def initial_state(self, q0: torch.Tensor, first: torch.Tensor,
                      segments: Tuple[Segment, Segment]
                      ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """State at q0 after ``warmup_steps`` steps of the command ``first`` from rest."""
        zero = torch.zeros_like(q0)
        state = (zero, zero, zero)
        for _ in range(self.config.warmup_steps):
            state = self.control_step(state, first, segments)
        q, w, target = state
        return q0, w, q0 + (target - q)

    def forward(self, q0: torch.Tensor, commands: torch.Tensor, frame: FlangeFrame,
                state: Optional[Tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = None,
                disturbance: Optional[torch.Tensor] = None
                ) -> Tuple[torch.Tensor, Tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Simulate normalised commands [M, N, 7] from q0 [M, 7] with frames at q0.

        Returns positions [M, N, 7] after each command and the state (q, w, target)
        to continue from; ``state`` None starts with the warm-up (module doc);
        ``disturbance`` [M, 7] or None: a constant external joint torque.
        """
        segments = self.segments(frame, q0, disturbance)
        if state is None:
            state = self.initial_state(q0, commands[:, 0], segments)
        refresh = self.config.frame_refresh if self.config.hybrid else 0
        out = []
        for t in range(commands.shape[1]):
            if refresh and t and t % refresh == 0:
                if self._fk is None:
                    self._fk = ForwardKinematics()
                with torch.no_grad():  # the frame follows the prediction, not the gradient
                    moved = flange_frame(self._fk, state[0].detach())
                segments = self.segments(moved, state[0].detach(), disturbance)
            state = self.control_step(state, commands[:, t], segments)
            out.append(state[0])
        return torch.stack(out, dim=1), state

    def parameters_dict(self) -> Dict[str, object]:
        """Return the parameters as floats or lists (for JSON)."""
        return {name: p.detach().cpu().numpy().tolist() for name, p in self.named_parameters()}

    def load_parameters_dict(self, params: Dict[str, object]) -> None:
        """Set the parameters from :meth:`parameters_dict` output (shapes checked).

        A parameter the structure does not use may be absent (files written before it
        existed); it keeps its prior value.
        """
        expected = dict(self.named_parameters())
        unused = {name for name, p in expected.items() if not p.requires_grad}
        if not set(expected) - unused <= set(params) <= set(expected):
            raise ValueError(f'impedance parameters {sorted(params)} differ from the '
                             f'expected {sorted(expected)}')
        with torch.no_grad():
            for name, param in expected.items():
                if name not in params:
                    continue
                value = torch.as_tensor(np.asarray(params[name], dtype=np.float64))
                if value.shape != param.shape or not torch.all(torch.isfinite(value)):
                    raise ValueError(f'impedance parameter {name!r} has shape '
                                     f'{list(value.shape)} (expected {list(param.shape)}) '
                                     'or is not finite')
                param.copy_(value)

    def physical(self) -> Dict[str, List[float]]:
        """Return the fitted values in physical units (stiffness 1/s^2, ...), rounded."""
        def values(name: str) -> List[float]:
            return [round(float(x), 4) for x in np.atleast_1d(
                getattr(self, name).detach().exp().numpy())]
        out = {'joint_stiffness': values('log_kq'), 'joint_damping': values('log_dq'),
               'inertia': [round(float(x), 4) for x in self.inertia().detach().numpy()],
               'friction': values('log_fc')}
        if self.config.hybrid:
            out.update(cartesian_stiffness=values('log_kx'),
                       cartesian_damping=values('log_dx'), tool_offset_m=[
                           round(float(self.tool.detach()), 4)])
        return out


@dataclass(frozen=True)
class HistoryConfig:
    """How :class:`ImpedanceAdapter` uses what came before a chunk (module doc).

    These settings act at prediction only (the fit does not see them).

    Attributes:
        steps: previous control steps P used (the last P of the history; fewer when
            the history is shorter); 0 ignores the history (the warm-up from rest).
        gain: the observer's velocity correction, per rad of one-step position error
            and control period (0: positions reset to the measured ones only), >= 0.
        disturbance: also estimate a constant external joint torque from those steps
            and apply it through the chunk.
        ridge: ridge weight of the disturbance estimate: it minimises the mean over
            the P steps of the squared joint-position residual norm (rad^2) plus
            ``ridge`` times the squared torque norm (model units, rad/s^2), > 0.

    """

    steps: int = 0
    gain: float = 0.0
    disturbance: bool = False
    ridge: float = 1e-4

    def __post_init__(self) -> None:
        """Validate the step count, the gain and the ridge weight."""
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 0:
            raise ValueError(f'history steps must be an int >= 0, got {self.steps!r}')
        if not (isinstance(self.gain, (int, float)) and not isinstance(self.gain, bool)
                and math.isfinite(self.gain) and self.gain >= 0):
            raise ValueError(f'gain must be a finite number >= 0, got {self.gain!r}')
        if not isinstance(self.disturbance, bool):
            raise ValueError(f'disturbance must be a bool, got {self.disturbance!r}')
        if not (isinstance(self.ridge, (int, float)) and math.isfinite(self.ridge)
                and self.ridge > 0):
            raise ValueError(f'ridge must be a finite number > 0, got {self.ridge!r}')
        if self.disturbance and self.steps == 0:
            raise ValueError('disturbance needs history steps > 0')


HISTORY_CANDIDATES: Tuple[HistoryConfig, ...] = (
    HistoryConfig(),
    HistoryConfig(steps=10, gain=1.0),
    HistoryConfig(steps=10, gain=1.0, disturbance=True, ridge=1e-4),
    HistoryConfig(steps=10, gain=1.0, disturbance=True, ridge=1e-3),
    HistoryConfig(steps=10, gain=1.0, disturbance=True, ridge=1e-2),
)
"""History settings :func:`~ctrl_world_ros.robot.adapters.impedance_fit.select_history`
chooses among: no history, the observer over the last 10 steps, and that with a
disturbance estimate at three ridge weights a decade apart (the gain, step count and
ridge range from a check of the shipped file on its own fit episodes)."""

OBSERVER_HISTORY = HistoryConfig(steps=10, gain=1.0, disturbance=True, ridge=1e-3)
"""The history settings of the ``impedance_history`` adapter spec: the observer over the
last 10 steps with the disturbance torque at ridge 1e-3 (the candidate every fold of the
leave-one-episode-out check chose on its training episodes, ``docs/results.md``)."""

HISTORY_STEPS = max(c.steps for c in HISTORY_CANDIDATES)
"""Steps of history the candidates use at most."""


class ImpedanceAdapter(JsonFileAdapter):
    """The fitted impedance model (module doc) as an adapter.

    Any N: the arm state carries over from step to step; the Jacobian is refreshed at
    the predicted position every 15 steps (the chunk length it was fit on). A history
    passed to :meth:`predict` is used as ``history_config`` says (module doc).
    """

    name = 'impedance'
    file_format = FORMAT
    file_version = FORMAT_VERSION
    file_kind = 'impedance adapter'

    def __init__(self, model: ImpedanceModel, metadata: Optional[dict] = None,
                 fk: Optional[ForwardKinematics] = None,
                 gripper: GripperModel = GripperModel(),
                 history: HistoryConfig = HistoryConfig()) -> None:
        """Wrap a fitted :class:`ImpedanceModel` (``metadata``: fit summary, free form)."""
        if not isinstance(history, HistoryConfig):
            raise ValueError(f'history must be a HistoryConfig, got {type(history).__name__}')
        self.model = model.eval()
        self.metadata = dict(metadata or {})
        self.gripper = gripper
        self.history_config = history
        self._fk = fk or model._fk or ForwardKinematics()
        model._fk = self._fk

    @property
    def history_steps(self) -> int:
        """Return the previous steps P the history settings use (0: none)."""
        return self.history_config.steps

    def with_history(self, history: HistoryConfig) -> 'ImpedanceAdapter':
        """Return the same fitted model (shared, not copied) with other history settings."""
        return ImpedanceAdapter(self.model, self.metadata, self._fk, self.gripper, history)

    def predict_gripper(self, g0: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """Gripper positions [..., N] after commands [..., N] from g0 [...] (0 open .. 1)."""
        return self.gripper.predict(g0, commands)

    @property
    def config(self) -> ImpedanceConfig:
        """Return the model structure."""
        return self.model.config

    def simulate(self, q0: torch.Tensor, commands: torch.Tensor,
                 state: Optional[Tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = None,
                 disturbance: Optional[torch.Tensor] = None
                 ) -> Tuple[torch.Tensor, Tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Simulate normalised commands [M, N, 7] from q0 [M, 7] (torch).

        Returns positions [M, N, 7] and the final state (q, w, target); ``state`` None
        starts with the warm-up from rest; ``disturbance`` [M, 7] or None: a constant
        external joint torque.
        """
        return simulate_chunks(self._fk, q0, commands,
                               partial(self.model, disturbance=disturbance), state)

    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, N, 7] from validated q0 [B, 7] and velocities [B, N, 7]."""
        commands = normalize_joint_velocity(velocities)
        with torch.no_grad():
            # copies: q0 may be a read-only view of the adapter's history
            positions, _ = self.simulate(torch.tensor(q0), torch.tensor(commands))
        return positions.numpy()

    def _history_inputs(self, history: AdapterHistory) -> Tuple[torch.Tensor, torch.Tensor]:
        """Return the last ``steps`` positions [B, P + 1, 7] and normalised commands."""
        history = history.last(self.history_config.steps)
        return (torch.from_numpy(history.positions),
                torch.from_numpy(normalize_joint_velocity(history.velocities)))

    def _estimate(self, positions: torch.Tensor, commands: torch.Tensor) -> torch.Tensor:
        """Disturbance torque [B, 7] from history positions [B, P + 1, 7] and commands."""
        batch, steps = commands.shape[:2]
        start = positions[:, 0]
        predicted, _ = self.simulate(start, commands)
        probe = DISTURBANCE_PROBE * torch.eye(ARM_DOF, dtype=torch.float64)
        probed, _ = self.simulate(start.repeat(ARM_DOF, 1), commands.repeat(ARM_DOF, 1, 1),
                                  disturbance=probe.repeat_interleave(batch, dim=0))
        # sensitivity [7 torques, B, P, 7 joints] of the positions to each torque
        sensitivity = (probed.reshape(ARM_DOF, batch, steps, ARM_DOF) - predicted) / \
            DISTURBANCE_PROBE
        residual = positions[:, 1:] - predicted
        normal = torch.einsum('jbti,kbti->bjk', sensitivity, sensitivity) / steps + \
            self.history_config.ridge * torch.eye(ARM_DOF, dtype=torch.float64)
        rhs = torch.einsum('jbti,bti->bj', sensitivity, residual) / steps
        return torch.linalg.solve(normal, rhs)

    def estimate_disturbance(self, history: AdapterHistory) -> np.ndarray:
        """Return the external joint torque [7] or [B, 7] (model units) a history implies.

        Estimated from the last ``history_config.steps`` steps (all of them when that
        is 0) as the module doc says, whether or not ``history_config.disturbance``.
        """
        if not isinstance(history, AdapterHistory):
            raise ValueError(f'history must be an AdapterHistory, got '
                             f'{type(history).__name__}')
        batched = history.velocities.ndim == 3
        if not batched:
            history = AdapterHistory(history.velocities[None], history.positions[None])
        steps = self.history_config.steps or history.steps
        with torch.no_grad():
            torque = self._estimate(torch.from_numpy(history.last(steps).positions),
                                    torch.from_numpy(normalize_joint_velocity(
                                        history.last(steps).velocities)))
        torque = torque.numpy()
        return torque if batched else torque[0]

    def _predict_with_history(self, q0: np.ndarray, velocities: np.ndarray,
                              history: AdapterHistory) -> np.ndarray:
        """Positions [B, N, 7] with the arm state (and torque) from the history."""
        if self.history_config.steps == 0:
            return self._predict(q0, velocities)
        commands = torch.from_numpy(normalize_joint_velocity(velocities))
        start = torch.from_numpy(q0)
        with torch.no_grad():
            positions, previous = self._history_inputs(history)
            torque = (self._estimate(positions, previous)
                      if self.history_config.disturbance else None)
            q, w, target = self._observe(positions, previous, torque)
            state = (start, w, start + (target - q))
            predicted, _ = self.simulate(start, commands, state, torque)
        return predicted.numpy()

    def _observe(self, positions: torch.Tensor, commands: torch.Tensor,
                 torque: Optional[torch.Tensor]
                 ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """State (q, w, target) at ``positions[:, -1]`` after the observer (module doc).

        ``positions`` [B, P + 1, 7], normalised ``commands`` [B, P, 7], ``torque``
        [B, 7] or None; the Jacobian and payload torque are taken at the measured
        position every ``frame_refresh`` steps (hybrid) or once at the first.
        """
        model = self.model
        refresh = model.config.frame_refresh if model.config.hybrid else 0
        gain = float(self.history_config.gain) * CONTROL_HZ
        state = None
        for k in range(commands.shape[1]):
            if state is None or (refresh and k % refresh == 0):
                frame = flange_frame(self._fk, positions[:, k])
                segments = model.segments(frame, positions[:, k], torque)
            if state is None:
                state = model.initial_state(positions[:, 0], commands[:, 0], segments)
            q, w, target = model.control_step(state, commands[:, k], segments)
            error = positions[:, k + 1] - q
            state = (positions[:, k + 1], w + gain * error, target + error)
        return state

    def _json_fields(self) -> dict:
        """Return the JSON-ready config, parameters, physical values, gripper and history."""
        return {
            'config': asdict(self.config),
            'parameters': self.model.parameters_dict(),
            'physical': self.model.physical(),
            'gripper': asdict(self.gripper),
            'history': asdict(self.history_config),
        }

    @classmethod
    def _from_json_fields(cls, data: dict, source: str) -> 'ImpedanceAdapter':
        """Build from the config, parameters, gripper and history (absent: none) fields."""
        try:
            model = ImpedanceModel(ImpedanceConfig(**data['config']))
            model.load_parameters_dict(data['parameters'])
            gripper = GripperModel(**data['gripper'])
            history = HistoryConfig(**data.get('history', {}))  # absent: no history
        except ValueError as error:
            raise ValueError(f'{source}: {error}') from error
        return cls(model, data.get('metadata'), gripper=gripper, history=history)
