"""The ``reference`` adapter: the calibrated reference model of the arm's joint tracking.

The simulator's arm follows this model exactly in free space
(:mod:`ctrl_world_ros.robot.arm_tracking`, fitted to DROID recordings;
:class:`ctrl_world_ros.sim.controller.ArmController` tracks it with computed torque), so
imagining a simulator scene with this adapter predicts the joints the simulator would
report for the same commands.

A prediction from joints this adapter predicted itself (the next chunk of an imagined
episode starts where the last one, or part of it, ended) continues that motion: the arm's
velocity and the target in force then carry over, as in the simulator. From any other
joints it starts at rest with the target at ``q0`` (all an adapter knows is the joints).
"""

from collections import deque
from pathlib import Path
from typing import Optional, Tuple, Union

import numpy as np

from ctrl_world_ros.robot.adapters.base import JointVelocityAdapter
from ctrl_world_ros.robot.arm_tracking import load_tracking_calibration, simulate_reference
from ctrl_world_ros.robot.description import DROID_CONTROL_HZ, RobotDescription
from ctrl_world_ros.robot.validation import check_int

SUBSTEPS = 32
"""Integration steps per 15 Hz control step (the simulator's default physics substeps)."""

REMEMBERED = 4
"""Predictions whose every step a later prediction may continue from."""


class ReferenceAdapter(JointVelocityAdapter):
    """Predicts joints with the reference tracking model (numpy, batched).

    Args:
        path: a tracking calibration JSON (None: the shipped one, the simulator's).
        substeps: integration steps per control step.
        description: the arm (joint limits clip the targets).

    """

    name = 'reference'

    def __init__(self, path: Optional[Union[str, Path]] = None, substeps: int = SUBSTEPS,
                 description: RobotDescription = RobotDescription()) -> None:
        """Load the calibration (raises FileNotFoundError / ValueError as its loader)."""
        self._params = load_tracking_calibration(path)
        check_int('substeps', substeps, 1)
        self._params.check_timestep(1.0 / (DROID_CONTROL_HZ * substeps))
        self._substeps = int(substeps)
        self._lower = np.asarray(description.position_lower, np.float64)
        self._upper = np.asarray(description.position_upper, np.float64)
        self._recent: deque = deque(maxlen=REMEMBERED)  # (q, qd, target) [M, 7] each

    def _start(self, q0: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return the velocity and target [B, 7] each row of q0 [B, 7] continues from."""
        qd0, target0 = np.zeros_like(q0), q0.copy()
        for row, joints in enumerate(q0):
            for q, qd, target in self._recent:
                same = np.flatnonzero(np.all(q == joints, axis=1))
                if len(same):
                    qd0[row], target0[row] = qd[same[-1]], target[same[-1]]
                    break
        return qd0, target0

    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Roll the model out from q0 [B, 7] over velocities [B, N, 7] (see the module)."""
        qd0, target0 = self._start(q0)
        q, qd, target = simulate_reference(q0, qd0, target0, velocities, self._params,
                                           self._substeps, self._lower, self._upper,
                                           return_state=True)
        self._recent.appendleft(tuple(a.reshape(-1, a.shape[-1]) for a in (q, qd, target)))
        return q
