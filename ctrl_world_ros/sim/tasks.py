"""Tabletop tasks of the reference simulator: layouts, instructions, success checks.

A task is an immutable definition; :meth:`Task.sample` draws one episode (which
objects, where, which instruction) from a numpy Generator, and the checks take that
episode and a :class:`SimState` snapshot of the simulator, so nothing here holds
mutable state. Tasks:

- ``pick_place``: "put the red block in the bowl" (bowl + 3 blocks).
- ``stack``: "stack the green block on the blue block" (3 blocks).
- ``push_to_region``: "push the yellow block onto the orange square" (2 blocks and a
  square marker on the table).
- ``place_on_towel``: "put the blue block on the towel" (towel + 3 blocks).

Downstream tasks (variants of ``pick_place`` that a policy of the base tasks has not
seen; same success check):

- ``pick_place_spatial``: "put the block on the left in the bowl" (bowl + 2 or 3 blocks
  of different colours, no colour word): "left" is the robot's left, the block with the
  largest base-frame y (x forward, z up), "right" the smallest; the target is at least
  :data:`SPATIAL_GAP` from every other block in y.
- ``pick_place_size``: "put the larger red block in the bowl" (bowl + both sizes of one
  colour, at least :data:`SAME_COLOR_GAP` apart, + a block of another colour).
- ``pick_place_unseen``: "put the cyan block in the bowl" (bowl + a block of a colour of
  :data:`~ctrl_world_ros.sim.vocabulary.NOVEL_BLOCK_COLORS`, which the base tasks never draw,
  + 2 blocks of base colours).

Instruction following: the instructed object moved (> 3 cm) and no distractor did.
Positions are in the base frame (table top z = 0), metres.
"""

from dataclasses import dataclass
import difflib
import math
from types import MappingProxyType
from typing import Dict, FrozenSet, Mapping, Optional, Sequence, Tuple

import numpy as np

from ctrl_world_ros.sim.vocabulary import BlockSpec, NOVEL_BLOCK_COLORS, SceneSpec, TABLE_TOP_Z

WORKSPACE = ((0.40, 0.68), (-0.24, 0.24))
"""Where objects are placed: (x range, y range) in the base frame, m."""

MOVED_THRESHOLD = 0.03
"""Displacement above which an object counts as moved, m."""

SIDES = ('left', 'right')
"""Spatial references of ``pick_place_spatial``: largest / smallest base-frame y."""

SIZES = ('larger', 'smaller')
"""Size references of ``pick_place_size``: the larger / smaller block of a colour."""

SPATIAL_GAP = 0.12
"""Least base-frame y distance of the ``pick_place_spatial`` target to the other blocks, m."""

SAME_COLOR_GAP = 0.12
"""Least distance between the two same-colour blocks of ``pick_place_size``, m."""

_CLEARANCE = 0.03
_MAX_TRIES = 2000


@dataclass(frozen=True)
class Placement:
    """Initial pose of one object on the table.

    Attributes:
        name: object (body) name.
        x: position x, m.
        y: position y, m.
        z: height of the body origin (resting on the table), m.
        yaw: rotation about z, rad.

    """

    name: str
    x: float
    y: float
    z: float
    yaw: float


@dataclass(frozen=True)
class TaskEpisode:
    """One sampled episode of a task.

    Attributes:
        task: task name.
        instruction: the language instruction.
        target: the object to manipulate.
        goal: where it goes: 'bowl', 'towel', 'region' or a block name (stack).
        distractors: other objects on the table, which should not move.
        placements: initial poses of every object on the table.
        region_center: (x, y) of the square marker, m, or None when not used.

    """

    task: str
    instruction: str
    target: str
    goal: str
    distractors: Tuple[str, ...]
    placements: Tuple[Placement, ...]
    region_center: Optional[Tuple[float, float]] = None

    @property
    def objects(self) -> Tuple[str, ...]:
        """Return the names of all objects on the table."""
        return tuple(p.name for p in self.placements)


@dataclass(frozen=True)
class SimState:
    """What the checks need of the simulator at one moment.

    Attributes:
        objects: name -> [7] pose (position m, quaternion w x y z) of every object.
        initial: name -> [7] pose at the episode start.
        held: objects touching both fingers.
        gripper_position: 0 open .. 1 closed.
        tcp_position: [3] grasp point, m.

    """

    objects: Mapping[str, np.ndarray]
    initial: Mapping[str, np.ndarray]
    held: FrozenSet[str]
    gripper_position: float
    tcp_position: np.ndarray

    def displacement(self, name: str) -> float:
        """How far an object moved since the episode start, m."""
        return float(np.linalg.norm(self.objects[name][:3] - self.initial[name][:3]))


