r"""Fit the simulator's arm tracking (reference model) to real DROID recordings.

Protocol (the one used for the Ctrl-World adapter): every 5th step of an episode
starts a 15-step chunk; the model state is re-anchored to the recorded joints at the
chunk start, the recorded ``action.joint_velocity`` of the chunk is replayed, and the
15 predicted joint positions are compared with the recorded ones. The score is the
per-chunk joint mean absolute error (rad), averaged over chunks.

Anchors: ``history`` (default) also sets the joint velocity to the backward difference
of the recorded joints (rad/s; zero at the episode start) and the target in force to
the previous step's command; ``rest`` starts every chunk at rest (the joints are all
the state, as the adapter sees it).

Fitting: the model is decoupled per joint, so each joint's stiffness, damping and
friction are fitted separately (Powell, bounded, log-parameters) minimising the
per-chunk MAE; the command delay is chosen from a grid. The gripper speed is the median
speed of the recorded gripper while it is far from its command.

CLI::

    python -m ctrl_world_ros.sim.calibration --episodes TRAIN/*.json \\
        --val-episodes VAL/*.json --out tracking_calibration.json
"""

import argparse
from dataclasses import dataclass
import json
import math
from pathlib import Path
import shlex
import sys
from typing import Dict, List, Optional, Sequence, Tuple, Union

import mujoco
import numpy as np
from scipy.optimize import minimize

from ctrl_world_ros.data.droid_annotation import DroidEpisode, load_droid_episode
from ctrl_world_ros.robot.actions import MAX_JOINT_DELTA_RAD, normalize_joint_velocity
from ctrl_world_ros.robot.arm_tracking import (
    CALIBRATION_FORMAT, rollout_reference, simulate_reference, TrackingParams)
from ctrl_world_ros.robot.description import DROID_CONTROL_HZ, RobotDescription
from ctrl_world_ros.sim.controller import ArmController
from ctrl_world_ros.sim.scene import compile_scene
from ctrl_world_ros.sim.vocabulary import FLOOR_Z, SceneSpec

ANCHORS = ('history', 'rest')
"""Chunk re-anchoring modes (see the module docstring)."""

CHUNK_STEPS = 15
"""Control steps per chunk."""

CHUNK_STRIDE = 5
"""Steps between chunk starts."""

_BOUNDS = ((math.log(1.0), math.log(2000.0)),    # stiffness, 1/s^2
           (math.log(0.1), math.log(200.0)),     # damping, 1/s
           (math.log(1e-4), math.log(50.0)))     # friction, rad/s^2
_STARTS = ((50.0, 8.0, 0.5), (150.0, 25.0, 2.0))

PathLike = Union[str, Path]


@dataclass(frozen=True)
class ChunkSet:
    """Chunks cut from recorded episodes (C chunks of N steps).

    Attributes:
        q0: [C, 7] recorded joints at the chunk starts, rad.
        qd0: [C, 7] joint velocities at the chunk starts (per the anchor), rad/s.
        target0: [C, 7] target in force before the first command, rad.
        velocities: [C, N, 7] recorded commands, DROID-normalised.
        future: [C, N, 7] recorded joints after each command, rad.
        anchor: the anchor mode used.

    """

    q0: np.ndarray
    qd0: np.ndarray
    target0: np.ndarray
    velocities: np.ndarray
    future: np.ndarray
    anchor: str

    @property
    def num_chunks(self) -> int:
        """Return the number of chunks C."""
        return int(self.q0.shape[0])


