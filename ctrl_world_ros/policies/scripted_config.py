"""The behaviour settings of the scripted pickers, and their graded variants.

:class:`ScriptedPolicyConfig` holds what a
:class:`~ctrl_world_ros.policies.scripted.ScriptedPickPolicy` does and how well (grasp
noise, wrong-object choices, retries, heights, speeds, the grasp check, motion and
perception settings). :data:`SCRIPTED_POLICIES` names the graded variants with a known
quality order: ``picker_expert``; ``picker_sloppy`` (Gaussian grasp-position errors, so
grasps miss more often); ``picker_confused`` (takes a wrong-colour block with some
probability; with a referring instruction another of the candidate blocks);
``picker_poor`` (both, and no retry).
"""

from dataclasses import dataclass, field
import math
from types import MappingProxyType
from typing import Mapping, Tuple

from ctrl_world_ros.policies.motion import MotionConfig
from ctrl_world_ros.policies.perception import PerceptionConfig

SUPPORTED_TASKS = ('pick_place', 'place_on_towel', 'push_to_region', 'stack',
                   'pick_place_size', 'pick_place_spatial', 'pick_place_unseen')
"""Tasks the scripted policies can do (the simulator's tasks)."""


@dataclass(frozen=True)
class ScriptedPolicyConfig:
    """Behaviour and quality of a :class:`ScriptedPickPolicy`.

    Attributes:
        chunk: actions per :meth:`ScriptedPickPolicy.infer` call.
        grasp_noise: standard deviation of a Gaussian grasp-position error along the
            fingers' closing axis, m (0: none); grasps miss when it puts a finger on the
            block. Pushes get it in both x and y.
        grasp_noise_lateral: standard deviation of the error across the closing axis
            (along the finger pads), m: the block is still grasped, off-centre.
        wrong_object_probability: probability of taking a wrong-colour block.
        max_retries: grasp attempts after a failed one.
        approach_height: height of the grasp point above the grasp height before the
            descent, m.
        grasp_height: grasp-point height when closing, m (above the table).
        lift_height: grasp-point height while carrying, m.
        place_clearance: gap between the held block's bottom and the surface it is put
            on when the gripper opens, m.
        descend_speed: grasp-point speed limit while descending and lowering, m/s.
        push_speed: grasp-point speed limit while pushing, m/s.
        close_steps: control steps the gripper gets to close.
        release_steps: control steps the gripper gets to open.
        grasp_check_region: wrist-image region (u0, v0, u1, v1 as fractions) between the
            fingers that a held block fills.
        grasp_check_fraction: fraction of that region of the target's colour that
            counts as a grasp.
        assume_held_when_unseen: a grasp check that sees the target's colour nowhere in
            the wrist image is inconclusive and passes (e.g. washed-out imagined colours);
            False: it fails.
        refine_in_wrist: refine the target's position and yaw in the wrist view.
        refine_radius: largest correction of the target's position by the wrist view, m.
        phase_timeout: control steps before a motion phase gives up on its goal.
        locate_attempts: chunks to look for the objects before giving up.
        go_home: return to the reset pose at the end (leaves the views clear).
        motion: Cartesian gains and limits.
        perception: colour thresholds and view fusion.

    """

    chunk: int = 8
    grasp_noise: float = 0.0
    grasp_noise_lateral: float = 0.0
    wrong_object_probability: float = 0.0
    max_retries: int = 1
    approach_height: float = 0.09
    grasp_height: float = 0.03
    lift_height: float = 0.17
    place_clearance: float = 0.012
    descend_speed: float = 0.18
    push_speed: float = 0.12
    close_steps: int = 14
    release_steps: int = 18
    grasp_check_region: Tuple[float, float, float, float] = (0.42, 0.6, 0.58, 0.92)
    grasp_check_fraction: float = 0.25
    assume_held_when_unseen: bool = True
    refine_in_wrist: bool = True
    refine_radius: float = 0.05
    phase_timeout: int = 75
    locate_attempts: int = 3
    go_home: bool = True
    motion: MotionConfig = field(default_factory=MotionConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)

    def __post_init__(self) -> None:
        """Validate every field (errors name the field and quote the value)."""
        for name in ('chunk', 'max_retries', 'close_steps', 'release_steps',
                     'phase_timeout', 'locate_attempts'):
            value = getattr(self, name)
            low = 0 if name == 'max_retries' else 1
            if isinstance(value, bool) or not isinstance(value, int) or not (
                    low <= value <= 1000):
                raise ValueError(f'{name} must be an int in [{low}, 1000], got {value!r}')
        ranges = {'grasp_noise': (0.0, 0.2), 'grasp_noise_lateral': (0.0, 0.2),
                  'wrong_object_probability': (0.0, 1.0),
                  'approach_height': (0.02, 0.3), 'grasp_height': (0.0, 0.1),
                  'lift_height': (0.05, 0.4), 'place_clearance': (0.0, 0.1),
                  'descend_speed': (0.01, 1.0), 'push_speed': (0.01, 1.0),
                  'grasp_check_fraction': (0.0, 1.0), 'refine_radius': (0.0, 0.2)}
        for name, (low, high) in ranges.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and low <= value <= high):
                raise ValueError(f'{name} must be in [{low}, {high}], got {value!r}')
        region = tuple(self.grasp_check_region)
        if len(region) != 4 or not (0.0 <= region[0] < region[2] <= 1.0
                                    and 0.0 <= region[1] < region[3] <= 1.0):
            raise ValueError(f'grasp_check_region must be (u0, v0, u1, v1) fractions with '
                             f'u0 < u1 and v0 < v1, got {self.grasp_check_region!r}')
        object.__setattr__(self, 'grasp_check_region', tuple(float(v) for v in region))
        for name in ('assume_held_when_unseen', 'refine_in_wrist', 'go_home'):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f'{name} must be a bool, got {getattr(self, name)!r}')
        if not isinstance(self.motion, MotionConfig):
            raise ValueError(f'motion must be a MotionConfig, got {self.motion!r}')
        if not isinstance(self.perception, PerceptionConfig):
            raise ValueError(f'perception must be a PerceptionConfig, got {self.perception!r}')


SCRIPTED_POLICIES: Mapping[str, ScriptedPolicyConfig] = MappingProxyType({
    'picker_expert': ScriptedPolicyConfig(),
    'picker_sloppy': ScriptedPolicyConfig(grasp_noise=0.035, grasp_noise_lateral=0.01),
    'picker_confused': ScriptedPolicyConfig(wrong_object_probability=0.65),
    'picker_poor': ScriptedPolicyConfig(grasp_noise=0.04, grasp_noise_lateral=0.012,
                                        wrong_object_probability=0.8,
                                        max_retries=0),
})
"""The graded scripted policies by name, best first (read-only)."""
