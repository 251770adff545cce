"""Grasp-point motion of the DROID arm from joint positions only: FK, Jacobian, DLS IK.

A policy that wants to move the grasp point (TCP, between the finger pads) along a
Cartesian twist needs only the measured joints: :class:`ArmKinematics` computes the link
frames, the TCP pose and its Jacobian with pytorch-kinematics from the package URDF, and
:class:`MotionController` turns a twist into joint velocities (damped least squares plus
a pull towards the DROID reset posture in the Jacobian's null space) and those into
DROID commands with the inverse of the robot's calibrated joint response
(:class:`ArmResponse`, :meth:`TrackingParams.command_for_velocity`), as a real DROID
policy would be tuned to its robot. Nothing here reads simulator state.

Frames: the robot base frame (table top z = 0), metres, radians, seconds. The TCP is
``TCP_OFFSET`` along the flange's z axis (the hand is fixed to the flange unrotated).
"""

from dataclasses import dataclass
import math
from typing import Dict, Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation
import torch

from ctrl_world_ros.robot.actions import normalize_joint_velocity
from ctrl_world_ros.robot.arm_tracking import load_tracking_calibration, TrackingParams
from ctrl_world_ros.robot.description import (
    ARM_DOF, DROID_CONTROL_HZ, DROID_RESET_POSE, RobotDescription, TCP_OFFSET)
from ctrl_world_ros.robot.validation import PositiveFields

DOWN = np.diag([1.0, -1.0, -1.0])
"""TCP orientation [3, 3] pointing the fingers straight down at hand yaw 0."""


def yaw_of(rotation: np.ndarray) -> float:
    """Yaw (rad) of a TCP rotation [3, 3]: the angle of its x axis about the base z."""
    return math.atan2(float(rotation[1, 0]), float(rotation[0, 0]))


def down_rotation(yaw: float) -> np.ndarray:
    """TCP rotation [3, 3] pointing the fingers down with hand yaw ``yaw`` (rad)."""
    return Rotation.from_rotvec([0.0, 0.0, yaw]).as_matrix() @ DOWN


