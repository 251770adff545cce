"""DROID joint-velocity command semantics and the reference model of the real arm's tracking.

DROID (``action_space='joint_velocity'``): the 7 commanded velocities are normalised
(rescaled when max|v| > 1, then clipped to [-1, 1]) and turned into a joint position
target ``q_measured + 0.2 * v`` (clipped to the joint limits), held until the next
15 Hz command. The real arm tracks that target with a lag: it moves about
``0.05 * v`` per step, not ``0.2 * v``.

The lag is reproduced by a per-joint reference model of the real arm's joint response,
fitted to DROID recordings (:mod:`ctrl_world_ros.sim.calibration`)::

    qdd = stiffness * (target - q) - damping * qd      (then Coulomb friction with
    qd <- sign(qd) * max(|qd| - dt * friction, 0)       stiction, per physics step)

stepped with semi-implicit Euler at the physics rate. Pure numpy (no MuJoCo), so the
policies can plan with the calibrated model; :class:`ctrl_world_ros.sim.controller.ArmController`
makes the simulated arm follow it.
"""

from dataclasses import asdict, dataclass
from importlib import resources
import json
from pathlib import Path
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from ctrl_world_ros.robot.actions import MAX_JOINT_DELTA_RAD, normalize_joint_velocity
from ctrl_world_ros.robot.description import ARM_DOF, DROID_CONTROL_HZ

CALIBRATION_FORMAT = 'ctrl_world_ros.sim.tracking_calibration/1'
"""Format tag of the tracking calibration JSON files."""

_ASSET_PACKAGE = 'ctrl_world_ros.robot'
_ASSET_PATH = ('assets', 'tracking_calibration.json')


def droid_joint_target(q_measured: np.ndarray, velocity: np.ndarray, lower: np.ndarray,
                       upper: np.ndarray) -> np.ndarray:
    """DROID joint position target [..., 7], rad: clip(q + 0.2 * normalise(v), lower, upper)."""
    target = np.asarray(q_measured, dtype=np.float64) + MAX_JOINT_DELTA_RAD * (
        normalize_joint_velocity(velocity))
    return np.clip(target, lower, upper)


def _tuple7(name: str, values: Sequence[float], positive: bool) -> Tuple[float, ...]:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f'{name} must be {ARM_DOF} numbers, got {values!r}') from error
    if array.shape != (ARM_DOF,) or not np.all(np.isfinite(array)):
        raise ValueError(f'{name} must be {ARM_DOF} finite numbers, got {values!r}')
    if np.any(array < 0) or (positive and np.any(array <= 0)):
        raise ValueError(f'{name} must be {"> 0" if positive else ">= 0"}, got {values!r}')
    return tuple(float(v) for v in array)


