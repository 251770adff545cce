"""The calibrated low-level tracking of the MuJoCo arm and gripper.

:class:`ArmController` makes the MuJoCo arm follow the reference model of the real arm's
joint response (:mod:`ctrl_world_ros.robot.arm_tracking`: DROID's joint-velocity command
semantics and the calibrated per-joint model) with computed-torque control
(``tau = M(q) a + bias``), so in free space the simulated joints equal the reference
model's, while contacts still act on the arm physically. The gripper position command is
rate-limited at the calibrated speed and drives the finger servo.
"""

import math
from typing import Sequence, Union

import mujoco
import numpy as np

from ctrl_world_ros.robot.actions import normalize_joint_velocity
from ctrl_world_ros.robot.arm_tracking import (
    droid_joint_target, tracking_velocity_update, TrackingParams)
from ctrl_world_ros.robot.description import (
    ARM_DOF, DROID_CONTROL_HZ, finger_to_gripper, GRIPPER_FINGER_TRAVEL, gripper_to_finger,
    RobotDescription)
from ctrl_world_ros.sim.scene import SceneIndex


def _as_index(indices: Sequence[int]) -> Union[slice, np.ndarray]:
    """Return a slice for contiguous indices (views, faster), else an index array."""
    indices = [int(i) for i in indices]
    if indices == list(range(indices[0], indices[0] + len(indices))):
        return slice(indices[0], indices[0] + len(indices))
    return np.asarray(indices)


class ArmController:
    """Runs one 15 Hz DROID control step of the MuJoCo arm and gripper.

    Args:
        model: the compiled scene (``mujoco.MjModel``).
        index: the scene's ids (:func:`ctrl_world_ros.sim.scene.index_scene`).
        description: the arm (its joint limits clip the targets).
        params: the calibrated reference model.
        substeps: physics steps per control step (model.opt.timestep * 15 * substeps = 1).

    """

    def __init__(self, model, index: SceneIndex, description: RobotDescription,
                 params: TrackingParams, substeps: int) -> None:
        """Check the timestep and precompute the per-joint arrays."""
        self._model = model
        self._index = index
        self._params = params
        self._substeps = int(substeps)
        self._dt = float(model.opt.timestep)
        if not math.isclose(self._dt * DROID_CONTROL_HZ * self._substeps, 1.0, rel_tol=1e-9):
            raise ValueError(f'model timestep {self._dt!r} s times {self._substeps} substeps '
                             f'is not one 15 Hz control step')
        params.check_timestep(self._dt)
        self._lower = description.position_lower
        self._upper = description.position_upper
        self._kp = np.asarray(params.stiffness)
        self._kd = np.asarray(params.damping)
        self._fc = np.asarray(params.friction)
        self._qpos = _as_index(index.arm_qpos)
        self._dof = _as_index(index.arm_dof)
        self._act = _as_index(index.arm_actuators)
        self._delay = params.delay_substep(self._substeps)
        self._gripper_step = params.gripper_speed * self._dt
        self._acc = np.zeros(model.nv)
        self._force = np.zeros(model.nv)
        self._target = np.zeros(ARM_DOF)
        self._gripper_command = 0.0

    @property
    def params(self) -> TrackingParams:
        """Return the reference model parameters."""
        return self._params

    @property
    def target(self) -> np.ndarray:
        """Return the joint target in force [7], rad (a copy)."""
        return self._target.copy()

    @property
    def gripper_command(self) -> float:
        """Return the rate-limited gripper command in force, 0 open .. 1 closed."""
        return self._gripper_command

    def reset(self, data) -> None:
        """Hold the current joints and gripper opening (call after setting qpos)."""
        self._target = data.qpos[self._qpos].copy()
        self._gripper_command = float(finger_to_gripper(data.qpos[self._index.finger_qpos]))
        data.ctrl[:] = 0.0
        data.ctrl[self._index.gripper_actuator] = gripper_to_finger(self._gripper_command)

    def step(self, data, velocity: np.ndarray, gripper: float) -> None:
        """Advance one 15 Hz control step, i.e. ``substeps`` physics steps, under a command.

        Args:
            data: the ``mujoco.MjData`` of the scene.
            velocity: [7] DROID-normalised joint velocities (normalised again here).
            gripper: gripper position command, 0 open .. 1 closed (clipped).

        """
        model = self._model
        velocity = normalize_joint_velocity(velocity)
        gripper = min(max(float(gripper), 0.0), 1.0)
        qpos, dof, act = self._qpos, self._dof, self._act
        kp, kd, fc, dt = self._kp, self._kd, self._fc, self._dt
        gripper_actuator = self._index.gripper_actuator
        for sub in range(self._substeps):
            mujoco.mj_step1(model, data)
            q = data.qpos[qpos]
            qd = data.qvel[dof]
            if sub == self._delay:
                self._target = droid_joint_target(q, velocity, self._lower, self._upper)
            new_qd = tracking_velocity_update(q, qd, self._target, kp, kd, fc, dt)
            self._acc[dof] = (new_qd - qd) / dt
            mujoco.mj_mulM(model, data, self._force, self._acc)
            data.ctrl[act] = self._force[dof] + data.qfrc_bias[dof]
            if self._gripper_command != gripper:
                error = gripper - self._gripper_command
                step = min(max(error, -self._gripper_step), self._gripper_step)
                self._gripper_command = (gripper if abs(error) <= self._gripper_step
                                         else self._gripper_command + step)
                data.ctrl[gripper_actuator] = (1.0 - self._gripper_command) * (
                    GRIPPER_FINGER_TRAVEL)
            mujoco.mj_step2(model, data)