@dataclass(frozen=True)
class TaskEvaluation:
    """Checks of one episode at one moment.

    Attributes:
        success: the instruction is fulfilled.
        instruction_followed: the instructed object moved and no distractor did.
        target_moved: the instructed object moved more than MOVED_THRESHOLD.
        moved_distractors: distractors that moved more than MOVED_THRESHOLD.

    """

    success: bool
    instruction_followed: bool
    target_moved: bool
    moved_distractors: Tuple[str, ...]


def _yaw(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class Task:
    """Base class of the tasks: sampling helpers and the instruction-following check.

    Args:
        scene: the scene inventory (block sizes, bowl, towel, region).

    """

    name = ''
    templates: Tuple[str, ...] = ()

    def __init__(self, scene: SceneSpec) -> None:
        """Keep the inventory."""
        self._scene = scene
        self._blocks = {block.name: block for block in scene.blocks}

    @property
    def scene(self) -> SceneSpec:
        """Return the scene inventory."""
        return self._scene

    def block(self, name: str) -> BlockSpec:
        """Return the BlockSpec of a block name."""
        return self._blocks[name]

    def footprint(self, name: str) -> float:
        """Radius of an object's footprint on the table, m."""
        if name == 'bowl':
            return self._scene.bowl_inner_radius + 0.01
        if name == 'towel':
            return 0.5 * math.hypot(*self._scene.towel_size)
        return self._blocks[name].size / math.sqrt(2)

    def resting_z(self, name: str) -> float:
        """Height of an object's body origin when it rests on the table, m."""
        if name in ('bowl', 'towel'):
            return TABLE_TOP_Z
        return TABLE_TOP_Z + self._blocks[name].size / 2

    def _by_color(self) -> Dict[str, list]:
        """Block names by colour (inventory order)."""
        by_color: Dict[str, list] = {}
        for block in self._scene.blocks:
            by_color.setdefault(block.color, []).append(block.name)
        return by_color

    def _pick_blocks(self, rng: np.random.Generator, count: int,
                     exclude: Sequence[str] = ()) -> Tuple[str, ...]:
        """Blocks of ``count`` different colours, each in a random size.

        Colours of NOVEL_BLOCK_COLORS and of ``exclude`` are never drawn.
        """
        by_color = {color: names for color, names in self._by_color().items()
                    if color not in NOVEL_BLOCK_COLORS and color not in exclude}
        colors = sorted(by_color)
        if count > len(colors):
            raise ValueError(f'task {self.name!r} needs {count} block colours, the scene '
                             f'has {len(colors)}')
        chosen = rng.choice(len(colors), size=count, replace=False)
        return tuple(by_color[colors[c]][rng.integers(len(by_color[colors[c]]))]
                     for c in chosen)

    def _place(self, rng: np.random.Generator, names: Sequence[str],
               fixed: Sequence[Tuple[float, float, float]] = ()) -> Tuple[Placement, ...]:
        """Non-overlapping random placements in WORKSPACE.

        ``fixed`` holds (x, y, radius) discs that must stay clear (e.g. a marker).
        """
        (x0, x1), (y0, y1) = WORKSPACE
        taken = list(fixed)
        placements = []
        for name in names:
            radius = self.footprint(name)
            for _ in range(_MAX_TRIES):
                x = rng.uniform(x0, x1)
                y = rng.uniform(y0, y1)
                if all(math.hypot(x - tx, y - ty) >= radius + tr + _CLEARANCE
                       for tx, ty, tr in taken):
                    break
            else:
                raise RuntimeError(f'could not place {name!r} without overlap')
            yaw = float(rng.uniform(-math.pi / 4, math.pi / 4))
            taken.append((x, y, radius))
            placements.append(Placement(name, float(x), float(y), self.resting_z(name), yaw))
        return tuple(placements)

    def _instruction(self, rng: np.random.Generator, **names: str) -> str:
        template = self.templates[int(rng.integers(len(self.templates)))]
        return template.format(**{k: v.split('_')[0] for k, v in names.items()})

    def sample(self, rng: np.random.Generator) -> TaskEpisode:
        """Draw one episode (objects, placements, instruction)."""
        raise NotImplementedError

    def success(self, episode: TaskEpisode, state: SimState) -> bool:
        """Whether the instruction is fulfilled in ``state``."""
        raise NotImplementedError

    def _on_table(self, name: str, state: SimState, tolerance: float = 0.01) -> bool:
        return abs(state.objects[name][2] - self.resting_z(name)) < tolerance

    def evaluate(self, episode: TaskEpisode, state: SimState) -> TaskEvaluation:
        """Success and instruction-following checks of ``state``."""
        target_moved = state.displacement(episode.target) > MOVED_THRESHOLD
        moved = tuple(name for name in episode.distractors
                      if state.displacement(name) > MOVED_THRESHOLD)
        return TaskEvaluation(success=bool(self.success(episode, state)),
                              instruction_followed=bool(target_moved and not moved),
                              target_moved=bool(target_moved), moved_distractors=moved)

    def instruction_followed(self, episode: TaskEpisode, state: SimState) -> bool:
        """Return whether the instructed object moved and no distractor did."""
        return self.evaluate(episode, state).instruction_followed


class OneBlockOntoTask(Task):
    """Base of the tasks that put one of three blocks onto a fixed object, ``goal``."""

    goal = ''

    def sample(self, rng: np.random.Generator) -> TaskEpisode:
        """Draw the blocks, their placements around ``goal`` and the instruction.

        Three blocks of different colours, the first the target and the others its
        distractors, placed with ``goal`` without overlap; the instruction names the target.
        """
        blocks = self._pick_blocks(rng, 3)
        placements = self._place(rng, (self.goal,) + blocks)
        return TaskEpisode(self.name, self._instruction(rng, target=blocks[0]), blocks[0],
                           self.goal, blocks[1:], placements)


class PickPlaceTask(OneBlockOntoTask):
    """Put one block into the bowl (two distractor blocks)."""

    name = 'pick_place'
    goal = 'bowl'
    templates = ('put the {target} block in the bowl',
                 'place the {target} block into the bowl',
                 'pick up the {target} block and put it in the bowl')

    def success(self, episode: TaskEpisode, state: SimState) -> bool:
        """Return whether the target's centre is inside the bowl, below the rim, not held."""
        block = state.objects[episode.target]
        bowl = state.objects['bowl']
        inside = math.hypot(*(block[:2] - bowl[:2])) < self._scene.bowl_inner_radius - 0.01
        below_rim = bowl[2] < block[2] < bowl[2] + self._scene.bowl_height
        return inside and below_rim and episode.target not in state.held


class PickPlaceSpatialTask(PickPlaceTask):
    """Put the block on the robot's left (largest y) or right (smallest y) into the bowl.

    Two or three blocks of different base colours; the instruction names no colour. The
    target's base-frame y is at least SPATIAL_GAP beyond every other block's.
    """

    name = 'pick_place_spatial'
    templates = ('put the block on the {side} in the bowl',
                 'place the block on the {side} into the bowl',
                 'pick up the block on the {side} and put it in the bowl')

    def sample(self, rng: np.random.Generator) -> TaskEpisode:
        """Draw the side, 2 or 3 blocks and placements with the target clear sideways."""
        side = SIDES[int(rng.integers(len(SIDES)))]
        blocks = self._pick_blocks(rng, 2 + int(rng.integers(2)))
        sign = 1.0 if side == 'left' else -1.0
        for _ in range(_MAX_TRIES):
            placements = self._place(rng, ('bowl',) + blocks)
            ordered = sorted(placements[1:], key=lambda p: -sign * p.y)
            if sign * (ordered[0].y - ordered[1].y) >= SPATIAL_GAP:
                break
        else:
            raise RuntimeError(f'could not place a {side} block {SPATIAL_GAP} m clear')
        target = ordered[0].name
        distractors = tuple(name for name in blocks if name != target)
        return TaskEpisode(self.name, self._instruction(rng, side=side), target, 'bowl',
                           distractors, placements)


class PickPlaceSizeTask(PickPlaceTask):
    """Put the larger or the smaller of two same-colour blocks into the bowl.

    The scene holds the largest and the smallest block of one base colour (at least
    SAME_COLOR_GAP apart) and one block of another colour.
    """

    name = 'pick_place_size'
    templates = ('put the {size} {target} block in the bowl',
                 'place the {size} {target} block into the bowl',
                 'pick up the {size} {target} block and put it in the bowl')

    def sample(self, rng: np.random.Generator) -> TaskEpisode:
        """Draw the colour, the size reference, a distractor and the placements."""
        by_size = {color: sorted(names, key=lambda n: self.block(n).size)
                   for color, names in self._by_color().items()
                   if color not in NOVEL_BLOCK_COLORS
                   and len({self.block(n).size for n in names}) >= 2}
        colors = sorted(by_size)
        if not colors:
            raise ValueError(f'task {self.name!r} needs a colour in two sizes')
        color = colors[int(rng.integers(len(colors)))]
        small, large = by_size[color][0], by_size[color][-1]
        size = SIZES[int(rng.integers(len(SIZES)))]
        target, other = (large, small) if size == 'larger' else (small, large)
        distractor = self._pick_blocks(rng, 1, exclude=(color,))
        for _ in range(_MAX_TRIES):
            placements = self._place(rng, ('bowl', target, other) + distractor)
            if math.hypot(placements[1].x - placements[2].x,
                          placements[1].y - placements[2].y) >= SAME_COLOR_GAP:
                break
        else:
            raise RuntimeError(f'could not place the {color} blocks {SAME_COLOR_GAP} m apart')
        return TaskEpisode(self.name, self._instruction(rng, size=size, target=target),
                           target, 'bowl', (other,) + distractor, placements)


class PickPlaceUnseenTask(PickPlaceTask):
    """Put a block of a colour the base tasks never show (NOVEL_BLOCK_COLORS) in the bowl.

    Two distractor blocks of base colours; the instructions are pick_place's.
    """

    name = 'pick_place_unseen'
    templates = PickPlaceTask.templates

    def sample(self, rng: np.random.Generator) -> TaskEpisode:
        """Draw the novel-colour target, two base-colour distractors and placements."""
        by_color = self._by_color()
        novel = [color for color in NOVEL_BLOCK_COLORS if color in by_color]
        if not novel:
            raise ValueError(f'task {self.name!r} needs a block of a colour of '
                             f'{NOVEL_BLOCK_COLORS} in the scene')
        names = by_color[novel[int(rng.integers(len(novel)))]]
        target = names[int(rng.integers(len(names)))]
        distractors = self._pick_blocks(rng, 2)
        placements = self._place(rng, ('bowl', target) + distractors)
        return TaskEpisode(self.name, self._instruction(rng, target=target), target, 'bowl',
                           distractors, placements)


class StackTask(Task):
    """Stack one block on another (one distractor block)."""

    name = 'stack'
    templates = ('stack the {target} block on the {goal} block',
                 'put the {target} block on top of the {goal} block',
                 'place the {target} block on the {goal} block')

    def sample(self, rng: np.random.Generator) -> TaskEpisode:
        """Draw the blocks (the base is never smaller than the top) and placements."""
        blocks = list(self._pick_blocks(rng, 3))
        top, base = blocks[0], blocks[1]
        if self.block(top).size > self.block(base).size:
            top, base = base, top
        placements = self._place(rng, (top, base, blocks[2]))
        instruction = self._instruction(rng, target=top, goal=base)
        return TaskEpisode(self.name, instruction, top, base, (blocks[2],), placements)

    def success(self, episode: TaskEpisode, state: SimState) -> bool:
        """Return whether the target rests centred on the base block (on the table)."""
        top = state.objects[episode.target]
        base = state.objects[episode.goal]
        top_size = self.block(episode.target).size
        base_size = self.block(episode.goal).size
        centred = math.hypot(*(top[:2] - base[:2])) < 0.5 * base_size
        height = abs(top[2] - base[2] - 0.5 * (top_size + base_size)) < 0.012
        return (centred and height and self._on_table(episode.goal, state)
                and episode.target not in state.held)


class PushToRegionTask(Task):
    """Push one block onto the square marker (one distractor block)."""

    name = 'push_to_region'
    templates = ('push the {target} block onto the orange square',
                 'slide the {target} block into the orange square',
                 'move the {target} block onto the orange square')
    push_distance = (0.12, 0.18)
    """Distance from the block to the marker centre at the start, m."""

    def sample(self, rng: np.random.Generator) -> TaskEpisode:
        """Draw the marker, the block at a push distance from it, a distractor."""
        blocks = self._pick_blocks(rng, 2)
        target = blocks[0]
        (x0, x1), (y0, y1) = WORKSPACE
        half = self._scene.region_size / 2
        for _ in range(_MAX_TRIES):
            center = rng.uniform([x0 + half, y0 + half], [x1 - half, y1 - half])
            angle = rng.uniform(-math.pi, math.pi)
            distance = rng.uniform(*self.push_distance)
            start = center + distance * np.array([math.cos(angle), math.sin(angle)])
            # Room behind the block for the fingers (8 cm), inside the workspace.
            pusher = start + 0.08 * np.array([math.cos(angle), math.sin(angle)])
            if x0 <= start[0] <= x1 and y0 <= start[1] <= y1 and (
                    x0 - 0.05 <= pusher[0] <= x1 + 0.05 and y0 - 0.05 <= pusher[1] <= y1 + 0.05):
                break
        else:
            raise RuntimeError('could not place the push target')
        yaw = float(rng.uniform(-math.pi / 4, math.pi / 4))
        target_placement = Placement(target, float(start[0]), float(start[1]),
                                     self.resting_z(target), yaw)
        # Keep the distractor clear of the marker, the block and the push corridor.
        corridor = [(float(p[0]), float(p[1]), 0.06)
                    for p in np.linspace(pusher, center, 6)]
        fixed = corridor + [(float(center[0]), float(center[1]), half * math.sqrt(2))]
        distractor = self._place(rng, blocks[1:], fixed=fixed)
        instruction = self._instruction(rng, target=target)
        return TaskEpisode(self.name, instruction, target, 'region', blocks[1:],
                           (target_placement,) + distractor,
                           region_center=(float(center[0]), float(center[1])))

    def success(self, episode: TaskEpisode, state: SimState) -> bool:
        """Return whether the target's centre is on the marker, on the table, not held."""
        block = state.objects[episode.target]
        half = self._scene.region_size / 2
        dx, dy = block[:2] - np.asarray(episode.region_center)
        return (abs(dx) < half and abs(dy) < half and self._on_table(episode.target, state)
                and episode.target not in state.held)


class PlaceOnTowelTask(OneBlockOntoTask):
    """Put one block on the towel (two distractor blocks)."""

    name = 'place_on_towel'
    goal = 'towel'
    templates = ('put the {target} block on the towel',
                 'place the {target} block onto the towel')

    def success(self, episode: TaskEpisode, state: SimState) -> bool:
        """Return whether the target rests on the towel (centre over it), not held."""
        block = state.objects[episode.target]
        towel = state.objects['towel']
        yaw = _yaw(towel[3:7])
        offset = block[:2] - towel[:2]
        local = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]]
                         ) @ offset
        half = np.asarray(self._scene.towel_size) / 2
        over = bool(np.all(np.abs(local) < half))
        resting = abs(block[2] - towel[2] - 0.004 - self.block(episode.target).size / 2) < 0.01
        return over and resting and episode.target not in state.held