def make_chunks(episodes: Sequence[DroidEpisode], lower: np.ndarray, upper: np.ndarray,
                anchor: str = 'history', chunk_steps: int = CHUNK_STEPS,
                stride: int = CHUNK_STRIDE) -> ChunkSet:
    """Cut every ``stride``-th step's ``chunk_steps``-step chunk out of the episodes.

    Raises:
        ValueError: unknown anchor, or no episode is long enough for one chunk.

    """
    if anchor not in ANCHORS:
        raise ValueError(f'anchor must be one of {ANCHORS}, got {anchor!r}')
    parts: Dict[str, List[np.ndarray]] = {k: [] for k in ('q0', 'qd0', 't0', 'v', 'y')}
    for episode in episodes:
        q = episode.joint_position
        v = normalize_joint_velocity(episode.joint_velocity)
        for start in range(0, episode.num_steps - chunk_steps, stride):
            parts['q0'].append(q[start])
            parts['v'].append(v[start:start + chunk_steps])
            parts['y'].append(q[start + 1:start + chunk_steps + 1])
            if anchor == 'rest' or start == 0:
                parts['qd0'].append(np.zeros_like(q[start]))
                parts['t0'].append(q[start])
            else:
                parts['qd0'].append((q[start] - q[start - 1]) * DROID_CONTROL_HZ)
                parts['t0'].append(np.clip(q[start - 1] + MAX_JOINT_DELTA_RAD * v[start - 1],
                                           lower, upper))
    if not parts['q0']:
        raise ValueError(f'no episode has more than {chunk_steps} steps')
    return ChunkSet(q0=np.array(parts['q0']), qd0=np.array(parts['qd0']),
                    target0=np.array(parts['t0']), velocities=np.array(parts['v']),
                    future=np.array(parts['y']), anchor=anchor)


def chunk_mae(prediction: np.ndarray, chunks: ChunkSet) -> float:
    """Per-chunk joint MAE (rad) of a [C, N, 7] prediction, averaged over chunks."""
    return float(np.mean(np.abs(prediction - chunks.future)))


def naive_prediction(chunks: ChunkSet) -> np.ndarray:
    """Return the naive integration baseline [C, N, 7]: q0 + 0.2 * cumulative commands, rad."""
    return chunks.q0[:, None] + MAX_JOINT_DELTA_RAD * np.cumsum(chunks.velocities, axis=1)


def hold_prediction(chunks: ChunkSet) -> np.ndarray:
    """Return the hold-still baseline [C, N, 7]: the start joints repeated, rad."""
    return np.repeat(chunks.q0[:, None], chunks.velocities.shape[1], axis=1)


def model_prediction(params: TrackingParams, chunks: ChunkSet, substeps: int,
                     lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Return the reference model's prediction [C, N, 7], rad."""
    return simulate_reference(chunks.q0, chunks.qd0, chunks.target0, chunks.velocities,
                              params, substeps, lower, upper)


def simulator_prediction(params: TrackingParams, chunks: ChunkSet, substeps: int = 32,
                         robot_model: str = 'panda',
                         max_chunks: Optional[int] = None) -> np.ndarray:
    """Replay chunks in the MuJoCo simulator itself; return its prediction [C, N, 7], rad.

    Each chunk starts from its anchor state (joints, velocities); the table does not
    collide (the recordings reach below the simulated table), objects are parked. In
    free space this equals :func:`model_prediction` to ~1e-5 rad: the check that the
    simulated arm is the calibrated model. ``max_chunks`` limits the replay (tests).
    """
    description = RobotDescription(robot_model)
    model, index = compile_scene(SceneSpec(description=description, physics_substeps=substeps))
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, 'table')
    model.geom_contype[table] = 0
    model.geom_conaffinity[table] = 0
    data = mujoco.MjData(model)
    controller = ArmController(model, index, description, params, substeps)
    arm_qpos, arm_dof = list(index.arm_qpos), list(index.arm_dof)
    count = chunks.num_chunks if max_chunks is None else min(max_chunks, chunks.num_chunks)
    out = np.empty((count,) + chunks.velocities.shape[1:])
    for chunk in range(count):
        mujoco.mj_resetData(model, data)
        for slot, address in enumerate(index.object_qpos.values()):
            data.qpos[address:address + 3] = (0.1 * slot, 0.0, FLOOR_Z + 0.05)
            data.qpos[address + 3:address + 7] = (1.0, 0.0, 0.0, 0.0)
        data.qpos[arm_qpos] = chunks.q0[chunk]
        data.qvel[arm_dof] = chunks.qd0[chunk]
        mujoco.mj_forward(model, data)
        controller.reset(data)
        for step, command in enumerate(chunks.velocities[chunk]):
            controller.step(data, command, 0.0)
            out[chunk, step] = data.qpos[arm_qpos]
    return out


