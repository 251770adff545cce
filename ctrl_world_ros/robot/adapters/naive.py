"""The naive adapter: DROID's own target integration (the baseline)."""

import numpy as np

from ctrl_world_ros.robot.actions import MAX_JOINT_DELTA_RAD, normalize_joint_velocity
from ctrl_world_ros.robot.adapters.base import JointVelocityAdapter


class NaiveAdapter(JointVelocityAdapter):
    """Assumes the arm reaches DROID's target each step: q[t+1] = q[t] + 0.2 * normalize(v[t]).

    The real arm moves about a quarter of that per step, so this overshoots (about
    0.2 rad mean error over a 15-step chunk on the DROID samples).
    """

    name = 'naive'

    def _predict(self, q0: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Positions [B, N, 7] = q0 + 0.2 * cumulative sum of normalised velocities."""
        steps = MAX_JOINT_DELTA_RAD * normalize_joint_velocity(velocities)
        return q0[:, None, :] + np.cumsum(steps, axis=1)