class ArmKinematics:
    """Link frames, TCP pose and TCP Jacobian of the DROID arm (float64, CPU).

    Args:
        description: the arm (its URDF; joint limits are unused here).
        tcp_offset: distance of the grasp point from the flange along its z axis, m.

    """

    def __init__(self, description: RobotDescription = RobotDescription(),
                 tcp_offset: float = TCP_OFFSET) -> None:
        """Build the pytorch-kinematics chain base -> flange once."""
        # pytorch_kinematics loads MuJoCo (for its MJCF reader) when it is installed:
        # imported here so that the policies import without the simulator's extra.
        import pytorch_kinematics as pk

        if not isinstance(description, RobotDescription):
            raise ValueError(f'description must be a RobotDescription, got {description!r}')
        if not 0.0 <= float(tcp_offset) <= 0.5:
            raise ValueError(f'tcp_offset must be in [0, 0.5] m, got {tcp_offset!r}')
        self._description = description
        self._tcp_offset = float(tcp_offset)
        chain = pk.build_serial_chain_from_urdf(
            description.urdf().encode('utf-8'), description.flange_link,
            description.base_link)
        self._chain = chain.to(dtype=torch.float64)
        self._tcp_location = torch.tensor([[0.0, 0.0, self._tcp_offset]],
                                          dtype=torch.float64)

    @property
    def description(self) -> RobotDescription:
        """Return the arm description."""
        return self._description

    @property
    def tcp_offset(self) -> float:
        """Return the TCP offset from the flange, m."""
        return self._tcp_offset

    @staticmethod
    def _joints(q) -> torch.Tensor:
        array = np.asarray(q, dtype=np.float64)
        if array.shape != (ARM_DOF,) or not np.all(np.isfinite(array)):
            raise ValueError(f'joint positions must be {ARM_DOF} finite values (rad), got '
                             f'{array!r}')
        return torch.from_numpy(array.copy())[None]

    def link_matrices(self, q: np.ndarray) -> Dict[str, np.ndarray]:
        """Pose [4, 4] in the base frame of every chain link (link0 .. link8) at q [7], rad."""
        frames = self._chain.forward_kinematics(self._joints(q), end_only=False)
        return {name: frame.get_matrix()[0].numpy() for name, frame in frames.items()}

    def flange_matrix(self, q: np.ndarray) -> np.ndarray:
        """Flange pose [4, 4] in the base frame at q [7], rad."""
        return self._chain.forward_kinematics(self._joints(q)).get_matrix()[0].numpy()

    def tcp_matrix(self, q: np.ndarray) -> np.ndarray:
        """TCP pose [4, 4] in the base frame at q [7], rad."""
        matrix = self.flange_matrix(q).copy()
        matrix[:3, 3] = matrix[:3, 3] + self._tcp_offset * matrix[:3, 2]
        return matrix

    def tcp_jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian [6, 7] at q [7]: rows 0-2 linear (m/rad), 3-5 angular, base frame."""
        return self._chain.jacobian(self._joints(q), locations=self._tcp_location)[0].numpy()


class ArmResponse:
    """The robot's calibrated joint response to DROID commands (for commands and prediction).

    Commands: :meth:`command_for` is the inverse of the steady-state response (friction
    compensated). Prediction: within a chunk, the joint speed approaches its steady
    state at rate ``damping + stiffness / 30`` per joint (the target is re-anchored at
    every 15 Hz command), integrated exactly over one control step.

    Args:
        params: the tracking parameters (default: the shipped DROID calibration).

    """

    def __init__(self, params: Optional[TrackingParams] = None) -> None:
        """Keep the parameters and the per-joint response rates."""
        self._params = load_tracking_calibration() if params is None else params
        if not isinstance(self._params, TrackingParams):
            raise ValueError(f'params must be TrackingParams, got {self._params!r}')
        self._rate = (np.asarray(self._params.damping)
                      + np.asarray(self._params.stiffness) / (2 * DROID_CONTROL_HZ))

    @property
    def params(self) -> TrackingParams:
        """Return the tracking parameters."""
        return self._params

    def command_for(self, joint_speed: np.ndarray) -> np.ndarray:
        """DROID-normalised command [7] for a desired joint speed [7], rad/s."""
        return normalize_joint_velocity(self._params.command_for_velocity(joint_speed))

    def predict(self, q: np.ndarray, qd: np.ndarray,
                command: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Joints [7] (rad) and speeds [7] (rad/s) one control step after ``command`` [7]."""
        dt = 1.0 / DROID_CONTROL_HZ
        steady = self._params.steady_state_velocity(normalize_joint_velocity(command))
        decay = np.exp(-self._rate * dt)
        q_next = q + steady * dt + (qd - steady) * (1.0 - decay) / self._rate
        return q_next, steady + (qd - steady) * decay


def _clip_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector if norm <= limit else vector * (limit / norm)


@dataclass(frozen=True)
class MotionConfig(PositiveFields):
    """Gains and limits of grasp-point motion (each a positive finite number).

    Attributes:
        position_gain: Cartesian position gain, 1/s.
        rotation_gain: orientation gain, 1/s.
        max_speed: grasp-point speed limit, m/s.
        max_angular_speed: angular speed limit, rad/s.
        ik_damping: damped-least-squares damping (m or rad).
        nullspace_gain: pull towards the reset posture in the null space, 1/s.
        joint_gain: gain of joint-space moves (e.g. back to the reset pose), 1/s.
        max_joint_speed: joint speed limit of joint-space moves, rad/s.

    """

    position_gain: float = 3.0
    rotation_gain: float = 2.5
    max_speed: float = 0.3
    max_angular_speed: float = 1.2
    ik_damping: float = 0.05
    nullspace_gain: float = 0.5
    joint_gain: float = 2.0
    max_joint_speed: float = 0.8


