"""DroidSimEnv: the reference DROID robot in MuJoCo, stepped like DROID's RobotEnv.

``step(action)`` takes DROID's 8-D action (7 normalised joint velocities + gripper
position, 0 open .. 1 closed) and advances exactly one 15 Hz control step (1/15 s of
sim time, ``physics_substeps`` physics steps); the arm follows the command with the
lag of the real DROID arm (:mod:`ctrl_world_ros.robot.arm_tracking`). Each reset draws an
episode of the configured task (object layout, instruction) and the exterior camera
poses from the episode seed, so episodes are reproducible bit for bit.

Seeds: ``reset(seed=s)`` uses ``numpy.random.default_rng(s)``; ``reset()`` without a
seed uses ``default_rng((config.seed, n))`` for the n-th such reset (n = 0, 1, ...).
"""

from dataclasses import dataclass, field
import difflib
import math
from typing import Dict, Mapping, Optional, Sequence, Tuple, Union

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ctrl_world_ros.robot.arm_tracking import load_tracking_calibration
from ctrl_world_ros.robot.camera import CameraCalibration, RigCalibration
from ctrl_world_ros.robot.description import (
    ARM_DOF, DROID_CONTROL_HZ, DROID_RESET_POSE, finger_to_gripper, GRIPPER_FINGER_TRAVEL,
    MODELS, RobotDescription)
from ctrl_world_ros.sim.cameras import (
    CameraIntrinsics, CameraRandomization, CameraRig, EXTERIOR_VIEWS, RenderConfig,
    sample_exterior_poses, VIEWS)
from ctrl_world_ros.sim.controller import ArmController
from ctrl_world_ros.sim.scene import compile_scene
from ctrl_world_ros.sim.tasks import (
    check_task_name, make_task, SimState, Task, TaskEpisode, TaskEvaluation)
from ctrl_world_ros.sim.vocabulary import FLOOR_Z, SceneSpec

ACTION_DIM = ARM_DOF + 1
"""Length of a DROID action: 7 joint velocities + gripper position."""

_SETTLE_SUBSTEPS = 16


@dataclass(frozen=True)
class DroidSimConfig:
    """Configuration of :class:`DroidSimEnv`.

    Attributes:
        robot_model: 'fr3' or 'panda'.
        joint_prefix: joint and link name prefix; None means f'{robot_model}_'.
        task: default task name (see :data:`ctrl_world_ros.sim.tasks.TASK_NAMES`).
        image_height: rendered image height, pixels.
        image_width: rendered image width, pixels.
        views: views to render each step (subset of exterior_1, exterior_2, wrist).
        render: render images in observations (False: state only, images empty).
        physics_substeps: physics steps per control step (timestep 1 / (15 n) s).
        cameras: per-episode range of the exterior camera poses.
        calibration: tracking calibration JSON path; None uses the shipped one.
        seed: base seed of resets without an explicit seed.
        reset_joint_noise: uniform noise on the reset joints, +- rad.

    """

    robot_model: str = 'fr3'
    joint_prefix: Optional[str] = None
    task: str = 'pick_place'
    image_height: int = 192
    image_width: int = 320
    views: Tuple[str, ...] = VIEWS
    render: bool = True
    physics_substeps: int = 32
    cameras: CameraRandomization = field(default_factory=CameraRandomization)
    calibration: Optional[str] = None
    seed: int = 0
    reset_joint_noise: float = 0.0

    def __post_init__(self) -> None:
        """Validate every field (errors quote the bad value)."""
        if self.robot_model not in MODELS:
            close = difflib.get_close_matches(str(self.robot_model), MODELS, n=1)
            hint = f'; did you mean {close[0]!r}?' if close else ''
            raise ValueError(f'unknown robot_model {self.robot_model!r}{hint} '
                             f'(choices: {", ".join(MODELS)})')
        RobotDescription(self.robot_model, self.joint_prefix)
        check_task_name(self.task)
        RenderConfig(self.image_width, self.image_height, tuple(self.views))
        object.__setattr__(self, 'views', tuple(self.views))
        if not isinstance(self.render, bool):
            raise ValueError(f'render must be a bool, got {self.render!r}')
        if not isinstance(self.physics_substeps, int) or not 4 <= self.physics_substeps <= 256:
            raise ValueError(f'physics_substeps must be an int in [4, 256], got '
                             f'{self.physics_substeps!r}')
        if not isinstance(self.cameras, CameraRandomization):
            raise ValueError(f'cameras must be a CameraRandomization, got {self.cameras!r}')
        if self.calibration is not None and not isinstance(self.calibration, str):
            raise ValueError(f'calibration must be a path string or None, got '
                             f'{self.calibration!r}')
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f'seed must be an int >= 0, got {self.seed!r}')
        if not isinstance(self.reset_joint_noise, (int, float)) or not (
                0.0 <= self.reset_joint_noise <= 0.3):
            raise ValueError(f'reset_joint_noise must be in [0, 0.3] rad, got '
                             f'{self.reset_joint_noise!r}')

    @property
    def timestep(self) -> float:
        """Return the physics timestep, s."""
        return 1.0 / (DROID_CONTROL_HZ * self.physics_substeps)


