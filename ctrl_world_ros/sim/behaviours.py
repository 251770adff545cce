"""Scripted behaviours for the synthetic dataset: successes, failures and free exploration.

A world model must see what goes wrong as well as what goes right, so the dataset mixes
(DROID's own data holds failed attempts too):

* ``expert``: the task's scripted expert (:class:`ScriptedExpert`), with small action noise;
* ``missed_grasp``: the expert, but the gripper closes on air above the object;
* ``wrong_object``: the expert acting out the episode with a distractor as its target;
* ``drop``: the expert, but the gripper opens while carrying;
* ``explore``: smooth random joint motions with random gripper toggles, no task intent.

Every behaviour reads the simulator state (like the experts) and returns DROID actions
[8] (7 normalised joint velocities + gripper position 0 open .. 1 closed).
"""

from dataclasses import dataclass, replace
import math
from typing import Dict, Optional, Tuple

import numpy as np

from ctrl_world_ros.robot.description import ARM_DOF, DROID_RESET_POSE
from ctrl_world_ros.robot.validation import check_range
from ctrl_world_ros.sim.scripted import ExpertConfig, ScriptedExpert

BEHAVIOURS = ('expert', 'missed_grasp', 'wrong_object', 'drop', 'explore')
"""Names of the behaviours, in the order of :data:`DEFAULT_MIX`."""

DEFAULT_MIX = (0.5, 0.12, 0.12, 0.08, 0.18)
"""Default fraction of the dataset's episodes per behaviour."""

_CARRY_PHASES = ('lift', 'over_goal', 'lower')


@dataclass(frozen=True)
class BehaviourConfig:
    """Noise and timing of the behaviours.

    Attributes:
        action_noise: std of the Gaussian noise on the expert's normalised velocities.
        explore_speed: peak normalised joint velocity of exploration.
        explore_period_s: (min, max) duration of one exploratory motion segment, s.
        explore_range: how far exploration wanders from the reset pose per joint, rad.
        gripper_toggle_prob: per-step probability that exploration toggles the gripper.

    """

    action_noise: float = 0.03
    explore_speed: float = 0.5
    explore_period_s: Tuple[float, float] = (0.6, 2.0)
    explore_range: float = 0.6
    gripper_toggle_prob: float = 0.02

    def __post_init__(self) -> None:
        """Validate the ranges."""
        for name in ('action_noise', 'gripper_toggle_prob'):
            check_range(name, getattr(self, name), 0.0, 1.0)
        for name in ('explore_speed', 'explore_range'):
            if not getattr(self, name) > 0:
                raise ValueError(f'{name} must be > 0, got {getattr(self, name)!r}')
        low, high = self.explore_period_s
        if not 0 < low <= high:
            raise ValueError(f'explore_period_s must be 0 < min <= max, got '
                             f'{self.explore_period_s!r}')


class Behaviour:
    """Base class: one episode's actions; build one after each ``env.reset()``."""

    name = ''

    def act(self) -> np.ndarray:
        """Return the DROID action [8] for the current simulator state."""
        raise NotImplementedError

    @property
    def finished(self) -> bool:
        """Return True when the behaviour has nothing more to do (the episode may end)."""
        return False

    def describe(self) -> Dict[str, str]:
        """Return string facts about the episode for its metadata."""
        return {'behaviour': self.name}


class ExpertBehaviour(Behaviour):
    """The scripted expert with Gaussian action noise (``expert``)."""

    name = 'expert'

    def __init__(self, env, rng: np.random.Generator, config: BehaviourConfig,
                 episode=None) -> None:
        """Plan the expert for the env's episode (or ``episode``)."""
        self._env = env
        self._rng = rng
        self._config = config
        self._expert = ScriptedExpert(env, ExpertConfig(), episode=episode)

    @property
    def finished(self) -> bool:
        """Return True once the expert went through all its waypoints."""
        return self._expert.done

    def _noisy(self, action: np.ndarray) -> np.ndarray:
        action = np.array(action, np.float64)
        if not self._expert.done:
            action[:ARM_DOF] += self._rng.normal(0.0, self._config.action_noise, ARM_DOF)
        action[:ARM_DOF] = np.clip(action[:ARM_DOF], -1.0, 1.0)
        return action

    def act(self) -> np.ndarray:
        """Return the expert's action plus noise."""
        return self._noisy(self._expert.act())

    @property
    def phase(self) -> str:
        """Return the expert's current waypoint name."""
        return self._expert.phase


