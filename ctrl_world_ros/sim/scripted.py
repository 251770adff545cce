"""Scripted experts of the simulator tasks (for data generation, not evaluation).

The experts read the SIMULATOR STATE (object poses, the MuJoCo Jacobian), which a
real policy cannot: use them to generate demonstrations or to smoke-test tasks,
never as an evaluation baseline. Each expert moves the grasp point through
task-specific Cartesian waypoints (above the object, descend, close, lift, over the
goal, descend, open, retreat); a damped-least-squares IK step (MuJoCo ``mj_jacSite``)
turns the Cartesian velocity into joint velocities, which are converted into DROID
commands with the inverse of the calibrated arm response
(:meth:`TrackingParams.command_for_velocity`) and DROID-normalised.
"""

from dataclasses import dataclass
import math
from typing import Callable, List, Optional, Tuple

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ctrl_world_ros.robot.actions import normalize_joint_velocity
from ctrl_world_ros.robot.description import ARM_DOF, DROID_RESET_POSE
from ctrl_world_ros.robot.validation import PositiveFields
from ctrl_world_ros.sim.vocabulary import TABLE_TOP_Z

_DOWN = np.diag([1.0, -1.0, -1.0])
_MIN_GRASP_Z = TABLE_TOP_Z + 0.03
_PUSH_LEAD = 0.08


@dataclass(frozen=True)
class ExpertConfig(PositiveFields):
    """Gains and geometry of the scripted experts.

    Attributes:
        position_gain: Cartesian position gain, 1/s.
        rotation_gain: orientation gain, 1/s.
        max_speed: grasp-point speed limit, m/s.
        push_speed: speed limit while pushing, m/s.
        max_angular_speed: angular speed limit, rad/s.
        ik_damping: damped-least-squares damping (m or rad).
        nullspace_gain: pull towards the reset posture in the Jacobian's null space, 1/s.
        tolerance: position tolerance of a waypoint, m.
        approach_height: height above an object before descending, m.
        lift_height: height of the grasp point while carrying, m.
        phase_timeout: control steps before a waypoint is given up.

    """

    position_gain: float = 2.5
    rotation_gain: float = 2.0
    max_speed: float = 0.25
    push_speed: float = 0.12
    max_angular_speed: float = 1.0
    ik_damping: float = 0.05
    nullspace_gain: float = 0.5
    tolerance: float = 0.01
    approach_height: float = 0.10
    lift_height: float = 0.18
    phase_timeout: int = 75


@dataclass(frozen=True)
class Waypoint:
    """One phase of a scripted motion.

    Attributes:
        name: phase name (for logs).
        goal: function of the expert returning (grasp-point position [3], yaw rad).
        gripper: gripper command during the phase, 0 open .. 1 closed.
        tolerance: position tolerance, m (None: the config's).
        wait: control steps to hold once reached (e.g. while the gripper closes).
        speed: speed limit, m/s (None: the config's).
        timeout: control steps before the phase is given up (None: the config's).

    """

    name: str
    goal: Callable[['ScriptedExpert'], Tuple[np.ndarray, float]]
    gripper: float
    tolerance: Optional[float] = None
    wait: int = 0
    speed: Optional[float] = None
    timeout: Optional[int] = None


def _clip_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector if norm <= limit else vector * (limit / norm)


