"""Command chunks cut from DROID episodes: the samples adapters are fit and scored on.

A chunk starting at step s of an episode with joints q [T, 7] and velocities v [T, 7]
is ``q0 = q[s]``, ``velocities = v[s:s+N]``, ``targets = q[s+1:s+N+1]`` (N = 15), for
every start s with s + N <= T - 1.
"""

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ctrl_world_ros.robot.actions import ARM_DOF
from ctrl_world_ros.robot.adapters.base import AdapterHistory, CHUNK_STEPS
from ctrl_world_ros.robot.episode import RecordedEpisode

EVAL_STRIDE = 5
"""Start-step stride of the evaluation chunks (every 5th step, as Ctrl-World)."""


@dataclass(frozen=True)
class ChunkSet:
    """M chunks of N steps.

    Attributes:
        q0: [M, 7] joint positions at each chunk start, rad.
        velocities: [M, N, 7] DROID-normalised commands.
        targets: [M, N, 7] measured joints one step after each command, rad.
        episode: [M] index of each chunk's episode in the list it was cut from.
        start: [M] start step s of each chunk.

    """

    q0: np.ndarray
    velocities: np.ndarray
    targets: np.ndarray
    episode: np.ndarray
    start: np.ndarray

    def __post_init__(self) -> None:
        """Check that the arrays agree in shape."""
        count = self.q0.shape[0]
        shapes = [a.shape[0] for a in (self.velocities, self.targets, self.episode,
                                       self.start)]
        if any(n != count for n in shapes) or self.velocities.shape != self.targets.shape:
            raise ValueError(f'chunk arrays disagree: q0 {self.q0.shape}, velocities '
                             f'{self.velocities.shape}, targets {self.targets.shape}')

    def __len__(self) -> int:
        """Return the number of chunks M."""
        return int(self.q0.shape[0])

    @property
    def horizon(self) -> int:
        """Return the steps per chunk N."""
        return int(self.velocities.shape[1])

    def mirrored(self) -> 'ChunkSet':
        """Return the chunks reflected through the arm's vertical symmetry plane.

        Negating joints 1, 3, 5 and 7 (0-based 0, 2, 4, 6) in positions, commands and
        targets mirrors a Panda/FR3 configuration about the base x-z plane; kinematics
        and gravity are symmetric under it (joint limits only approximately).
        """
        sign = MIRROR_SIGN
        return ChunkSet(self.q0 * sign, self.velocities * sign, self.targets * sign,
                        self.episode.copy(), self.start.copy())


MIRROR_SIGN = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
"""Per-joint signs of the mirror symmetry used by :meth:`ChunkSet.mirrored`."""


def concatenate_chunks(sets: Sequence[ChunkSet]) -> ChunkSet:
    """Join chunk sets of equal horizon into one."""
    if not sets:
        raise ValueError('no chunk sets to concatenate')
    return ChunkSet(*(np.concatenate([getattr(s, f) for s in sets])
                      for f in ('q0', 'velocities', 'targets', 'episode', 'start')))


def extract_chunks(episodes: Sequence[RecordedEpisode], stride: int = EVAL_STRIDE,
                   horizon: int = CHUNK_STEPS,
                   ranges: Optional[Sequence[Tuple[int, int]]] = None) -> ChunkSet:
    """Cut chunks from episodes (see module doc).

    Args:
        episodes: DROID episodes.
        stride: start-step stride (5 for evaluation, 1 to train on every start).
        horizon: steps per chunk N.
        ranges: optional (first, stop) step range per episode: chunks use only steps
            first .. stop - 1 (their starts s >= first, and s + N <= stop - 1).

    Raises:
        ValueError: a non-positive stride or horizon, or ranges of the wrong length.

    """
    if stride < 1 or horizon < 1:
        raise ValueError(f'stride and horizon must be >= 1, got {stride} and {horizon}')
    if ranges is not None and len(ranges) != len(episodes):
        raise ValueError(f'{len(ranges)} step ranges for {len(episodes)} episodes')
    q0, vel, tgt, epi, first_steps = [], [], [], [], []
    for index, episode in enumerate(episodes):
        q, v = episode.joint_position, episode.joint_velocity
        first, stop = (0, len(q)) if ranges is None else ranges[index]
        stop = min(stop, len(q))
        for s in range(max(first, 0), stop - horizon, stride):
            q0.append(q[s])
            vel.append(v[s:s + horizon])
            tgt.append(q[s + 1:s + horizon + 1])
            epi.append(index)
            first_steps.append(s)
    if not q0:
        empty = np.zeros((0, horizon, ARM_DOF))
        return ChunkSet(np.zeros((0, ARM_DOF)), empty, empty.copy(),
                        np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    return ChunkSet(np.array(q0), np.array(vel), np.array(tgt),
                    np.array(epi, dtype=np.int64), np.array(first_steps, dtype=np.int64))


def holdout_split(episodes: Sequence[RecordedEpisode], fraction: float,
                  train_stride: int = 1,
                  horizon: int = CHUNK_STEPS) -> Tuple[ChunkSet, ChunkSet]:
    """Split each episode in time: fit chunks from its head, held-out from its tail.

    The last ``fraction`` of each episode's steps gives the held-out chunks (starts
    every 5th step, as in evaluation); the steps before it give the fit chunks
    (every ``train_stride``-th start). No step is in both.

    Raises:
        ValueError: ``fraction`` outside (0, 1).

    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f'holdout fraction must be in (0, 1), got {fraction!r}')
    cuts = [int(round(e.num_steps * (1.0 - fraction))) for e in episodes]
    head = extract_chunks(episodes, train_stride, horizon, [(0, c) for c in cuts])
    tail = extract_chunks(episodes, EVAL_STRIDE, horizon,
                          [(c, e.num_steps) for c, e in zip(cuts, episodes)])
    return head, tail


def chunk_histories(episodes: Sequence[RecordedEpisode], chunks: ChunkSet, steps: int
                    ) -> List[Tuple[np.ndarray, Optional[AdapterHistory]]]:
    """Return what came before each chunk, grouped by how many steps of it there are.

    A chunk starting at step s of its episode (``chunks.episode`` indexes
    ``episodes``) gets the last ``P = min(s, steps)`` steps: commands ``v[s-P:s]``
    and joints ``q[s-P:s+1]`` (the last is its q0).

    Returns:
        (chunk indices [m], history batched [m, P, 7] / [m, P + 1, 7], or None for
        the chunks with P = 0) per distinct P, every chunk in exactly one group.

    Raises:
        ValueError: ``steps`` < 0, or chunks that do not match the episodes.

    """
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f'history steps must be an int >= 0, got {steps!r}')
    available = np.minimum(chunks.start, steps)
    groups: List[Tuple[np.ndarray, Optional[AdapterHistory]]] = []
    for count in np.unique(available):
        indices = np.flatnonzero(available == count)
        if count == 0:
            groups.append((indices, None))
            continue
        velocities, positions = [], []
        for index in indices:
            episode = episodes[int(chunks.episode[index])]
            start = int(chunks.start[index])
            q = episode.joint_position
            if not np.array_equal(q[start], chunks.q0[index]):
                raise ValueError(f'chunk {index} does not start at step {start} of episode '
                                 f'{int(chunks.episode[index])}')
            velocities.append(episode.joint_velocity[start - count:start])
            positions.append(q[start - count:start + 1])
        groups.append((indices, AdapterHistory(np.array(velocities), np.array(positions))))
    return groups
