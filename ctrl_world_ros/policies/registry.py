"""Policies by name: one spec string picks a policy for the CLI, the runner and the node.

Specs:

- ``hold``: keeps the arm still and the gripper where it is (the do-nothing baseline);
- ``joints:Q1,...,Q7[@STEPS]``: moves the arm linearly in joint space to the given joint
  positions (rad) over STEPS control steps (default 45 = 3 s), then holds;
- ``scripted:NAME``: a scripted image-based policy (``policies/scripted.py``);
- ``bc:FOLDER``: a behaviour-cloning policy saved by ``policies/bc/`` (``save_bc``);
- ``openpi:HOST:PORT``: an openpi policy server over its websocket protocol
  (``policies/openpi_client.py``), e.g. ``openpi:127.0.0.1:8000``.
"""

from types import MappingProxyType
from typing import Callable, Mapping

import numpy as np

from ctrl_world_ros.policies.base import ACTION_DIM, Policy, PolicyObservation
from ctrl_world_ros.robot.actions import ARM_DOF

JOINT_RESPONSE_SLOPE = np.array([0.082, 0.064, 0.101, 0.055, 0.104, 0.100, 0.087])
"""Steady joint change per 15 Hz step per unit of DROID velocity above the dead band, rad."""

JOINT_RESPONSE_DEADBAND = np.array([0.038, 0.036, 0.043, 0.109, 0.090, 0.074, 0.102])
"""DROID velocity below which each joint does not move (static friction), normalised units.

Both describe the reference arm (the simulator and its fitted ``tracking`` adapter) with
every joint moving; ``test/policies/test_registry.py`` checks them against both.
"""


CORRECTION_GAIN = 0.8
"""Fraction of the remaining error corrected per chunk once the reference has arrived."""

SETTLED_RAD = 0.004
"""Joint error below which a joint is left alone at the target, rad."""

MIN_STEP_RAD = 0.010
"""Smallest commanded change per step, rad: small errors are corrected in a few steps at
this rate rather than by a crawl inside the arm's friction dead band."""


def joint_step(velocity: np.ndarray) -> np.ndarray:
    """Return the expected joint change per step, rad, of DROID velocities [..., 7]."""
    magnitude = np.maximum(np.abs(velocity) - JOINT_RESPONSE_DEADBAND, 0.0)
    return np.sign(velocity) * JOINT_RESPONSE_SLOPE * magnitude


def velocity_for_step(change: np.ndarray) -> np.ndarray:
    """Return the DROID velocities [..., 7] expected to move the joints by ``change`` rad."""
    change = np.asarray(change, dtype=np.float64)
    moving = np.abs(change) > 1e-6
    needed = np.abs(change) / JOINT_RESPONSE_SLOPE + JOINT_RESPONSE_DEADBAND
    return np.where(moving, np.sign(change) * needed, 0.0)


class HoldPolicy(Policy):
    """Keep the arm still and the gripper at its measured position (the do-nothing baseline).

    Args:
        chunk: actions per :meth:`infer` call (15 = 1 s at 15 Hz).

    """

    name = 'hold'

    def __init__(self, chunk: int = 15) -> None:
        """Validate ``chunk``."""
        if int(chunk) < 1:
            raise ValueError(f'chunk must be >= 1, got {chunk!r}')
        self._chunk = int(chunk)

    def infer(self, observation: PolicyObservation) -> np.ndarray:
        """Return [chunk, 8] zero velocities with the measured gripper position."""
        actions = np.zeros((self._chunk, ACTION_DIM))
        actions[:, 7] = np.clip(observation.gripper_position, 0.0, 1.0)
        return actions