def _yaw_of_quat(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class ScriptedExpert:
    """A waypoint expert for the current episode of a :class:`DroidSimEnv`.

    Build one after each ``env.reset()``; call :meth:`act` before each ``env.step``.

    Args:
        env: the environment (reset already).
        config: gains and geometry.
        episode: the episode to act out (default: the env's own); pass a changed copy to
            script a failure, e.g. another ``target`` for a wrong-object episode.

    """

    def __init__(self, env, config: ExpertConfig = ExpertConfig(),
                 episode=None) -> None:
        """Plan the waypoints of ``episode`` (default: the env's current episode)."""
        self._env = env
        self._config = config
        self._model = env.model
        self._data = env.data
        self._index = env.index
        self._episode = env.episode if episode is None else episode
        self._tracking = env.tracking
        self._jacp = np.zeros((3, self._model.nv))
        self._jacr = np.zeros((3, self._model.nv))
        self._dof = list(self._index.arm_dof)
        self._phase = 0
        self._phase_steps = 0
        self._waited = 0
        self._grip_offset = np.zeros(3)
        self._yaw = self._grasp_yaw(self._episode.target)
        self._waypoints = self._plan()

    # -- state helpers ------------------------------------------------------------------

    def _pose(self, name: str) -> np.ndarray:
        address = self._index.object_qpos[name]
        return self._data.qpos[address:address + 7]

    def _size(self, name: str) -> float:
        return self._env.task.block(name).size

    def _tcp(self) -> np.ndarray:
        return self._data.site_xpos[self._index.tcp_site].copy()

    def _hand_yaw(self) -> float:
        rotation = self._data.site_xmat[self._index.tcp_site].reshape(3, 3)
        return math.atan2(rotation[1, 0], rotation[0, 0])

    def _grasp_yaw(self, name: str) -> float:
        """Hand yaw aligning the fingers with the block's faces, closest to now."""
        block_yaw = _yaw_of_quat(self._pose(name)[3:7])
        now = self._hand_yaw()
        candidates = block_yaw + np.arange(-4, 5) * math.pi / 2
        return float(candidates[np.argmin(np.abs(candidates - now))])

    @property
    def phase(self) -> str:
        """Return the name of the current phase, 'done' at the end."""
        if self._phase >= len(self._waypoints):
            return 'done'
        return self._waypoints[self._phase].name

    @property
    def done(self) -> bool:
        """Return whether every waypoint has been passed."""
        return self._phase >= len(self._waypoints)

    # -- plans --------------------------------------------------------------------------

    def _above(self, name: str, height: float) -> Tuple[np.ndarray, float]:
        position = self._pose(name)[:3].copy()
        position[2] = max(position[2], _MIN_GRASP_Z) + height
        return position, self._yaw

    def _carry_to(self, xy: np.ndarray, block_z: float) -> Tuple[np.ndarray, float]:
        """Grasp-point goal putting the held block's centre at (xy, block_z)."""
        return np.array([xy[0], xy[1], block_z]) - self._grip_offset, self._yaw

    def _plan(self) -> List[Waypoint]:
        episode = self._episode
        config = self._config
        target = episode.target
        if episode.task == 'push_to_region':
            return self._plan_push()
        scene = self._env.scene
        size = self._size(target)

        def place_z(expert) -> float:
            if episode.goal == 'bowl':
                return self._pose('bowl')[2] + scene.bowl_height + size / 2 + 0.02
            if episode.goal == 'towel':
                return self._pose('towel')[2] + 0.004 + size / 2 + 0.012
            base = episode.goal
            return self._pose(base)[2] + (self._size(base) + size) / 2 + 0.01

        def grasp(expert):
            position = self._pose(target)[:3].copy()
            position[2] = max(position[2], _MIN_GRASP_Z)
            return position, self._yaw

        def lift(expert):
            position = self._tcp()
            position[2] = config.lift_height
            return position, self._yaw

        def over_goal(expert):
            xy = self._pose(episode.goal)[:2]
            return self._carry_to(xy, config.lift_height + self._grip_offset[2])

        def lower(expert):
            return self._carry_to(self._pose(episode.goal)[:2], place_z(expert))

        def retreat(expert):
            position = self._tcp()
            position[2] = config.lift_height
            return position, self._yaw

        return [
            Waypoint('above_target', lambda e: self._above(target, config.approach_height),
                     0.0, tolerance=0.02),
            Waypoint('descend', grasp, 0.0, tolerance=0.006),
            Waypoint('close', grasp, 1.0, tolerance=0.02, wait=12),
            Waypoint('lift', lift, 1.0, tolerance=0.03),
            Waypoint('over_goal', over_goal, 1.0, tolerance=0.015),
            Waypoint('lower', lower, 1.0, tolerance=0.015),
            Waypoint('open', lower, 0.0, tolerance=0.05, wait=10),
            Waypoint('retreat', retreat, 0.0, tolerance=0.03),
        ]

    def _plan_push(self) -> List[Waypoint]:
        episode = self._episode
        config = self._config
        target = episode.target
        size = self._size(target)
        center = np.asarray(episode.region_center)
        contact = size / 2 + 0.012

        def direction() -> np.ndarray:
            offset = center - self._pose(target)[:2]
            norm = float(np.linalg.norm(offset))
            return offset / norm if norm > 1e-6 else np.array([1.0, 0.0])

        start = self._pose(target)[:2] - direction() * (contact + 0.05)
        self._yaw = self._nearest_yaw(math.atan2(*direction()[::-1]) + math.pi / 2)

        def behind(height: float):
            def goal(expert):
                return np.array([start[0], start[1], _MIN_GRASP_Z + height]), self._yaw
            return goal

        def push(expert):
            # Aim ahead of the contact point along the block-to-marker line.
            xy = self._pose(target)[:2] + direction() * (_PUSH_LEAD - contact)
            return np.array([xy[0], xy[1], _MIN_GRASP_Z]), self._yaw

        def retreat(expert):
            position = self._tcp()
            position[2] = config.lift_height
            return position, self._yaw

        return [
            Waypoint('above_start', behind(config.approach_height), 1.0, tolerance=0.02),
            Waypoint('descend', behind(0.0), 1.0, tolerance=0.008),
            _PushWaypoint('push', push, 1.0, tolerance=0.0, speed=config.push_speed,
                          timeout=4 * config.phase_timeout),
            Waypoint('retreat', retreat, 1.0, tolerance=0.03),
        ]

    def _nearest_yaw(self, yaw: float) -> float:
        now = self._hand_yaw()
        candidates = yaw + np.arange(-4, 5) * math.pi
        return float(candidates[np.argmin(np.abs(candidates - now))])

    # -- control ------------------------------------------------------------------------

    def _push_finished(self) -> bool:
        episode = self._episode
        block = self._pose(episode.target)[:2]
        half = self._env.scene.region_size / 2
        return bool(np.all(np.abs(block - np.asarray(episode.region_center)) < 0.6 * half))

    def _advance(self, waypoint: Waypoint, error: float) -> None:
        self._phase_steps += 1
        tolerance = self._config.tolerance if waypoint.tolerance is None else (
            waypoint.tolerance)
        if isinstance(waypoint, _PushWaypoint):
            reached = self._push_finished()
        else:
            reached = error < tolerance
        if reached:
            self._waited += 1
        timeout = self._config.phase_timeout if waypoint.timeout is None else (
            waypoint.timeout)
        if (reached and self._waited > waypoint.wait) or self._phase_steps > timeout:
            if waypoint.name == 'close':
                position = self._pose(self._episode.target)[:3]
                self._grip_offset = position - self._tcp()
            self._phase += 1
            self._phase_steps = 0
            self._waited = 0

    def joint_velocity_for(self, velocity: np.ndarray, angular: np.ndarray) -> np.ndarray:
        """Joint velocities [7], rad/s, giving the grasp point a twist (m/s, rad/s) (DLS IK)."""
        mujoco.mj_jacSite(self._model, self._data, self._jacp, self._jacr,
                          self._index.tcp_site)
        jacobian = np.concatenate([self._jacp[:, self._dof], self._jacr[:, self._dof]])
        twist = np.concatenate([velocity, angular])
        damping = self._config.ik_damping ** 2 * np.eye(6)
        solve = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + damping, np.eye(6))
        q = self._env.joint_position()
        null = (np.eye(ARM_DOF) - solve @ jacobian) @ (
            self._config.nullspace_gain * (DROID_RESET_POSE - q))
        return solve @ twist + null

    def act(self) -> np.ndarray:
        """Return the DROID action [8] for the current state (7 normalised velocities, gripper)."""
        if self.done:
            return np.concatenate([np.zeros(ARM_DOF), [self._waypoints[-1].gripper]])
        waypoint = self._waypoints[self._phase]
        goal, yaw = waypoint.goal(self)
        tcp = self._tcp()
        error = goal - tcp
        self._advance(waypoint, float(np.linalg.norm(error)))
        if self.done:
            return np.concatenate([np.zeros(ARM_DOF), [waypoint.gripper]])
        waypoint = self._waypoints[self._phase]
        goal, yaw = waypoint.goal(self)
        speed = self._config.max_speed if waypoint.speed is None else waypoint.speed
        velocity = _clip_norm(self._config.position_gain * (goal - tcp), speed)
        rotation = self._data.site_xmat[self._index.tcp_site].reshape(3, 3)
        desired = Rotation.from_rotvec([0.0, 0.0, yaw]).as_matrix() @ _DOWN
        rotation_error = Rotation.from_matrix(desired @ rotation.T).as_rotvec()
        angular = _clip_norm(self._config.rotation_gain * rotation_error,
                             self._config.max_angular_speed)
        joint_speed = self.joint_velocity_for(velocity, angular)
        command = normalize_joint_velocity(self._tracking.command_for_velocity(joint_speed))
        return np.concatenate([command, [waypoint.gripper]])


class _PushWaypoint(Waypoint):
    """A waypoint that ends when the pushed block is on the marker."""


def run_expert(env, task: Optional[str] = None, seed: Optional[int] = None,
               max_steps: int = 300, config: ExpertConfig = ExpertConfig()) -> dict:
    """Run one scripted episode; return {'success', 'instruction_followed', 'steps', 'phase'}.

    Stops early once the expert is done and the task succeeded.
    """
    env.reset(task=task, seed=seed)
    expert = ScriptedExpert(env, config)
    steps = 0
    for steps in range(1, max_steps + 1):
        env.step(expert.act())
        if expert.done and env.success():
            break
    evaluation = env.evaluate()
    return {'success': evaluation.success,
            'instruction_followed': evaluation.instruction_followed, 'steps': steps,
            'phase': expert.phase}
