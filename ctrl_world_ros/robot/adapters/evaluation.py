"""Scoring adapters on DROID episodes: joint and flange-position errors over chunks.

Chunks are 15 steps long and start at every 5th step s with s + 15 <= T - 1
(``q0 = q[s]``, ``v[s:s+15]``, targets ``q[s+1:s+16]``). ``joint_mae_rad`` is the mean
absolute joint error over all chunks, steps and joints; ``ee_position_mae_m`` the
mean Euclidean error of the flange position (forward kinematics of predicted and
measured joints). With ``history_steps`` > 0 every adapter is also given what came
before each chunk (up to that many steps, :func:`chunk_histories`); adapters that do
not use a history score the same either way.

Closed loop (:func:`score_closed_loop`, ``adapter eval --closed-loop``): an adapter is
rolled over a whole episode as the imagination engine runs it, chunk after chunk of 15
commands (starts 0, 15, 30, ... with s + 15 <= T - 1) from the episode's first joints,
each chunk starting at the previous chunk's last predicted joints and given, through
the engine's :class:`~ctrl_world_ros.robot.adapters.base.HistoryBuffer`, the adapter's
own previous commands and predictions as its history (P = its ``history_steps``, fewer
at the start), predictions clipped to the joint limits as the engine does.
``joint_mae_rad`` is then the mean absolute joint error over the episode's predicted
steps (the mean of the per-chunk MAEs, ``chunk_joint_mae_rad``), ``final_joint_error_rad``
the mean absolute joint error at its last predicted step (the drift at the end).
"""

from dataclasses import asdict, dataclass
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ctrl_world_ros.robot.adapters.base import CHUNK_STEPS, HistoryBuffer, JointVelocityAdapter
from ctrl_world_ros.robot.adapters.chunks import chunk_histories, ChunkSet, extract_chunks
from ctrl_world_ros.robot.episode import RecordedEpisode
from ctrl_world_ros.robot.kinematics import ForwardKinematics


@dataclass(frozen=True)
class AdapterScore:
    """Errors of one adapter over a set of chunks.

    Attributes:
        joint_mae_rad: mean absolute joint error, rad.
        ee_position_mae_m: mean Euclidean flange-position error, m.

    """

    joint_mae_rad: float
    ee_position_mae_m: float


@dataclass(frozen=True)
class FkConsistency:
    """How well forward kinematics of the measured joints matches the recorded pose.

    Attributes:
        max_position_error_m: largest flange-position difference, m.
        max_rotation_error_rad: largest geodesic angle between the orientations, rad.

    """

    max_position_error_m: float
    max_rotation_error_rad: float


def predict_chunks(adapter: JointVelocityAdapter, chunks: ChunkSet,
                   episodes: Optional[Sequence[RecordedEpisode]] = None,
                   history_steps: int = 0) -> np.ndarray:
    """Return ``adapter``'s positions [M, N, 7], rad, for ``chunks``.

    With ``history_steps`` > 0 each chunk's prediction is also given up to that many
    steps of what came before it in its episode (``episodes``, the list the chunks
    were cut from; :func:`chunk_histories`).

    Raises:
        ValueError: ``history_steps`` > 0 without ``episodes``.

    """
    if history_steps == 0:
        return adapter.predict(chunks.q0, chunks.velocities)
    if episodes is None:
        raise ValueError('a history needs the episodes the chunks were cut from')
    predicted = np.empty(chunks.targets.shape)
    for indices, history in chunk_histories(episodes, chunks, history_steps):
        predicted[indices] = adapter.predict(chunks.q0[indices], chunks.velocities[indices],
                                             history)
    return predicted


def joint_mae(adapter: JointVelocityAdapter, chunks: ChunkSet,
              episodes: Optional[Sequence[RecordedEpisode]] = None,
              history_steps: int = 0) -> float:
    """Mean absolute joint error, rad, of ``adapter`` over ``chunks``.

    ``episodes`` and ``history_steps``: as :func:`predict_chunks`.

    Raises:
        ValueError: ``chunks`` is empty.

    """
    if len(chunks) == 0:
        raise ValueError('no chunk to evaluate on')
    predicted = predict_chunks(adapter, chunks, episodes, history_steps)
    return float(np.mean(np.abs(predicted - chunks.targets)))


