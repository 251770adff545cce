"""Judge an episode of the simulator's tasks from images, calibration and instruction only.

:class:`ImageJudge` looks at the final frame of an episode (and, for instruction
following, at the first one) through :class:`ctrl_world_ros.policies.perception.Perception`,
so it judges simulated and imagined (world-model) episodes alike. Its checks mirror the
simulator's ground truth (:mod:`ctrl_world_ros.sim.tasks`) as far as images allow:

- ``pick_place``: the target's centre is within the bowl's inner radius (less a margin)
  of the bowl's centre and below the rim;
- ``place_on_towel``: the target's centre lies over the towel's rectangle and rests low;
- ``stack``: the target's centre is near the base's centre (``stack_offset`` of the base's
  size) and sits a block height above it, and the base is on the table;
- ``push_to_region``: the target's centre is inside the square marker, on the table;
- ``pick_place_unseen``: as ``pick_place`` (the target's colour is a novel one);
- ``pick_place_spatial`` ("the block on the left"): the target is resolved on the first
  frame (:func:`ctrl_world_ros.policies.referring.locate_target`: the block with the
  largest / smallest base-frame y), then judged as ``pick_place`` of its colour (the
  other blocks have other colours); no first frame, no verdict (failure);
- ``pick_place_size`` ("the larger red block"): the target is resolved on the first
  frame (apparent size, of the blocks of its colour); the blocks of that colour in the
  final frame are matched to the first frame's by the least total displacement
  (:func:`~ctrl_world_ros.policies.referring.match_blocks`), and the other block of the
  target's colour counts as a distractor.

Instruction following: the instructed block moved more than ``moved_threshold`` between
the first and the final frame, and no other block (the stack's base excepted, as in the
simulator; only blocks both views see at the start) did. Positions come from the two
exterior views (triangulated when both see the object); a block seen in neither final
view counts as moved (it left the table or is in the gripper), and the target's success
checks then fail.
"""

from dataclasses import dataclass, field, replace
import math
from typing import Callable, Mapping, Optional, Sequence, Tuple

import numpy as np

from ctrl_world_ros.policies.base import CameraCalibration, PolicyObservation
from ctrl_world_ros.policies.instructions import (
    BLOCK_GOAL, parse_instruction, ParsedInstruction)
from ctrl_world_ros.policies.perception import (
    EXTERIOR_VIEWS, Footprint, object_height, ObjectEstimate, Perception, PerceptionConfig)
from ctrl_world_ros.policies.referring import (
    find_blocks, locate_target, match_blocks, resolve_target)
from ctrl_world_ros.robot.description import DROID_RESET_POSE
from ctrl_world_ros.robot.validation import check_range
from ctrl_world_ros.sim.tasks import MOVED_THRESHOLD, SIDES, SIZES
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS, SceneSpec

_SCENE = SceneSpec()


@dataclass(frozen=True)
class ImageJudgeConfig:
    """Thresholds of the image judge (metres; the scene's sizes are the simulator's).

    Attributes:
        perception: colour thresholds and view fusion.
        moved_threshold: displacement above which a block counts as moved.
        bowl_radius: how far the target's centre may be from the bowl's centre.
        bowl_max_height: highest target centre still inside the bowl (below the rim).
        towel_size: (x, y) size of the towel (its rectangle is centred on what is seen).
        towel_margin: how far inside the towel's edge the target's centre must be
            (negative: tolerance beyond the edge).
        rest_max_height: highest centre of a block resting on the table or towel.
        stack_offset: how far (as a fraction of the base's size) the target's centre may
            be from the base's centre (the simulator's 0.5, plus the bias of seeing the
            base partly hidden by the target: a block at the right height is on it).
        stack_height: (min, max) height of the target's centre above the base's.
        region_size: edge of the square marker.
        region_margin: how far inside the marker's edge the centre must be (negative:
            tolerance beyond it).

    """

    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    moved_threshold: float = MOVED_THRESHOLD
    bowl_radius: float = _SCENE.bowl_inner_radius - 0.01
    bowl_max_height: float = _SCENE.bowl_height + 0.01
    towel_size: Tuple[float, float] = _SCENE.towel_size
    towel_margin: float = 0.0
    rest_max_height: float = 0.045
    stack_offset: float = 0.65
    stack_height: Tuple[float, float] = (0.03, 0.07)
    region_size: float = _SCENE.region_size
    region_margin: float = 0.0

    def __post_init__(self) -> None:
        """Validate the fields."""
        if not isinstance(self.perception, PerceptionConfig):
            raise ValueError(f'perception must be a PerceptionConfig, got {self.perception!r}')
        for name in ('moved_threshold', 'bowl_radius', 'bowl_max_height', 'rest_max_height',
                     'stack_offset', 'region_size'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    0.0 < value <= 1.0):
                raise ValueError(f'{name} must be in (0, 1], got {value!r}')
        for name in ('towel_margin', 'region_margin'):
            check_range(name, getattr(self, name), -0.1, 0.1, ' m')
        if len(self.towel_size) != 2 or not all(0.0 < s <= 1.0 for s in self.towel_size):
            raise ValueError(f'towel_size must be two sizes in (0, 1] m, got '
                             f'{self.towel_size!r}')
        low, high = self.stack_height
        if not 0.0 <= low < high <= 0.3:
            raise ValueError(f'stack_height must be (min, max) with 0 <= min < max <= 0.3, '
                             f'got {self.stack_height!r}')


