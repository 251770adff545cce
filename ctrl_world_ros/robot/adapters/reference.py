"""The ``reference`` adapter: the calibrated reference model of the arm's joint tracking.

The simulator's arm follows this model exactly in free space
(:mod:`ctrl_world_ros.robot.arm_tracking`, fitted to DROID recordings;
:class:`ctrl_world_ros.sim.controller.ArmController` tracks it with computed torque), so
imagining a simulator scene with this adapter predicts the joints the simulator would
report for the same commands. Each prediction starts at rest with the target at ``q0``
(the adapter knows only the joints, like every adapter).
"""

from pathlib import Path
from typing import Optional, Union

import numpy as np

from ctrl_world_ros.robot.adapters.base import JointVelocityAdapter
from ctrl_world_ros.robot.arm_tracking import load_tracking_calibration, simulate_reference
from ctrl_world_ros.robot.description import DROID_CONTROL_HZ, RobotDescription
from ctrl_world_ros.robot.validation import check_int

SUBSTEPS = 32
"""Integration steps per 15 Hz control step (the simulator's default physics substeps)."""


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

    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Roll the model out from rest at q0 [B, 7] over velocities [B, N, 7]."""
        return simulate_reference(q0, np.zeros_like(q0), q0, velocities, self._params,
                                  self._substeps, self._lower, self._upper)