def score_adapter(adapter: JointVelocityAdapter, chunks: ChunkSet,
                  fk: Optional[ForwardKinematics] = None,
                  episodes: Optional[Sequence[RecordedEpisode]] = None,
                  history_steps: int = 0) -> AdapterScore:
    """Joint and flange-position errors of ``adapter`` over ``chunks``.

    ``episodes`` and ``history_steps``: as :func:`predict_chunks`.

    Raises:
        ValueError: ``chunks`` is empty.

    """
    if len(chunks) == 0:
        raise ValueError('no chunk to evaluate on')
    fk = fk or ForwardKinematics()
    predicted = predict_chunks(adapter, chunks, episodes, history_steps)
    joint = float(np.mean(np.abs(predicted - chunks.targets)))
    ee_predicted = fk.flange_pose_numpy(predicted)[..., :3]
    ee_measured = fk.flange_pose_numpy(chunks.targets)[..., :3]
    ee = float(np.mean(np.linalg.norm(ee_predicted - ee_measured, axis=-1)))
    return AdapterScore(joint_mae_rad=joint, ee_position_mae_m=ee)


@dataclass(frozen=True)
class ClosedLoopScore:
    """Errors of one adapter rolled closed loop over one episode (module doc).

    Attributes:
        joint_mae_rad: mean absolute joint error over every predicted step, rad.
        ee_position_mae_m: mean Euclidean flange-position error over those steps, m.
        final_joint_error_rad: mean absolute joint error at the last predicted step.
        final_ee_error_m: flange-position error at the last predicted step, m.
        chunk_joint_mae_rad: the joint MAE of each chunk, in order.

    """

    joint_mae_rad: float
    ee_position_mae_m: float
    final_joint_error_rad: float
    final_ee_error_m: float
    chunk_joint_mae_rad: List[float]


