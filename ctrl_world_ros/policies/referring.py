"""Referring expressions: which block an instruction means when its colour does not say.

From images and calibration only (so that a policy and the image judge resolve imagined
episodes alike), :func:`locate_target` turns a :class:`ParsedInstruction` with a
``relation`` and an observation into the block it means:

- 'left' / 'right': of all the blocks seen (every block colour of the scene), the one
  whose position has the largest / smallest base-frame y (the robot's left: x forward,
  z up);
- 'larger' / 'smaller': of the blocks of the instruction's colour, the one with the
  larger / smaller apparent size (:func:`apparent_sizes`).

Both need two or more blocks among the candidates. :func:`match_blocks` tracks blocks
from one frame to a later one (the assignment that leaves the most blocks in place, then
the least total displacement), e.g. the larger red block from the first frame of an
episode to its final frame.

Units: metres in the robot base frame; images RGB uint8 [H, W, 3].
"""

from dataclasses import dataclass
import itertools
import math
from typing import List, Mapping, Optional, Sequence

import numpy as np

from ctrl_world_ros.policies.base import PolicyObservation
from ctrl_world_ros.policies.instructions import ParsedInstruction
from ctrl_world_ros.policies.perception import ObjectEstimate, Perception
from ctrl_world_ros.robot.camera import project_points
from ctrl_world_ros.sim.tasks import SIDES, SIZES
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS, NOVEL_BLOCK_COLORS

BLOCK_NAMES = BLOCK_COLORS + NOVEL_BLOCK_COLORS
"""Colours a block of the scene may have (the candidates of 'left' / 'right')."""

MIN_RELATIVE_SIZE = 0.5
"""Blobs of less than this fraction of the largest block's apparent size are no blocks
(e.g. a few pixels where two colours blend look like a third one)."""


@dataclass(frozen=True)
class BlockInstance:
    """One block seen in an observation.

    Attributes:
        color: its colour (a key of ``COLORS``).
        estimate: where it is (fused over the exterior views).
        size: apparent size, m (:func:`apparent_sizes`).

    """

    color: str
    estimate: ObjectEstimate
    size: float

    @property
    def position(self) -> np.ndarray:
        """Return its position [3], m."""
        return self.estimate.position


def apparent_sizes(observation: PolicyObservation,
                   estimates: Sequence[ObjectEstimate]) -> List[float]:
    """Return the apparent size of each estimate, m: sqrt of its blob's area at its depth.

    In each view that saw it, the blob's area (pixels) times (depth / fx) (depth / fy)
    is the area the block covers seen from that camera (about 1.3 to 1.7 edge^2 for a
    cube on the table). Views where another of ``estimates`` projects within one blob
    width of it are skipped (the blobs may be merged or one may hide the other); the
    size is the largest of the other views' (a block partly hidden by another object
    only looks smaller), or the smallest of all views' when every view is skipped.
    """
    sizes = []
    for index, estimate in enumerate(estimates):
        clear, every = [], []
        for view, fraction in estimate.area.items():
            calibration = observation.camera(view)
            pixels = fraction * calibration.width * calibration.height
            uv, depth = project_points(calibration, estimate.position)
            if depth <= 0:
                continue
            edge = math.sqrt(pixels) * float(depth) / math.sqrt(calibration.fx * calibration.fy)
            every.append(edge)
            others = [e.position for i, e in enumerate(estimates) if i != index]
            if others:
                other_uv, _ = project_points(calibration, np.asarray(others))
                if np.min(np.linalg.norm(other_uv - uv, axis=-1)) < math.sqrt(pixels):
                    continue
            clear.append(edge)
        sizes.append(max(clear) if clear else (min(every) if every else 0.0))
    return sizes


def find_blocks(perception: Perception, observation: PolicyObservation,
                colors: Sequence[str] = BLOCK_NAMES,
                masks: Optional[Mapping[str, Mapping[str, np.ndarray]]] = None
                ) -> List[BlockInstance]:
    """Return every block of ``colors`` seen in the exterior views (several of a colour).

    Blobs of less than MIN_RELATIVE_SIZE of the largest block's apparent size are dropped.
    """
    if masks is None:
        masks = perception.view_masks(observation, list(colors))
    blocks = []
    for color in colors:
        estimates = perception.locate_all(observation, color, masks)
        blocks.extend(BlockInstance(color, estimate, size) for estimate, size in zip(
            estimates, apparent_sizes(observation, estimates)))
    if not blocks:
        return []
    largest = max(block.size for block in blocks)
    return [block for block in blocks if block.size >= MIN_RELATIVE_SIZE * largest]


def resolve_target(parsed: ParsedInstruction,
                   blocks: Sequence[BlockInstance]) -> Optional[BlockInstance]:
    """Return the block ``parsed`` refers to among ``blocks`` (None: under two candidates).

    Candidates: blocks of the instruction's colour (any colour when it names none).

    Raises:
        ValueError: the instruction has no (or an unknown) relation.

    """
    candidates = [b for b in blocks if not parsed.target or b.color == parsed.target]
    if parsed.relation in SIDES:
        key = (lambda b: -float(b.position[1])) if parsed.relation == SIDES[0] else (
            lambda b: float(b.position[1]))
    elif parsed.relation in SIZES:
        key = (lambda b: -b.size) if parsed.relation == SIZES[0] else (lambda b: b.size)
    else:
        raise ValueError(f'the instruction has no relation to resolve (relation '
                         f'{parsed.relation!r}; known: {", ".join(SIDES + SIZES)})')
    if len(candidates) < 2:
        return None
    return min(candidates, key=key)


def locate_target(perception: Perception, observation: PolicyObservation,
                  parsed: ParsedInstruction,
                  masks: Optional[Mapping[str, Mapping[str, np.ndarray]]] = None
                  ) -> Optional[BlockInstance]:
    """Return the block a referring instruction means in ``observation`` (None: unresolved)."""
    colors = (parsed.target,) if parsed.target else BLOCK_NAMES
    return resolve_target(parsed, find_blocks(perception, observation, colors, masks))


STILL_TOLERANCE = 0.03
"""Displacement up to which :func:`match_blocks` takes a block as where it was, m."""


def match_blocks(starts: Sequence[np.ndarray],
                 ends: Sequence[np.ndarray]) -> List[Optional[int]]:
    """Return for each start position [2+] the index of its end position, or None.

    The one-to-one assignment of as many starts as there are ends (or the reverse)
    that leaves the most blocks where they were (within :data:`STILL_TOLERANCE`), of
    those the one with the least total xy distance. When one block moved and the others
    stayed, the least total distance alone is the true one too (triangle inequality), but
    only by a margin that vanishes when a still block lies on the moved one's path.
    """
    starts = [np.asarray(s, dtype=np.float64)[:2] for s in starts]
    ends = [np.asarray(e, dtype=np.float64)[:2] for e in ends]
    count = min(len(starts), len(ends))
    best: Optional[tuple] = None
    for chosen in itertools.combinations(range(len(starts)), count):
        for order in itertools.permutations(range(len(ends)), count):
            distances = [float(np.linalg.norm(starts[s] - ends[e]))
                         for s, e in zip(chosen, order)]
            cost = (-sum(d <= STILL_TOLERANCE for d in distances), sum(distances))
            if best is None or cost < best[0]:
                best = (cost, dict(zip(chosen, order)))
    mapping = best[1] if best is not None else {}
    return [mapping.get(index) for index in range(len(starts))]