@dataclass(frozen=True)
class Observation:
    """What the robot reports after a reset or a step (arrays are read-only).

    Attributes:
        images: view name -> RGB uint8 [H, W, 3] (empty when rendering is off).
        joint_position: [7] measured joints, rad.
        joint_velocity: [7] measured joint velocities, rad/s.
        gripper_position: 0 open .. 1 closed.
        flange_pose: [6] flange (link8) pose in the base frame, xyz m + scipy euler
            'xyz' rad (DROID's cartesian_position).
        instruction: the episode's language instruction.
        sim_time: simulated time since the reset, s (step / 15).
        step: control steps since the reset.

    """

    images: Mapping[str, np.ndarray]
    joint_position: np.ndarray
    joint_velocity: np.ndarray
    gripper_position: float
    flange_pose: np.ndarray
    instruction: str
    sim_time: float
    step: int


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.array(array)
    array.setflags(write=False)
    return array


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


class DroidSimEnv:
    """The reference DROID simulator: a calibrated arm, cameras and a task.

    Args:
        config: the configuration (validated on construction).

    """

    def __init__(self, config: DroidSimConfig = DroidSimConfig()) -> None:
        """Compile the scene, load the calibration and set up the cameras."""
        if not isinstance(config, DroidSimConfig):
            raise ValueError(f'config must be a DroidSimConfig, got {config!r}')
        self._config = config
        self._description = RobotDescription(config.robot_model, config.joint_prefix)
        self._spec = SceneSpec(description=self._description,
                               physics_substeps=config.physics_substeps,
                               render_width=max(config.image_width, 16),
                               render_height=max(config.image_height, 16))
        self._model, self._index = compile_scene(self._spec)
        self._data = mujoco.MjData(self._model)
        self._params = load_tracking_calibration(config.calibration)
        self._controller = ArmController(self._model, self._index, self._description,
                                         self._params, config.physics_substeps)
        self._cameras = CameraRig(self._model, self._index.cameras,
                                  RenderConfig(config.image_width, config.image_height,
                                               config.views))
        self._contype = self._model.geom_contype.copy()
        self._conaffinity = self._model.geom_conaffinity.copy()
        self._tasks: Dict[str, Task] = {}
        self._unseeded_resets = 0
        self._episode: Optional[TaskEpisode] = None
        self._task: Optional[Task] = None
        self._initial: Dict[str, np.ndarray] = {}
        self._steps = 0
        self._seed: Optional[Union[int, Tuple[int, int]]] = None

    # -- properties -------------------------------------------------------------------

    @property
    def config(self) -> DroidSimConfig:
        """Return the configuration."""
        return self._config

    @property
    def description(self) -> RobotDescription:
        """Return the arm description."""
        return self._description

    @property
    def scene(self) -> SceneSpec:
        """Return the scene inventory."""
        return self._spec

    @property
    def model(self):
        """Return the ``mujoco.MjModel`` (for scripted experts and tools; do not edit)."""
        return self._model

    @property
    def data(self):
        """Return the ``mujoco.MjData`` (for scripted experts and tools; do not edit)."""
        return self._data

    @property
    def index(self):
        """Return the scene's ids and addresses (:class:`ctrl_world_ros.sim.scene.SceneIndex`)."""
        return self._index

    @property
    def tracking(self):
        """Return the arm tracking parameters in use (:class:`TrackingParams`)."""
        return self._params

    @property
    def episode(self) -> TaskEpisode:
        """Return the current episode; raises RuntimeError before the first reset."""
        self._require_reset()
        return self._episode

    @property
    def task(self) -> Task:
        """Return the current episode's task."""
        self._require_reset()
        return self._task

    @property
    def episode_seed(self):
        """Return the seed of the current episode (an int, or (config.seed, n))."""
        return self._seed

    @property
    def step_count(self) -> int:
        """Return the number of control steps since the reset."""
        return self._steps

    @property
    def sim_time(self) -> float:
        """Return the simulated time since the reset, s (exactly step_count / 15)."""
        return self._steps / DROID_CONTROL_HZ

    # -- episode ----------------------------------------------------------------------

    def _require_reset(self) -> None:
        if self._episode is None:
            raise RuntimeError('call reset() before using the environment')

    def _get_task(self, name: str) -> Task:
        if name not in self._tasks:
            self._tasks[name] = make_task(name, self._spec)
        return self._tasks[name]

    def reset(self, task: Optional[str] = None, seed: Optional[int] = None) -> Observation:
        """Start an episode of ``task`` (default: config.task) from ``seed``.

        Raises:
            ValueError: unknown task or a negative / non-int seed.

        """
        name = check_task_name(self._config.task if task is None else task)
        if seed is None:
            self._seed = (self._config.seed, self._unseeded_resets)
            self._unseeded_resets += 1
        elif isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f'seed must be an int >= 0 or None, got {seed!r}')
        else:
            self._seed = int(seed)
        rng = np.random.default_rng(self._seed)
        self._task = self._get_task(name)
        self._episode = self._task.sample(rng)
        cameras = sample_exterior_poses(rng, self._config.cameras)
        noise = rng.uniform(-1.0, 1.0, ARM_DOF) * self._config.reset_joint_noise

        model, data, index = self._model, self._data, self._index
        mujoco.mj_resetData(model, data)
        q = np.clip(DROID_RESET_POSE + noise, self._description.position_lower,
                    self._description.position_upper)
        data.qpos[list(index.arm_qpos)] = q
        for dof in index.finger_dof:
            data.qpos[model.jnt_qposadr[model.dof_jntid[dof]]] = GRIPPER_FINGER_TRAVEL
        placements = {p.name: p for p in self._episode.placements}
        for slot, name in enumerate(sorted(index.object_qpos)):
            address = index.object_qpos[name]
            active = name in placements
            for geom in index.object_geoms[name]:
                model.geom_contype[geom] = self._contype[geom] if active else 0
                model.geom_conaffinity[geom] = self._conaffinity[geom] if active else 0
            model.body_gravcomp[index.object_bodies[name]] = 0.0 if active else 1.0
            if active:
                p = placements[name]
                data.qpos[address:address + 3] = (p.x, p.y, p.z + 1e-4)
                data.qpos[address + 3:address + 7] = _yaw_quat(p.yaw)
            else:
                # Parked under the table, out of view, without contacts or gravity.
                data.qpos[address:address + 3] = (0.1 + 0.1 * slot, 0.0, FLOOR_Z + 0.1)
                data.qpos[address + 3:address + 7] = (1.0, 0.0, 0.0, 0.0)
        center = self._episode.region_center
        data.mocap_pos[index.region_mocap] = (
            (center[0], center[1], 0.0) if center is not None else (0.5, 0.0, FLOOR_Z + 0.01))
        self._cameras.place_exterior(cameras)
        mujoco.mj_forward(model, data)
        self._controller.reset(data)
        # Let the objects settle onto the table with the arm held (not sim time).
        for _ in range(_SETTLE_SUBSTEPS):
            mujoco.mj_step1(model, data)
            data.ctrl[list(index.arm_actuators)] = data.qfrc_bias[list(index.arm_dof)]
            mujoco.mj_step2(model, data)
        data.qpos[list(index.arm_qpos)] = q
        data.qvel[list(index.arm_dof)] = 0.0
        data.time = 0.0
        mujoco.mj_forward(model, data)
        self._controller.reset(data)
        self._initial = {name: self._object_pose(name) for name in index.object_qpos}
        self._steps = 0
        return self.observe()

    def step(self, action) -> Observation:
        """Apply one DROID action [8] for one 15 Hz step; return the new observation.

        The 7 velocities are DROID-normalised (rescaled when max|v| > 1, clipped to
        [-1, 1]); the gripper position is clipped to [0, 1].

        Raises:
            ValueError: the action is not 8 finite numbers.
            RuntimeError: no reset yet.

        """
        self._require_reset()
        try:
            array = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f'action must be {ACTION_DIM} numbers, got {action!r}') from error
        if array.shape != (ACTION_DIM,):
            raise ValueError(f'action must have shape ({ACTION_DIM},) (7 joint velocities + '
                             f'gripper), got shape {array.shape}: {action!r}')
        if not np.all(np.isfinite(array)):
            raise ValueError(f'action holds NaN or Inf: {array.tolist()!r}')
        self._controller.step(self._data, array[:ARM_DOF], float(array[ARM_DOF]))
        self._steps += 1
        return self.observe()

    # -- state ------------------------------------------------------------------------

    def _object_pose(self, name: str) -> np.ndarray:
        address = self._index.object_qpos[name]
        return self._data.qpos[address:address + 7].copy()

    def joint_position(self) -> np.ndarray:
        """Measured arm joints [7], rad."""
        return self._data.qpos[list(self._index.arm_qpos)].copy()

    def joint_velocity(self) -> np.ndarray:
        """Measured arm joint velocities [7], rad/s."""
        return self._data.qvel[list(self._index.arm_dof)].copy()

    def gripper_position(self) -> float:
        """Measured gripper position, 0 open .. 1 closed."""
        return float(finger_to_gripper(self._data.qpos[self._index.finger_qpos]))

    def flange_pose(self) -> np.ndarray:
        """Flange pose [6] in the base frame: xyz m + scipy euler 'xyz' rad.

        Angles in [-pi, pi), as :class:`ctrl_world_ros.robot.kinematics.ForwardKinematics`.
        """
        body = self._index.flange_body
        euler = Rotation.from_matrix(self._data.xmat[body].reshape(3, 3)).as_euler('xyz')
        euler = np.remainder(euler + math.pi, 2 * math.pi) - math.pi
        return np.concatenate([self._data.xpos[body], euler])

    def tcp_position(self) -> np.ndarray:
        """Grasp point between the finger pads [3] in the base frame, m."""
        return self._data.site_xpos[self._index.tcp_site].copy()

    def held_objects(self) -> frozenset:
        """Names of the objects touching both fingers."""
        left, right = (set(g) for g in self._index.finger_geoms)
        owner = {geom: name for name, geoms in self._index.object_geoms.items()
                 for geom in geoms}
        touching: Dict[str, set] = {}
        for i in range(self._data.ncon):
            contact = self._data.contact[i]
            for finger, other in ((contact.geom1, contact.geom2),
                                  (contact.geom2, contact.geom1)):
                if other in owner and (finger in left or finger in right):
                    touching.setdefault(owner[other], set()).add(
                        'left' if finger in left else 'right')
        return frozenset(name for name, sides in touching.items() if len(sides) == 2)

    def state(self) -> SimState:
        """Snapshot of what the task checks need."""
        self._require_reset()
        return SimState(
            objects={name: self._object_pose(name) for name in self._index.object_qpos},
            initial=dict(self._initial), held=self.held_objects(),
            gripper_position=self.gripper_position(), tcp_position=self.tcp_position())

    def evaluate(self) -> TaskEvaluation:
        """Success and instruction-following checks of the current state."""
        return self.task.evaluate(self.episode, self.state())

    def success(self) -> bool:
        """Whether the current episode's instruction is fulfilled now."""
        return self.evaluate().success

    def instruction_followed(self) -> bool:
        """Whether the instructed object moved and no distractor did."""
        return self.evaluate().instruction_followed

    # -- cameras ----------------------------------------------------------------------

    def render(self) -> Dict[str, np.ndarray]:
        """Render the configured views: name -> RGB uint8 [H, W, 3]."""
        return self._cameras.render(self._data)

    def intrinsics(self, view: str) -> CameraIntrinsics:
        """Intrinsics of a view at the configured image size."""
        self._check_view(view)
        return self._cameras.intrinsics(view)

    def camera_pose(self, view: str) -> np.ndarray:
        """Optical-frame pose [4, 4] of a view in the robot base frame (now), m."""
        self._check_view(view)
        return self._cameras.pose(self._data, view)

    def calibration(self, views: Sequence[str] = EXTERIOR_VIEWS
                    ) -> Dict[str, CameraCalibration]:
        """Calibration (intrinsics + optical-frame pose now) of ``views``, as a rig has it."""
        result = {}
        for view in views:
            k = self.intrinsics(view)
            result[view] = CameraCalibration(width=k.width, height=k.height, fx=k.fx, fy=k.fy,
                                             cx=k.cx, cy=k.cy, pose=self.camera_pose(view))
        return result

    def rig_calibration(self) -> RigCalibration:
        """Return the calibration of every configured view as a rig has it (wrist: hand-eye).

        The wrist camera's pose is given in the flange frame (it rides on the flange), the
        exterior cameras' in the base frame; :class:`RigCalibration` puts them together.
        """
        body = self._index.flange_body
        flange = np.eye(4)
        flange[:3, :3] = self._data.xmat[body].reshape(3, 3)
        flange[:3, 3] = self._data.xpos[body]
        cameras, on_flange = [], []
        for view, calibration in self.calibration(self._config.views).items():
            attached = view == 'wrist'
            pose = np.linalg.inv(flange) @ calibration.pose if attached else calibration.pose
            cameras.append(CameraCalibration(calibration.width, calibration.height,
                                             calibration.fx, calibration.fy, calibration.cx,
                                             calibration.cy, pose))
            on_flange.append(attached)
        return RigCalibration(tuple(cameras), tuple(on_flange))

    def camera_info(self, view: str) -> dict:
        """``sensor_msgs/CameraInfo`` fields of a view (K, D, R, P, width, height, model)."""
        return self.intrinsics(view).camera_info()

    def _check_view(self, view: str) -> None:
        if view not in VIEWS:
            raise ValueError(f'unknown view {view!r} (choices: {VIEWS})')

    def observe(self) -> Observation:
        """Return the observation of the current state (rendered when config.render)."""
        self._require_reset()
        images = self.render() if self._config.render else {}
        return Observation(
            images={name: _readonly(image) for name, image in images.items()},
            joint_position=_readonly(self.joint_position()),
            joint_velocity=_readonly(self.joint_velocity()),
            gripper_position=self.gripper_position(),
            flange_pose=_readonly(self.flange_pose()),
            instruction=self._episode.instruction, sim_time=self.sim_time, step=self._steps)

    def close(self) -> None:
        """Release the renderer."""
        self._cameras.close()

    def __enter__(self) -> 'DroidSimEnv':
        return self

    def __exit__(self, *exc) -> None:
        self.close()