TASKS: Mapping[str, type] = MappingProxyType({
    task.name: task for task in (PickPlaceTask, StackTask, PushToRegionTask,
                                 PlaceOnTowelTask, PickPlaceSpatialTask, PickPlaceSizeTask,
                                 PickPlaceUnseenTask)})
"""Task classes by name."""

BASE_TASK_NAMES = ('pick_place', 'place_on_towel', 'push_to_region', 'stack')
"""The base tasks (what a policy of the simulator's data set has seen)."""

DOWNSTREAM_TASK_NAMES = ('pick_place_size', 'pick_place_spatial', 'pick_place_unseen')
"""Variants of the base tasks with unseen references or colours (see the module doc)."""

TASK_NAMES = tuple(sorted(TASKS))
"""Names of the tasks."""


def check_task_name(name: str) -> str:
    """Return ``name`` if it is a task; raise ValueError naming the closest task otherwise."""
    if isinstance(name, str) and name in TASKS:
        return name
    close = difflib.get_close_matches(str(name), TASK_NAMES, n=1)
    hint = f'; did you mean {close[0]!r}?' if close else ''
    raise ValueError(f'unknown task {name!r}{hint} (choices: {", ".join(TASK_NAMES)})')


def make_task(name: str, scene: SceneSpec) -> Task:
    """Build the task called ``name`` for a scene inventory."""
    return TASKS[check_task_name(name)](scene)