def closed_loop_chunks(episode: RecordedEpisode, horizon: int = CHUNK_STEPS) -> int:
    """Return how many back-to-back chunks of ``horizon`` steps the episode holds."""
    return max(0, (len(episode.joint_position) - 1) // horizon)


def roll_closed_loop(adapter: JointVelocityAdapter, episode: RecordedEpisode,
                     fk: Optional[ForwardKinematics] = None,
                     horizon: int = CHUNK_STEPS) -> np.ndarray:
    """Return the positions [K * horizon, 7], rad, of ``adapter`` rolled closed loop.

    Raises:
        ValueError: an episode too short for one chunk.

    """
    fk = fk or ForwardKinematics()
    chunks = closed_loop_chunks(episode, horizon)
    if chunks == 0:
        raise ValueError(f'episode {episode.path} is too short for one {horizon}-step chunk')
    lower = fk.description.position_lower
    upper = fk.description.position_upper
    buffer = HistoryBuffer(adapter.history_steps)
    q = np.asarray(episode.joint_position[0], dtype=np.float64)
    buffer.reset(q)
    out = []
    for index in range(chunks):
        velocities = episode.joint_velocity[index * horizon:(index + 1) * horizon]
        positions = np.clip(adapter.predict(q, velocities, buffer.history()), lower, upper)
        buffer.record(velocities, positions)
        out.append(positions)
        q = positions[-1]
    return np.concatenate(out)


def score_closed_loop(adapter: JointVelocityAdapter, episode: RecordedEpisode,
                      fk: Optional[ForwardKinematics] = None,
                      horizon: int = CHUNK_STEPS) -> ClosedLoopScore:
    """Roll ``adapter`` closed loop over ``episode`` and score it (module doc)."""
    fk = fk or ForwardKinematics()
    predicted = roll_closed_loop(adapter, episode, fk, horizon)
    measured = np.asarray(episode.joint_position[1:len(predicted) + 1], dtype=np.float64)
    error = np.abs(predicted - measured)
    ee = np.linalg.norm(fk.flange_pose_numpy(predicted)[:, :3]
                        - fk.flange_pose_numpy(measured)[:, :3], axis=-1)
    return ClosedLoopScore(
        joint_mae_rad=float(error.mean()), ee_position_mae_m=float(ee.mean()),
        final_joint_error_rad=float(error[-1].mean()), final_ee_error_m=float(ee[-1]),
        chunk_joint_mae_rad=[float(x) for x in error.reshape(-1, horizon * error.shape[1])
                             .mean(axis=1)])


def fk_consistency(episodes: Sequence[RecordedEpisode],
                   fk: Optional[ForwardKinematics] = None) -> FkConsistency:
    """Compare FK of the measured joints with the recorded ``cartesian_position``.

    All steps of all episodes; rotations compared as the geodesic angle of
    ``R_fk^T R_recorded`` (recorded euler angles in scipy's 'xyz' convention).
    """
    fk = fk or ForwardKinematics()
    position, rotation = 0.0, 0.0
    for episode in episodes:
        matrix = fk.flange_matrix(episode.joint_position).detach().cpu().numpy()
        recorded = episode.cartesian_position
        position = max(position, float(np.max(np.linalg.norm(
            matrix[:, :3, 3] - recorded[:, :3], axis=-1))))
        relative = Rotation.from_matrix(matrix[:, :3, :3]).inv() * \
            Rotation.from_euler('xyz', recorded[:, 3:])
        rotation = max(rotation, float(np.max(relative.magnitude())))
    return FkConsistency(max_position_error_m=position, max_rotation_error_rad=rotation)


def evaluate_closed_loop(episodes: Sequence[RecordedEpisode],
                         adapters: Mapping[str, JointVelocityAdapter],
                         fk: Optional[ForwardKinematics] = None) -> Dict[str, object]:
    """Build the report of ``ctrl-world adapter eval --closed-loop`` (module doc).

    Returns:
        ``{'closed_loop': True, 'episodes': [{'episode_id', 'path', 'chunks',
        'adapters': {name: ClosedLoopScore fields}}, ...], 'mean': {name: {metric:
        mean over episodes}}}`` (the scalar metrics; each episode weighs the same).

    Raises:
        ValueError: no episode, or one too short for a chunk.

    """
    if not episodes:
        raise ValueError('no episode to evaluate on')
    fk = fk or ForwardKinematics()
    rows = [{'episode_id': str(e.episode_id), 'path': str(e.path),
             'chunks': closed_loop_chunks(e),
             'adapters': {name: asdict(score_closed_loop(adapter, e, fk))
                          for name, adapter in adapters.items()}} for e in episodes]
    return {'closed_loop': True, 'episodes': rows,
            'mean': mean_closed_loop([row['adapters'] for row in rows])}


CLOSED_LOOP_METRICS = ('joint_mae_rad', 'ee_position_mae_m', 'final_joint_error_rad',
                       'final_ee_error_m')
"""The scalar metrics of :class:`ClosedLoopScore`."""


def mean_closed_loop(scores: Sequence[Mapping[str, Mapping[str, object]]]
                     ) -> Dict[str, Dict[str, float]]:
    """Return, per adapter, each scalar closed-loop metric's mean over episodes."""
    return {name: {metric: float(np.mean([row[name][metric] for row in scores]))
                   for metric in CLOSED_LOOP_METRICS} for name in scores[0]}


def evaluate_adapters(episodes: Sequence[RecordedEpisode],
                      adapters: Mapping[str, JointVelocityAdapter],
                      fk: Optional[ForwardKinematics] = None,
                      history_steps: int = 0) -> Dict[str, object]:
    """Build the report of ``ctrl-world adapter eval``: FK check and adapter scores.

    ``history_steps``: as :func:`predict_chunks` (0: no history).

    Returns:
        ``{'fk': {...}, 'adapters': {name: {'joint_mae_rad', 'ee_position_mae_m'}},
        'episodes': N, 'chunks': M}`` (plain floats and ints, JSON-ready).

    Raises:
        ValueError: no episode, or no 15-step chunk in the episodes.

    """
    if not episodes:
        raise ValueError('no episode to evaluate on')
    fk = fk or ForwardKinematics()
    chunks = extract_chunks(episodes)
    if len(chunks) == 0:
        raise ValueError('the episodes are too short for a 15-step chunk')
    return {
        'fk': asdict(fk_consistency(episodes, fk)),
        'adapters': {name: asdict(score_adapter(adapter, chunks, fk, episodes, history_steps))
                     for name, adapter in adapters.items()},
        'episodes': len(episodes),
        'chunks': len(chunks),
    }