class MotionController:
    """Turns grasp-point goals or twists into DROID joint-velocity commands.

    Args:
        config: gains and limits.
        kinematics: the arm's kinematics (default: FR3 with the sim's TCP offset).
        response: the robot's joint response (default: the shipped calibration).

    """

    def __init__(self, config: MotionConfig = MotionConfig(),
                 kinematics: Optional[ArmKinematics] = None,
                 response: Optional[ArmResponse] = None) -> None:
        """Keep the parts (built with their defaults when None)."""
        if not isinstance(config, MotionConfig):
            raise ValueError(f'config must be a MotionConfig, got {config!r}')
        self._config = config
        self._kinematics = ArmKinematics() if kinematics is None else kinematics
        self._response = ArmResponse() if response is None else response
        self._reset = np.array(DROID_RESET_POSE)

    @property
    def config(self) -> MotionConfig:
        """Return the gains and limits."""
        return self._config

    @property
    def kinematics(self) -> ArmKinematics:
        """Return the arm kinematics."""
        return self._kinematics

    @property
    def response(self) -> ArmResponse:
        """Return the arm response model."""
        return self._response

    def joint_velocity_for_twist(self, q: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """Joint speeds [7], rad/s, giving the TCP ``twist`` [6] (m/s, rad/s; base frame).

        Damped least squares, plus the null-space pull towards the DROID reset pose.
        """
        jacobian = self._kinematics.tcp_jacobian(q)
        damping = self._config.ik_damping ** 2 * np.eye(6)
        pseudo = jacobian.T @ np.linalg.inv(jacobian @ jacobian.T + damping)
        null = (np.eye(ARM_DOF) - pseudo @ jacobian) @ (
            self._config.nullspace_gain * (self._reset - np.asarray(q)))
        return pseudo @ np.asarray(twist, dtype=np.float64) + null

    def twist_towards(self, tcp: np.ndarray, position: np.ndarray, yaw: float,
                      speed: Optional[float] = None) -> np.ndarray:
        """Return the TCP twist [6] from pose ``tcp`` [4, 4] to ``position`` [3], down at ``yaw``.

        Proportional in position and orientation; the horizontal and the vertical speed
        are each limited to ``speed`` m/s (default: the config's max_speed).
        """
        limit = self._config.max_speed if speed is None else float(speed)
        velocity = self._config.position_gain * (np.asarray(position) - tcp[:3, 3])
        # Horizontal and vertical speeds are limited apart, so that a long horizontal
        # move still holds its height (e.g. pushing against a block's friction).
        velocity[:2] = _clip_norm(velocity[:2], limit)
        velocity[2] = float(np.clip(velocity[2], -limit, limit))
        error = Rotation.from_matrix(down_rotation(yaw) @ tcp[:3, :3].T).as_rotvec()
        angular = _clip_norm(self._config.rotation_gain * error,
                             self._config.max_angular_speed)
        return np.concatenate([velocity, angular])

    def command_towards(self, q: np.ndarray, position: np.ndarray, yaw: float,
                        speed: Optional[float] = None) -> np.ndarray:
        """DROID command [7] moving the TCP from joints q [7] towards ``position`` at ``yaw``."""
        twist = self.twist_towards(self._kinematics.tcp_matrix(q), position, yaw, speed)
        return self._response.command_for(self.joint_velocity_for_twist(q, twist))

    def command_to_joints(self, q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """DROID command [7] of a joint-space move from q [7] towards ``goal`` [7], rad."""
        speed = self._config.joint_gain * (np.asarray(goal) - np.asarray(q))
        peak = float(np.max(np.abs(speed)))
        if peak > self._config.max_joint_speed:
            speed = speed * (self._config.max_joint_speed / peak)
        return self._response.command_for(speed)