@dataclass(frozen=True)
class Judgement:
    """The image judge's verdict on one episode.

    Attributes:
        success: the instruction is fulfilled in the final frame.
        instruction_followed: the target moved and no other block did (needs the first
            frame; without it, the same as ``success``).
        reason: a short human-readable why.
        target_position: [3] the target's centre in the final frame, m (None: unseen).
        goal_position: [3] the goal's centre (bowl, towel, marker or base block), m.
        target_offset: [3] target minus goal, m.
        target_displacement: how far the target moved from the first frame, m.
        moved_distractors: colours of the other blocks that moved (or vanished).
        confidence: the lower of the target's and the goal's estimate confidence.

    """

    success: bool
    instruction_followed: bool
    reason: str
    target_position: Optional[Tuple[float, float, float]] = None
    goal_position: Optional[Tuple[float, float, float]] = None
    target_offset: Optional[Tuple[float, float, float]] = None
    target_displacement: Optional[float] = None
    moved_distractors: Tuple[str, ...] = ()
    confidence: float = 0.0


def _point(estimate: Optional[ObjectEstimate]) -> Optional[np.ndarray]:
    if estimate is None:
        return None
    return np.asarray(estimate.position, dtype=np.float64)


def _tuple(array: Optional[np.ndarray]) -> Optional[Tuple[float, ...]]:
    return None if array is None else tuple(round(float(v), 4) for v in array)