def _fit_joint(chunks: ChunkSet, joint: int, substeps: int, delay: int, lower: float,
               upper: float, max_iterations: int) -> Tuple[np.ndarray, float]:
    q0 = chunks.q0[:, joint:joint + 1]
    qd0 = chunks.qd0[:, joint:joint + 1]
    t0 = chunks.target0[:, joint:joint + 1]
    v = chunks.velocities[:, :, joint:joint + 1]
    y = chunks.future[:, :, joint:joint + 1]
    dt = 1.0 / (DROID_CONTROL_HZ * substeps)

    def loss(x: np.ndarray) -> float:
        kp, kd, fc = np.exp(x)
        if kd * dt >= 1.0 or kp * dt ** 2 >= 2.0 - kd * dt:
            return 1e3
        prediction = rollout_reference(q0, qd0, t0, v, kp, kd, fc, substeps, delay,
                                       lower, upper)
        return float(np.mean(np.abs(prediction - y)))

    best = None
    for start in _STARTS:
        result = minimize(loss, np.log(start), method='Powell', bounds=_BOUNDS,
                          options={'maxfev': max_iterations, 'xtol': 1e-3, 'ftol': 1e-7})
        if best is None or result.fun < best.fun:
            best = result
    return np.exp(best.x), float(best.fun)


def fit_tracking_params(chunks: ChunkSet, lower: np.ndarray, upper: np.ndarray,
                        substeps: int = 32, delays: Sequence[float] = (0.0,),
                        gripper_speed: float = 1.1,
                        max_iterations: int = 1500) -> Tuple[TrackingParams, float]:
    """Fit the per-joint reference model to chunks; return (params, train MAE in rad).

    ``delays`` is the grid of command delays (fractions of a step) to try.
    """
    best: Optional[Tuple[TrackingParams, float]] = None
    for delay in delays:
        probe = TrackingParams((1.0,) * 7, (1.0,) * 7, (0.0,) * 7, command_delay=delay)
        delay_substep = probe.delay_substep(substeps)
        fitted = [_fit_joint(chunks, j, substeps, delay_substep, lower[j], upper[j],
                             max_iterations) for j in range(chunks.q0.shape[1])]
        gains = np.array([f[0] for f in fitted])
        params = TrackingParams(stiffness=tuple(gains[:, 0]), damping=tuple(gains[:, 1]),
                                friction=tuple(gains[:, 2]), command_delay=float(delay),
                                gripper_speed=gripper_speed)
        mae = float(np.mean([f[1] for f in fitted]))
        if best is None or mae < best[1]:
            best = (params, mae)
    return best


def estimate_gripper_speed(episodes: Sequence[DroidEpisode], far: float = 0.2,
                           moving: float = 0.3) -> float:
    """Median recorded gripper speed (DROID units per s) while far from its command.

    A step counts when the command two steps earlier was more than ``far`` away from
    the measured position and the gripper moved towards it faster than ``moving`` per s
    (it then runs at its speed limit; slower steps are stalls on an object).
    """
    speeds = []
    for episode in episodes:
        g = episode.gripper_position
        command = episode.gripper_action
        for k in range(2, episode.num_steps - 1):
            error = command[k - 2] - g[k]
            step = g[k + 1] - g[k]
            speed = abs(step) * DROID_CONTROL_HZ
            if abs(error) > far and step * error > 0 and speed > moving:
                speeds.append(speed)
    if not speeds:
        return 1.1
    return float(np.median(speeds))


def evaluate(params: TrackingParams, episodes: Sequence[DroidEpisode], substeps: int = 32,
             robot_model: str = 'panda',
             simulator: bool = False) -> Dict[str, Dict[str, float]]:
    """Per-chunk joint MAE (rad) of the model and the baselines, per anchor.

    With ``simulator`` the chunks are also replayed in MuJoCo (slower).

    Returns:
        {anchor: {'model', 'naive', 'hold', 'chunks'} (+ 'simulator')}.

    """
    description = RobotDescription(robot_model)
    lower, upper = description.position_lower, description.position_upper
    results = {}
    for anchor in ANCHORS:
        chunks = make_chunks(episodes, lower, upper, anchor=anchor)
        results[anchor] = {
            'model': chunk_mae(model_prediction(params, chunks, substeps, lower, upper),
                               chunks),
            'naive': chunk_mae(naive_prediction(chunks), chunks),
            'hold': chunk_mae(hold_prediction(chunks), chunks),
            'chunks': chunks.num_chunks,
        }
        if simulator:
            results[anchor]['simulator'] = chunk_mae(
                simulator_prediction(params, chunks, substeps, robot_model), chunks)
    return results