class JointInterpolationPolicy(Policy):
    """Move the arm linearly in joint space to ``target`` over ``steps`` steps, then hold.

    The reference trajectory starts at the joints measured on the first :meth:`infer` of
    an episode; each action asks for the next reference point from the measured (first
    step of a chunk) or expected joints, through the arm's response model
    (:func:`velocity_for_step`). The gripper holds the position measured at the start.

    Args:
        target: [7] joint positions, rad.
        steps: control steps of the motion (>= 1).
        chunk: actions per :meth:`infer` call.

    """

    name = 'joints'

    def __init__(self, target, steps: int = 45, chunk: int = 15) -> None:
        """Validate the target, the motion length and the chunk length."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (ARM_DOF,) or not np.all(np.isfinite(target)):
            raise ValueError(f'target must be {ARM_DOF} finite joint positions, got {target!r}')
        if int(steps) < 1 or int(chunk) < 1:
            raise ValueError(f'steps and chunk must be >= 1, got {steps!r}, {chunk!r}')
        self._target = target
        self._steps = int(steps)
        self._chunk = int(chunk)
        self._start = None
        self._gripper = 0.0

    def reset(self, instruction: str) -> None:
        """Forget the start of the previous episode."""
        self._start = None

    def infer(self, observation: PolicyObservation) -> np.ndarray:
        """Return [chunk, 8] actions following the joint-space line to the target.

        One constant velocity per chunk, aimed at the reference point at the chunk's end
        from the measured joints (a step-free command suits an arm that lags), with
        ``CORRECTION_GAIN`` of the error so a mis-modelled response cannot overshoot.
        """
        if self._start is None:
            self._start = (observation.joint_position.copy(), observation.step)
            self._gripper = float(np.clip(observation.gripper_position, 0.0, 1.0))
        start, first_step = self._start
        progress = min(1.0, (observation.step + self._chunk - first_step) / self._steps)
        reference = start + progress * (self._target - start)
        error = reference - observation.joint_position
        if progress >= 1.0:
            error = np.where(np.abs(error) > SETTLED_RAD, CORRECTION_GAIN * error, 0.0)
        per_step = np.sign(error) * np.maximum(np.abs(error) / self._chunk, MIN_STEP_RAD)
        moving_steps = np.round(np.abs(error) / np.maximum(np.abs(per_step), 1e-12)).astype(int)
        velocity = velocity_for_step(per_step)
        largest = float(np.max(np.abs(velocity)))
        if largest > 1.0:
            velocity = velocity / largest
        actions = np.zeros((self._chunk, ACTION_DIM))
        rows = np.arange(self._chunk)[:, None]
        actions[:, :ARM_DOF] = np.where(rows < moving_steps[None], velocity[None], 0.0)
        actions[:, ARM_DOF] = self._gripper
        return actions


def _joints(argument: str, seed: int) -> Policy:
    values, _, steps = argument.partition('@')
    try:
        target = [float(value) for value in values.split(',')]
        length = int(steps) if steps else 45
    except ValueError as error:
        raise ValueError(f'joints policy spec must be joints:Q1,...,Q7[@STEPS], got '
                         f'joints:{argument}') from error
    return JointInterpolationPolicy(target, length)


def _openpi(argument: str, seed: int) -> Policy:
    from ctrl_world_ros.policies.openpi_client import OpenPIClientConfig, OpenPIClientPolicy
    host, separator, port = argument.rpartition(':')
    if not separator or not host or not port.isdigit():
        raise ValueError(f'openpi policy spec must be openpi:HOST:PORT, got openpi:{argument}')
    return OpenPIClientPolicy(OpenPIClientConfig(host=host, port=int(port)))


def _scripted(argument: str, seed: int) -> Policy:
    from ctrl_world_ros.policies.scripted import make_scripted_policy
    return make_scripted_policy(argument, seed)


def _bc(argument: str, seed: int) -> Policy:
    from ctrl_world_ros.policies.bc import load_bc
    if not argument:
        raise ValueError('the bc policy spec is bc:FOLDER (a folder written by save_bc)')
    return load_bc(argument)


def _hold(argument: str, seed: int) -> Policy:
    if argument:
        raise ValueError(f'the hold policy takes no argument, got hold:{argument}')
    return HoldPolicy()


_FACTORIES: Mapping[str, Callable[[str, int], Policy]] = MappingProxyType({
    'bc': _bc, 'hold': _hold, 'joints': _joints, 'scripted': _scripted, 'openpi': _openpi})


def make_policy(spec: str, seed: int = 0) -> Policy:
    """Return the policy of ``spec`` (see the module docstring); ``seed`` fixes its randomness.

    Raises:
        ValueError: unknown kind or malformed spec.

    """
    kind, _, argument = str(spec).partition(':')
    if kind not in _FACTORIES:
        raise ValueError(f'unknown policy {spec!r}: use one of hold, joints:Q1,...,Q7[@STEPS], '
                         f'scripted:NAME, bc:FOLDER, openpi:HOST:PORT')
    return _FACTORIES[kind](argument, int(seed))