class MissedGraspBehaviour(ExpertBehaviour):
    """The expert whose gripper closes early, above the object (``missed_grasp``)."""

    name = 'missed_grasp'

    def act(self) -> np.ndarray:
        """Return the expert's action with the gripper closed from the descent on."""
        action = super().act()
        if self.phase in ('descend', 'close'):
            action[ARM_DOF] = 1.0
        return action


class DropBehaviour(ExpertBehaviour):
    """The expert that lets go while carrying (``drop``)."""

    name = 'drop'

    def __init__(self, env, rng: np.random.Generator, config: BehaviourConfig) -> None:
        """Plan the expert and draw how many carrying steps pass before the drop."""
        super().__init__(env, rng, config)
        self._carry_steps = 0
        self._drop_after = int(rng.integers(4, 20))

    def act(self) -> np.ndarray:
        """Return the expert's action with the gripper forced open after the drop."""
        action = super().act()
        if self.phase in _CARRY_PHASES:
            self._carry_steps += 1
        if self._carry_steps > self._drop_after:
            action[ARM_DOF] = 0.0
        return action


def wrong_object_behaviour(env, rng: np.random.Generator,
                           config: BehaviourConfig) -> ExpertBehaviour:
    """Return the expert acting on a distractor instead of the instructed object.

    Falls back to the plain expert when the episode has no distractor.
    """
    episode = env.episode
    others = [name for name in episode.distractors if name != episode.goal]
    if not others:
        return ExpertBehaviour(env, rng, config)
    wrong = str(others[int(rng.integers(len(others)))])
    behaviour = ExpertBehaviour(env, rng, config, episode=replace(episode, target=wrong))
    behaviour.name = 'wrong_object'
    return behaviour


class ExploreBehaviour(Behaviour):
    """Smooth random joint motions and gripper toggles (``explore``).

    The arm moves towards random joint targets within ``explore_range`` of the reset
    pose, one target per segment of random duration, with a smooth (cosine) speed profile.
    """

    name = 'explore'

    def __init__(self, env, rng: np.random.Generator, config: BehaviourConfig) -> None:
        """Draw the first segment."""
        self._env = env
        self._rng = rng
        self._config = config
        self._gripper = 0.0
        self._segment_steps = 0
        self._step = 0
        self._target = DROID_RESET_POSE.copy()
        self._new_segment()

    def _new_segment(self) -> None:
        low, high = self._config.explore_period_s
        self._segment_steps = max(2, int(round(self._rng.uniform(low, high) * 15)))
        self._step = 0
        offset = self._rng.uniform(-1.0, 1.0, ARM_DOF) * self._config.explore_range
        self._target = DROID_RESET_POSE + offset

    def act(self) -> np.ndarray:
        """Return a velocity towards the segment's target and the current gripper."""
        if self._step >= self._segment_steps:
            self._new_segment()
        phase = (self._step + 0.5) / self._segment_steps
        profile = math.sin(math.pi * phase)
        error = self._target - self._env.joint_position()
        scale = np.max(np.abs(error))
        direction = error / scale if scale > 1e-6 else np.zeros(ARM_DOF)
        velocity = direction * self._config.explore_speed * profile
        if self._rng.random() < self._config.gripper_toggle_prob:
            self._gripper = 1.0 - self._gripper
        self._step += 1
        return np.concatenate([np.clip(velocity, -1.0, 1.0), [self._gripper]])


def make_behaviour(name: str, env, rng: np.random.Generator,
                   config: Optional[BehaviourConfig] = None) -> Behaviour:
    """Return behaviour ``name`` for the env's current episode (after ``env.reset``)."""
    config = BehaviourConfig() if config is None else config
    if name == 'expert':
        return ExpertBehaviour(env, rng, config)
    if name == 'missed_grasp':
        return MissedGraspBehaviour(env, rng, config)
    if name == 'wrong_object':
        return wrong_object_behaviour(env, rng, config)
    if name == 'drop':
        return DropBehaviour(env, rng, config)
    if name == 'explore':
        return ExploreBehaviour(env, rng, config)
    raise ValueError(f'unknown behaviour {name!r} (choices: {", ".join(BEHAVIOURS)})')