def fit_tracking_calibration(episode_paths: Sequence[PathLike],
                             val_paths: Sequence[PathLike] = (), substeps: int = 32,
                             delays: Sequence[float] = (0.0,), anchor: str = 'history',
                             robot_model: str = 'panda', max_iterations: int = 1500,
                             simulator_check: bool = False) -> dict:
    """Fit the tracking calibration to DROID episodes; return the JSON-ready calibration.

    Args:
        episode_paths: training annotation files (droid_subset layout).
        val_paths: held-out annotation files, only evaluated.
        substeps: physics steps per control step of the reference model.
        delays: grid of command delays (fractions of a step) to choose from.
        anchor: chunk re-anchoring of the fit ('history' or 'rest').
        robot_model: whose joint limits clip the targets ('panda' for DROID data).
        max_iterations: Powell function evaluations per joint and start.
        simulator_check: also replay the chunks in the MuJoCo simulator.

    Returns:
        {'format', 'params', 'fit': {protocol, data, train and val metrics}}.

    """
    train = [load_droid_episode(p) for p in episode_paths]
    val = [load_droid_episode(p) for p in val_paths]
    description = RobotDescription(robot_model)
    lower, upper = description.position_lower, description.position_upper
    chunks = make_chunks(train, lower, upper, anchor=anchor)
    params, _ = fit_tracking_params(chunks, lower, upper, substeps=substeps, delays=delays,
                                    gripper_speed=estimate_gripper_speed(train),
                                    max_iterations=max_iterations)
    fit = {
        'protocol': {'chunk_steps': CHUNK_STEPS, 'stride': CHUNK_STRIDE,
                     'fit_anchor': anchor, 'substeps': substeps,
                     'delay_grid': [float(d) for d in delays], 'robot_model': robot_model,
                     'metric': 'per-chunk joint MAE, rad'},
        'data': ('DROID (Khazatsky et al. 2024, CC BY 4.0), annotation files as extracted '
                 'by the public Ctrl-World release (droid_subset)'),
        'train_episodes': [Path(p).name for p in episode_paths],
        'val_episodes': [Path(p).name for p in val_paths],
        'train': evaluate(params, train, substeps, robot_model, simulator_check),
    }
    if val:
        fit['val'] = evaluate(params, val, substeps, robot_model, simulator_check)
    return {'format': CALIBRATION_FORMAT, 'params': params.to_dict(), 'fit': fit}


def _round_floats(value, digits: int = 6):
    if isinstance(value, float):
        return round(value, digits)
    if isinstance(value, dict):
        return {k: _round_floats(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [_round_floats(v, digits) for v in value]
    return value


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Command line: fit, print the metrics, write the calibration JSON."""
    parser = argparse.ArgumentParser(
        prog='python -m ctrl_world_ros.sim.calibration',
        description='Fit the simulator arm tracking to DROID episodes.')
    parser.add_argument('--episodes', nargs='+', required=True,
                        help='training annotation JSON files (droid_subset layout)')
    parser.add_argument('--val-episodes', nargs='*', default=[],
                        help='held-out annotation JSON files (evaluated only)')
    parser.add_argument('--out', required=True, help='calibration JSON to write')
    parser.add_argument('--substeps', type=int, default=32)
    parser.add_argument('--delays', type=float, nargs='+', default=[0.0])
    parser.add_argument('--anchor', choices=ANCHORS, default='history')
    parser.add_argument('--robot-model', default='panda')
    parser.add_argument('--max-iterations', type=int, default=1500)
    parser.add_argument('--simulator-check', action='store_true',
                        help='also replay every chunk in the MuJoCo simulator')
    args = parser.parse_args(argv)
    calibration = fit_tracking_calibration(
        sorted(args.episodes), sorted(args.val_episodes), substeps=args.substeps,
        delays=args.delays, anchor=args.anchor, robot_model=args.robot_model,
        max_iterations=args.max_iterations, simulator_check=args.simulator_check)
    arguments = argv if argv is not None else sys.argv[1:]
    # Absolute paths are reduced to their file names (no machine paths in the record).
    names = [Path(a).name if Path(a).is_absolute() else a for a in arguments]
    calibration['fit']['command'] = ' '.join(
        ['python -m ctrl_world_ros.sim.calibration'] + [shlex.quote(a) for a in names])
    calibration = _round_floats(calibration)
    Path(args.out).write_text(json.dumps(calibration, indent=2) + '\n', encoding='utf-8')
    print(json.dumps(calibration['fit'], indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