class ImageJudge:
    """Success and instruction following of an episode from its images (see the module doc).

    Args:
        config: the thresholds.

    """

    def __init__(self, config: ImageJudgeConfig = ImageJudgeConfig()) -> None:
        """Build the perception part."""
        if not isinstance(config, ImageJudgeConfig):
            raise ValueError(f'config must be an ImageJudgeConfig, got {config!r}')
        self._config = config
        self._masked = Perception(config.perception)
        self._unmasked = Perception(replace(config.perception, mask_robot=False),
                                    self._masked.kinematics)

    @property
    def config(self) -> ImageJudgeConfig:
        """Return the thresholds."""
        return self._config

    # -- entry points ---------------------------------------------------------------

    def judge(self, final: PolicyObservation,
              first: Optional[PolicyObservation] = None,
              instruction: Optional[str] = None) -> Judgement:
        """Judge the episode whose last observation is ``final`` (and first is ``first``).

        The observations need the exterior views' images and calibration; their joints
        blank the arm's pixels. ``instruction`` defaults to the final observation's.

        Raises:
            ValueError: the instruction is not one of the simulator's tasks, or an
                exterior view's image or calibration is missing.

        """
        text = instruction if instruction is not None else final.instruction
        parsed = parse_instruction(text)
        self._check(final, first)
        return self._judge(parsed, final, first, self._masked, self._masked)

    @staticmethod
    def _check(final: PolicyObservation, first: Optional[PolicyObservation]) -> None:
        for observation in (final, first):
            if observation is None:
                continue
            missing = [v for v in EXTERIOR_VIEWS
                       if v not in observation.images or v not in observation.calibration]
            if missing:
                raise ValueError(f'the image judge needs images and calibration of '
                                 f'{", ".join(EXTERIOR_VIEWS)}; missing {", ".join(missing)}')

    def judge_images(self, first_images: Optional[Mapping[str, np.ndarray]],
                     final_images: Mapping[str, np.ndarray],
                     calibration: Mapping[str, CameraCalibration], instruction: str,
                     final_joints: Optional[np.ndarray] = None,
                     first_joints: Optional[np.ndarray] = DROID_RESET_POSE) -> Judgement:
        """:meth:`judge` from images by view.

        Joints blank the arm's pixels when looking for the (white) bowl: the first frame's
        default to the DROID reset pose (where episodes start); without final joints the
        final frame is read unmasked, the bowl searched near where the first frame has it.
        """
        def observation(images, joints):
            return PolicyObservation(
                images=dict(images), calibration=dict(calibration), instruction=instruction,
                joint_position=np.asarray(DROID_RESET_POSE if joints is None else joints),
                gripper_position=0.0)

        final = observation(final_images, final_joints)
        first = None if first_images is None else observation(first_images, first_joints)
        parsed = parse_instruction(instruction)
        self._check(final, first)
        return self._judge(parsed, final, first,
                           self._masked if final_joints is not None else self._unmasked,
                           self._masked if first_joints is not None else self._unmasked)

    def __call__(self, first_images: Mapping[str, np.ndarray],
                 final_images: Mapping[str, np.ndarray],
                 calibration: Mapping[str, CameraCalibration], instruction: str) -> Judgement:
        """Judge from images only (the runner's judge signature; see :meth:`judge_images`)."""
        return self.judge_images(first_images, final_images, calibration, instruction)

    # -- checks ---------------------------------------------------------------------

    def _blocks(self, parsed: ParsedInstruction) -> Sequence[str]:
        others = [c for c in BLOCK_COLORS if c != parsed.target]
        return [parsed.target] + others

    def _judge(self, parsed: ParsedInstruction, final: PolicyObservation,
               first: Optional[PolicyObservation], perception: Perception,
               first_perception: Perception) -> Judgement:
        if not parsed.relation:
            return self._judge_color(parsed, final, first, perception, first_perception)
        what = (f'the block on the {parsed.relation}' if parsed.relation in SIDES
                else f'the {parsed.relation} {parsed.target} block')
        if first is None:
            return Judgement(False, False, f'no first frame: cannot tell which block is {what}')
        if parsed.relation in SIZES:
            return self._judge_size(parsed, final, first, perception, first_perception, what)
        target = locate_target(first_perception, first, parsed)
        if target is None:
            return Judgement(False, False, f'cannot tell which block is {what} in the first '
                             f'frame (fewer than two blocks seen)')
        judgement = self._judge_color(replace(parsed, target=target.color, relation=''),
                                      final, first, perception, first_perception)
        return replace(judgement, reason=f'{what} is the {target.color} one; '
                                         f'{judgement.reason}')

    def _judge_size(self, parsed: ParsedInstruction, final: PolicyObservation,
                    first: PolicyObservation, perception: Perception,
                    first_perception: Perception, what: str) -> Judgement:
        """Judge 'the larger / smaller X block': resolve, track by colour and position."""
        color = parsed.target
        others = [c for c in BLOCK_COLORS if c != color]
        names = [color] + others + [parsed.goal_name]
        first_masks = first_perception.view_masks(first, names)
        blocks = find_blocks(first_perception, first, (color,), first_masks)
        target = resolve_target(parsed, blocks)
        if target is None:
            return Judgement(False, False, f'cannot tell which block is {what} in the first '
                             f'frame (fewer than two {color} blocks seen)')
        same = [block for block in blocks if block is not target]
        labels = [color] + [f'other {color}' + (f' {i + 1}' if len(same) > 1 else '')
                            for i in range(len(same))]
        start = {name: first_perception.locate(first, name, masks=first_masks)
                 for name in names[1:]}
        priors = {parsed.goal_name: start[parsed.goal_name].position} if start.get(
            parsed.goal_name) is not None else {}
        end_masks = perception.view_masks(final, names)
        end = {name: perception.locate(final, name, priors.get(name), end_masks)
               for name in names[1:]}
        finals = perception.locate_all(final, color, end_masks)
        match = match_blocks([block.position for block in [target] + same],
                             [estimate.position for estimate in finals])
        for label, block, index in zip(labels, [target] + same, match):
            start[label] = block.estimate
            end[label] = None if index is None else finals[index]
        resolved = replace(parsed, relation='')
        success, reason, goal_point, offset = self._success(
            resolved, final, end_masks, end[color], end[parsed.goal_name],
            start[parsed.goal_name], perception)
        displacement, moved, followed, why = self._following(
            resolved, start, end, labels[1:] + others)
        confidences = [e.confidence for e in (end[color], end[parsed.goal_name])
                       if e is not None]
        return Judgement(
            success=bool(success), instruction_followed=bool(followed),
            reason=f'{what} ({target.size * 100:.1f} cm apparent size vs '
                   f'{", ".join(f"{b.size * 100:.1f}" for b in same)}): {reason}; {why}',
            target_position=_tuple(_point(end[color])), goal_position=_tuple(goal_point),
            target_offset=_tuple(offset), target_displacement=(
                None if displacement is None else round(float(displacement), 4)),
            moved_distractors=moved,
            confidence=float(min(confidences)) if len(confidences) == 2 else 0.0)

    def _judge_color(self, parsed: ParsedInstruction, final: PolicyObservation,
                     first: Optional[PolicyObservation], perception: Perception,
                     first_perception: Perception) -> Judgement:
        """Judge an instruction whose target colour names the block (one of its colour)."""
        names = list(self._blocks(parsed))
        goal_name = parsed.goal_name
        if goal_name not in names:
            names.append(goal_name)
        start = first_perception.locate_many(first, names) if first is not None else {}
        priors = {}
        for name in ('bowl', 'towel', 'region'):
            if start.get(name) is not None:
                priors[name] = start[name].position
        end_masks = perception.view_masks(final, names)
        end = {name: perception.locate(final, name, priors.get(name), end_masks)
               for name in names}
        target = end[parsed.target]
        goal = end[goal_name]
        success, reason, goal_point, offset = self._success(
            parsed, final, end_masks, target, goal, start.get(goal_name), perception)
        displacement = None
        moved: Tuple[str, ...] = ()
        if first is None:
            followed = success
            reason += '; no first frame: instruction following = success'
        else:
            displacement, moved, followed, why = self._following(parsed, start, end)
            reason += f'; {why}'
        confidences = [e.confidence for e in (target, goal) if e is not None]
        target_point = _point(target)
        return Judgement(
            success=bool(success), instruction_followed=bool(followed), reason=reason,
            target_position=_tuple(target_point), goal_position=_tuple(goal_point),
            target_offset=_tuple(offset), target_displacement=(
                None if displacement is None else round(float(displacement), 4)),
            moved_distractors=moved,
            confidence=float(min(confidences)) if len(confidences) == 2 else 0.0)

    def _success(self, parsed: ParsedInstruction, final: PolicyObservation, masks,
                 target: Optional[ObjectEstimate], goal: Optional[ObjectEstimate],
                 goal_start: Optional[ObjectEstimate], perception: Perception):
        """Return (success, reason, goal point [3] or None, target - goal [3] or None)."""
        config = self._config
        if target is None:
            return False, f'the {parsed.target} block is not seen', _point(goal), None
        if goal is None and goal_start is None:
            return False, f'the {parsed.goal_name} is not seen', None, None
        position = _point(target)
        if parsed.goal == 'bowl':
            bowl = _point(goal if goal is not None else goal_start)
            offset = position - bowl
            distance = math.hypot(offset[0], offset[1])
            low = position[2] <= config.bowl_max_height
            inside = distance < config.bowl_radius
            return inside and low, (
                f'{parsed.target} block {distance * 100:.1f} cm from the bowl centre '
                f'(limit {config.bowl_radius * 100:.0f}), centre {position[2] * 100:.1f} cm '
                f'high (limit {config.bowl_max_height * 100:.0f})'), bowl, offset
        if parsed.goal in ('towel', 'region'):
            footprint = perception.footprint(final, parsed.goal, masks)
            if footprint is None:
                centre = _point(goal if goal is not None else goal_start)
                footprint = Footprint((float(centre[0]), float(centre[1])), (0.0, 0.0), 0.0,
                                      0.2)
            size = config.towel_size if parsed.goal == 'towel' else (
                config.region_size, config.region_size)
            margin = config.towel_margin if parsed.goal == 'towel' else config.region_margin
            rectangle = _nominal(footprint, size)
            centre = np.array([*rectangle.center, object_height(parsed.goal)])
            offset = position - centre
            over = rectangle.contains(position[:2], margin)
            low = position[2] <= config.rest_max_height + (
                0.004 if parsed.goal == 'towel' else 0.0)
            what = 'towel' if parsed.goal == 'towel' else 'orange square'
            return over and low, (
                f'{parsed.target} block {"over" if over else "not over"} the {what} '
                f'(offset {offset[0] * 100:.1f}, {offset[1] * 100:.1f} cm), centre '
                f'{position[2] * 100:.1f} cm high'), centre, offset
        # Stack: the target sits centred on the base block, which is on the table.
        # The base's height (hence size) from the first frame, where the target does not
        # hide its top; its position from the final frame (it may have been pushed).
        base = _point(goal if goal is not None else goal_start)
        if goal_start is not None:
            base[2] = float(goal_start.position[2])
        base_size = float(np.clip(2.0 * base[2], 0.04, 0.055))
        offset = position - base
        distance = math.hypot(offset[0], offset[1])
        low, high = config.stack_height
        centred = distance < config.stack_offset * base_size
        stacked = low <= offset[2] <= high
        base_down = base[2] <= config.rest_max_height
        return centred and stacked and base_down, (
            f'{parsed.target} block {distance * 100:.1f} cm from the {parsed.goal_color} '
            f'block (limit {config.stack_offset * base_size * 100:.1f}), '
            f'{offset[2] * 100:.1f} cm above it (range {low * 100:.0f} to '
            f'{high * 100:.0f})'), base, offset

    def _following(self, parsed: ParsedInstruction, start, end,
                   distractors: Sequence[str] = BLOCK_COLORS):
        """Return (target displacement or None, moved distractors, followed, reason).

        ``distractors``: the names (keys of ``start`` and ``end``) of the other blocks.
        """
        threshold = self._config.moved_threshold

        def displacement(name: str) -> Optional[float]:
            before, after = start.get(name), end.get(name)
            if before is None:
                return None
            if after is None:
                return math.inf
            return float(np.linalg.norm(_point(after) - _point(before)))

        target = displacement(parsed.target)
        if target is None:
            return None, (), False, f'the {parsed.target} block is not seen at the start'
        skip = {parsed.target}
        if parsed.goal == BLOCK_GOAL:
            skip.add(parsed.goal_color)
        # Only blocks both views see at the start count (a lone blended pixel is none).
        moved = tuple(color for color in distractors if color not in skip
                      and start.get(color) is not None and len(start[color].views) == 2
                      and (displacement(color) or 0.0) > threshold)
        target_moved = target > threshold
        followed = target_moved and not moved
        shown = 'vanished' if math.isinf(target) else f'moved {target * 100:.1f} cm'
        why = f'{parsed.target} block {shown}'
        if moved:
            why += f'; other blocks moved: {", ".join(moved)}'
        return (None if math.isinf(target) else target), moved, followed, why


def _nominal(footprint: Footprint, size: Tuple[float, float]) -> Footprint:
    """Return the footprint's rectangle with the object's nominal size (long side at yaw).

    What is seen of a towel or marker can be cut by the block on it; its centre and yaw
    hold, its size is the known one.
    """
    yaw = footprint.yaw
    if footprint.size[0] < footprint.size[1]:
        yaw += math.pi / 2
    long_side, short_side = max(size), min(size)
    return Footprint(footprint.center, (long_side, short_side), yaw, footprint.confidence)


def judge_function(config: ImageJudgeConfig = ImageJudgeConfig()
                   ) -> Callable[[Mapping[str, np.ndarray], Mapping[str, np.ndarray],
                                  Mapping[str, CameraCalibration], str], Judgement]:
    """Return ``judge(first_images, final_images, calibration, instruction) -> Judgement``.

    The policy evaluation's judge of episodes by images only (:meth:`ImageJudge.__call__`:
    the first frame's arm at the DROID reset pose, the final frame unmasked).
    """
    return ImageJudge(config)