@dataclass(frozen=True)
class TrackingParams:
    """Parameters of the per-joint reference model of the real arm's response.

    Attributes:
        stiffness: [7] position gain, 1/s^2 (acceleration per rad of target error).
        damping: [7] velocity gain, 1/s.
        friction: [7] Coulomb friction with stiction, rad/s^2.
        command_delay: when a new command takes effect, as a fraction of the control
            step in [0, 1) (the target uses the joints measured at that moment).
        gripper_speed: gripper position speed limit, DROID units (0 open .. 1 closed)
            per second.

    """

    stiffness: Tuple[float, ...]
    damping: Tuple[float, ...]
    friction: Tuple[float, ...]
    command_delay: float = 0.0
    gripper_speed: float = 1.1

    def __post_init__(self) -> None:
        """Validate and normalise the fields to float tuples."""
        object.__setattr__(self, 'stiffness', _tuple7('stiffness', self.stiffness, True))
        object.__setattr__(self, 'damping', _tuple7('damping', self.damping, True))
        object.__setattr__(self, 'friction', _tuple7('friction', self.friction, False))
        if not isinstance(self.command_delay, (int, float)) or not (
                0.0 <= self.command_delay < 1.0):
            raise ValueError(f'command_delay must be in [0, 1), got {self.command_delay!r}')
        if not isinstance(self.gripper_speed, (int, float)) or not (
                0.05 <= self.gripper_speed <= 100.0):
            raise ValueError(
                f'gripper_speed must be in [0.05, 100] per s, got {self.gripper_speed!r}')

    def check_timestep(self, timestep: float) -> None:
        """Raise ValueError when the semi-implicit Euler model is unstable at ``timestep`` s."""
        kp = np.asarray(self.stiffness)
        kd = np.asarray(self.damping)
        # Semi-implicit Euler of qdd = -kp q - kd qd is stable for
        # kd h < 2 and kp h^2 < 4 - 2 kd h (with margin).
        if np.any(kd * timestep >= 1.0) or np.any(kp * timestep ** 2 >= 2.0 - kd * timestep):
            raise ValueError(f'tracking gains stiffness={self.stiffness}, damping='
                             f'{self.damping} are unstable at a {timestep!r} s physics step')

    def delay_substep(self, substeps: int) -> int:
        """Index of the physics substep at which a new command takes effect."""
        return min(int(round(self.command_delay * substeps)), substeps - 1)

    def _effective_damping(self) -> np.ndarray:
        # The target is re-anchored to the measured joints at every command, so over a
        # step the mean target error is 0.2 v - qd / (2 * 15): the position gain acts
        # as extra damping of kp / (2 * 15).
        return np.asarray(self.damping) + np.asarray(self.stiffness) / (2 * DROID_CONTROL_HZ)

    def steady_state_velocity(self, velocity: np.ndarray) -> np.ndarray:
        """Joint speed [..., 7], rad/s, reached under a constant normalised command [..., 7].

        An approximation (the mean speed of the periodic steady state, to a few %).
        """
        velocity = np.asarray(velocity, dtype=np.float64)
        kp, fc = np.asarray(self.stiffness), np.asarray(self.friction)
        drive = np.maximum(np.abs(kp * MAX_JOINT_DELTA_RAD * velocity) - fc, 0.0)
        return np.sign(velocity) * drive / self._effective_damping()

    def command_for_velocity(self, joint_speed: np.ndarray) -> np.ndarray:
        """Normalised command [..., 7] whose steady-state speed is ``joint_speed`` rad/s.

        The inverse of :meth:`steady_state_velocity` (friction compensated; not clipped).
        """
        joint_speed = np.asarray(joint_speed, dtype=np.float64)
        kp, fc = np.asarray(self.stiffness), np.asarray(self.friction)
        moving = np.abs(joint_speed) > 1e-9
        drive = self._effective_damping() * np.abs(joint_speed) + np.where(moving, fc, 0.0)
        return np.sign(joint_speed) * drive / (kp * MAX_JOINT_DELTA_RAD)

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields."""
        return {key: list(value) if isinstance(value, tuple) else value
                for key, value in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> 'TrackingParams':
        """Build from :meth:`to_dict` output (unknown keys are an error)."""
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(f'unknown tracking parameter(s) {sorted(unknown)}; known: '
                             f'{sorted(known)}')
        return cls(**data)


def tracking_velocity_update(q: np.ndarray, qd: np.ndarray, target: np.ndarray,
                             stiffness: np.ndarray, damping: np.ndarray,
                             friction: np.ndarray, timestep: float) -> np.ndarray:
    """One physics step of the reference model: the new joint velocity [..., 7], rad/s.

    ``q`` (rad), ``qd`` (rad/s) and ``target`` (rad) broadcast with the per-joint
    parameters. The position update (not done here) is ``q + timestep * new_qd``.
    """
    free = qd + timestep * (stiffness * (target - q) - damping * qd)
    return np.sign(free) * np.maximum(np.abs(free) - timestep * friction, 0.0)


def rollout_reference(q0: np.ndarray, qd0: np.ndarray, target0: np.ndarray,
                      velocities: np.ndarray, stiffness: np.ndarray, damping: np.ndarray,
                      friction: np.ndarray, substeps: int, delay_substep: int,
                      lower: np.ndarray, upper: np.ndarray, return_state: bool = False):
    """Roll the reference model out over already-normalised commands (the core loop).

    Shapes broadcast per joint: ``q0``, ``qd0``, ``target0`` [B, J] (rad, rad/s, rad),
    ``velocities`` [B, N, J] (normalised, not normalised again), gains and limits [J]
    (or scalars for J = 1). Returns [B, N, J] joints after each control step, rad; with
    ``return_state`` also the joint velocities (rad/s) and the targets in force (rad)
    then, each [B, N, J]: what a rollout continuing from that step starts from.
    """
    dt = 1.0 / (DROID_CONTROL_HZ * substeps)
    q = np.array(q0, dtype=np.float64)
    qd = np.array(qd0, dtype=np.float64)
    target = np.array(target0, dtype=np.float64)
    out = np.empty(np.shape(velocities), dtype=np.float64)
    speeds = np.empty_like(out) if return_state else None
    targets = np.empty_like(out) if return_state else None
    for step in range(out.shape[1]):
        command = MAX_JOINT_DELTA_RAD * velocities[:, step]
        for sub in range(substeps):
            if sub == delay_substep:
                target = np.clip(q + command, lower, upper)
            qd = tracking_velocity_update(q, qd, target, stiffness, damping, friction, dt)
            q = q + dt * qd
        out[:, step] = q
        if return_state:
            speeds[:, step] = qd
            targets[:, step] = target
    return (out, speeds, targets) if return_state else out


def simulate_reference(q0: np.ndarray, qd0: np.ndarray, target0: np.ndarray,
                       velocities: np.ndarray, params: TrackingParams, substeps: int,
                       lower: np.ndarray, upper: np.ndarray, return_state: bool = False):
    """Roll the reference model out over a sequence of DROID commands, batched.

    Args:
        q0: [B, 7] joints at the first command, rad.
        qd0: [B, 7] joint velocities, rad/s.
        target0: [B, 7] target in force before the first command takes effect, rad.
        velocities: [B, N, 7] DROID-normalised commands (normalised again here).
        params: the reference model.
        substeps: physics steps per control step.
        lower: [7] lower joint limits, rad.
        upper: [7] upper joint limits, rad.

    Returns:
        [B, N, 7] joints after each control step, rad (with ``return_state`` also the
        velocities and targets then, as :func:`rollout_reference`).

    """
    params.check_timestep(1.0 / (DROID_CONTROL_HZ * substeps))
    return rollout_reference(
        q0, qd0, target0, normalize_joint_velocity(velocities), np.asarray(params.stiffness),
        np.asarray(params.damping), np.asarray(params.friction), substeps,
        params.delay_substep(substeps), lower, upper, return_state)


def load_tracking_calibration(path: Optional[Union[str, Path]] = None) -> TrackingParams:
    """Read tracking parameters from a calibration JSON (None: the shipped file).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not a tracking calibration.

    """
    if path is None:
        resource = resources.files(_ASSET_PACKAGE)
        for part in _ASSET_PATH:
            resource = resource / part
        text = resource.read_text(encoding='utf-8')
        source = 'the shipped tracking calibration'
    else:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f'no tracking calibration file at {path}')
        text = path.read_text(encoding='utf-8')
        source = str(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f'{source}: not valid JSON ({error})') from error
    if not isinstance(data, dict) or data.get('format') != CALIBRATION_FORMAT:
        raise ValueError(f'{source}: not a tracking calibration (format '
                         f'{data.get("format") if isinstance(data, dict) else None!r}, '
                         f'expected {CALIBRATION_FORMAT!r})')
    return TrackingParams.from_dict(data['params'])
