"""Scripted image-based policies of the simulator's tasks, in graded quality.

:class:`ScriptedPickPolicy` acts from what a DROID robot offers (the camera images, the
joints and the exterior cameras' calibration; :mod:`ctrl_world_ros.policies.base`), so it
runs unchanged on the simulator and in a world model. It is a state machine:

- pick-and-place tasks (``pick_place``, ``stack``, ``place_on_towel`` and the downstream
  ``pick_place_spatial``, ``pick_place_size``, ``pick_place_unseen``): localise the target
  block (for "the block on the left" or "the larger red block", the one
  :func:`ctrl_world_ros.policies.referring.resolve_target` picks) and the goal in the
  exterior views (at the start, while the arm is clear), move
  above the target, refine its position and yaw in the wrist view, descend, close, lift,
  check the grasp in the wrist view (the target's colour fills the space between the
  fingers), carry over the goal, lower, open, retreat and go back to the reset pose; a
  failed grasp is retried once (re-localised in the wrist view);
- ``push_to_region``: localise the block and the square marker, go behind the block with
  the gripper closed, push it along the line to the marker's centre, retreat, go home.

Each :meth:`~ScriptedPickPolicy.infer` returns a chunk (default 8 actions, as openpi's
open-loop horizon); within a chunk the joints are predicted with the robot's calibrated
response (:mod:`ctrl_world_ros.policies.motion`), and the next call replans from the
measured joints and the new images.

Its settings and the graded variants with a known quality order (:data:`SCRIPTED_POLICIES`)
are in :mod:`ctrl_world_ros.policies.scripted_config`; :func:`make_scripted_policy` builds
one by name with a seeded generator.
"""

from dataclasses import replace
import math
from typing import List, Optional, Tuple
import zlib

import numpy as np

from ctrl_world_ros.policies.base import ACTION_DIM, Policy, PolicyObservation
from ctrl_world_ros.policies.instructions import (
    BLOCK_GOAL, parse_instruction, ParsedInstruction)
from ctrl_world_ros.policies.motion import MotionController, yaw_of
from ctrl_world_ros.policies.perception import (
    EXTERIOR_VIEWS, ObjectEstimate, Perception, WRIST_VIEW)
from ctrl_world_ros.policies.referring import BLOCK_NAMES, find_blocks, resolve_target
from ctrl_world_ros.policies.scripted_config import (
    SCRIPTED_POLICIES, ScriptedPolicyConfig, SUPPORTED_TASKS)
from ctrl_world_ros.robot.description import ARM_DOF, DROID_RESET_POSE
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS


# Phases.
_LOCATE = 'locate'
_APPROACH = 'approach'
_DESCEND = 'descend'
_CLOSE = 'close'
_LIFT = 'lift'
_CHECK = 'check'
_CARRY = 'carry'
_LOWER = 'lower'
_RELEASE = 'release'
_RETREAT = 'retreat'
_BEHIND = 'behind'
_PUSH_DOWN = 'push_down'
_PUSH = 'push'
_HOME = 'home'
_DONE = 'done'

REFINED_EVENT = 'refined in the wrist view'
"""The event of a wrist refinement (then ': X Y', the target in the base frame, m)."""

_REACHED = {_APPROACH: 0.012, _DESCEND: 0.006, _LIFT: 0.03, _CARRY: 0.015, _LOWER: 0.01,
            _RETREAT: 0.03, _BEHIND: 0.015, _PUSH_DOWN: 0.008, _PUSH: 0.008}
_HOME_TOLERANCE = 0.08
_REFINE_RADIUS = 0.04
_BOWL_RIM = 0.05
_TOWEL_TOP = 0.004
_GRIP_DEPTH = 0.03
_PUSH_BACKOFF = 0.05
_PUSH_CONTACT = 0.035
_PUSH_OVERSHOOT = 0.01
_PUSH_LEAD = 0.05


class ScriptedPickPolicy(Policy):
    """An image-based scripted policy of the simulator's tasks (see the module doc).

    Needs in each observation: the 'exterior_1' and 'exterior_2' images with their
    calibration, the 'wrist' image (for the refinement and the grasp check), the joints
    and the instruction. Images of any size work (calibration is rescaled to them).

    Args:
        config: behaviour and quality.
        seed: seed of the grasp noise and the wrong-object choice; each episode draws
            from ``numpy.random.default_rng((seed, crc32(instruction), n))`` for its
            n-th reset, so that tasks and episodes are independent but reproducible.
        name: the policy's name (for logs).

    """

    def __init__(self, config: ScriptedPolicyConfig = ScriptedPolicyConfig(), seed: int = 0,
                 name: str = 'scripted') -> None:
        """Build the perception and motion parts."""
        if not isinstance(config, ScriptedPolicyConfig):
            raise ValueError(f'config must be a ScriptedPolicyConfig, got {config!r}')
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f'seed must be an int >= 0, got {seed!r}')
        self._config = config
        self._seed = int(seed)
        self._resets = 0
        self.name = str(name)
        self._motion = MotionController(config.motion)
        self._perception = Perception(config.perception, self._motion.kinematics)
        self.reset('')

    # -- state ----------------------------------------------------------------------

    @property
    def config(self) -> ScriptedPolicyConfig:
        """Return the configuration."""
        return self._config

    @property
    def phase(self) -> str:
        """Return the current phase name ('done' at the end)."""
        return self._phase

    @property
    def done(self) -> bool:
        """Return whether the episode's script is over (the runner may stop)."""
        return self._phase == _DONE

    @property
    def events(self) -> Tuple[str, ...]:
        """Return what happened so far (phase changes and decisions), for logs."""
        return tuple(self._events)

    @property
    def task(self) -> Optional[ParsedInstruction]:
        """Return the parsed instruction (None before the first instruction)."""
        return self._parsed

    @property
    def target_color(self) -> Optional[str]:
        """Return the colour of the block the policy goes for (may be a wrong one)."""
        return self._target_color

    def reset(self, instruction: str) -> None:
        """Start an episode of ``instruction``.

        Raises:
            ValueError: the instruction is not one of the supported tasks.

        """
        self._parsed = None
        if instruction:
            parsed = parse_instruction(instruction)
            if parsed.task not in SUPPORTED_TASKS:
                raise ValueError(f'the scripted policy supports {", ".join(SUPPORTED_TASKS)}, '
                                 f'not {parsed.task!r}')
            self._parsed = parsed
        self._rng = np.random.default_rng(
            (self._seed, zlib.crc32(str(instruction).encode('utf-8')), self._resets))
        if instruction:
            self._resets += 1
        self._instruction = instruction
        self._phase = _LOCATE
        self._phase_steps = 0
        self._events: List[str] = []
        self._target_color: Optional[str] = None
        self._referred: Optional[ObjectEstimate] = None
        self._target: Optional[np.ndarray] = None
        self._goal: Optional[np.ndarray] = None
        self._goal_top = 0.0
        self._yaw = 0.0
        self._offset = np.zeros(2)
        self._attempts = 0
        self._locate_tries = 0
        self._refined = False
        self._gripper = 0.0
        self._qd = np.zeros(ARM_DOF)
        self._needs_observation = False
        self._push_direction = np.array([1.0, 0.0])

    def _set_phase(self, phase: str, why: str = '') -> None:
        self._events.append(f'{phase}' + (f' ({why})' if why else ''))
        self._phase = phase
        self._phase_steps = 0

    # -- perception -----------------------------------------------------------------

    def _locate_referred(self, observation: PolicyObservation
                         ) -> Tuple[Optional[ObjectEstimate], Optional[ObjectEstimate]]:
        """Target and goal estimates of a referring instruction ('the block on the left').

        The target is resolved once (:func:`resolve_target`; a confused policy takes
        another of the candidate blocks) and kept while the goal is looked for.
        """
        parsed = self._parsed
        colors = (parsed.target,) if parsed.target else BLOCK_NAMES
        masks = self._perception.view_masks(observation, list(colors) + [parsed.goal_name])
        if self._referred is None:
            blocks = find_blocks(self._perception, observation, colors, masks)
            chosen = resolve_target(parsed, blocks)
            if chosen is not None:
                if self._config.wrong_object_probability > 0 and (
                        self._rng.uniform() < self._config.wrong_object_probability):
                    wrong = [block for block in blocks if block is not chosen]
                    if wrong:
                        chosen = wrong[int(self._rng.integers(len(wrong)))]
                        self._events.append('takes a wrong block')
                self._referred = chosen.estimate
                self._target_color = chosen.color
                self._events.append(f'{parsed.relation} block: the {chosen.color} one '
                                    f'({chosen.size * 100:.1f} cm apparent size)')
        goal = self._perception.locate(observation, parsed.goal_name, masks=masks)
        return self._referred, goal

    def _locate(self, observation: PolicyObservation) -> None:
        parsed = self._parsed
        if parsed.relation:
            target, goal = self._locate_referred(observation)
            names = [f'the {parsed.relation} block', parsed.goal_name]
        else:
            target, goal, names = self._locate_by_color(observation)
        self._located(target, goal, names, observation)

    def _locate_by_color(self, observation: PolicyObservation) -> Tuple[
            Optional[ObjectEstimate], Optional[ObjectEstimate], List[str]]:
        parsed = self._parsed
        if self._target_color is None:
            self._target_color = parsed.target
            if self._config.wrong_object_probability > 0 and (
                    self._rng.uniform() < self._config.wrong_object_probability):
                wrong = [c for c in BLOCK_COLORS if c not in (parsed.target, parsed.goal_color)]
                masks = self._perception.view_masks(observation, wrong)
                seen = [c for c in wrong if self._perception.locate(
                    observation, c, masks=masks) is not None]
                if seen:
                    self._target_color = seen[int(self._rng.integers(len(seen)))]
                    self._events.append(f'takes the {self._target_color} block')
        names = [self._target_color, parsed.goal_name]
        estimates = self._perception.locate_many(observation, names)
        return estimates[names[0]], estimates[names[1]], names

    def _located(self, target: Optional[ObjectEstimate], goal: Optional[ObjectEstimate],
                 names: List[str], observation: PolicyObservation) -> None:
        """Plan from the target and goal estimates (or count a failed look)."""
        parsed = self._parsed
        goal_position = None
        if goal is not None:
            goal_position = goal.position
            if parsed.goal == 'region' or parsed.goal == 'towel':
                footprint = self._perception.footprint(observation, parsed.goal)
                if footprint is not None:
                    goal_position = np.array([*footprint.center, 0.0])
        self._locate_tries += 1
        if target is None or goal_position is None:
            missing = [n for n, e in ((names[0], target), (names[1], goal_position))
                       if e is None]
            if self._locate_tries >= self._config.locate_attempts:
                self._set_phase(_HOME, f'cannot see {", ".join(missing)}')
            return
        self._target = target.position.copy()
        self._goal = np.asarray(goal_position, dtype=np.float64).copy()
        if parsed.goal == BLOCK_GOAL:
            # The triangulated blob centre is about the block's centre: top = 2 z.
            self._goal_top = float(np.clip(2.0 * goal.position[2], 0.035, 0.065))
        self._events.append(f'target at {np.round(self._target, 3).tolist()} '
                            f'({target.confidence:.2f}), goal at '
                            f'{np.round(self._goal, 3).tolist()}')
        if parsed.task == 'push_to_region':
            self._plan_push()
            self._set_phase(_BEHIND)
        else:
            self._new_attempt()
            self._set_phase(_APPROACH)

    def _new_attempt(self) -> None:
        self._attempts += 1
        self._refined = False
        # (along the finger pads, along the closing axis) in the hand frame, m.
        self._offset = self._rng.normal(0.0, 1.0, 2) * np.array(
            [self._config.grasp_noise_lateral, self._config.grasp_noise])

    def _refine(self, observation: PolicyObservation, q: np.ndarray) -> None:
        """Refine the target in the wrist view when the grasp point is above it."""
        if not self._config.refine_in_wrist or WRIST_VIEW not in observation.images:
            self._refined = True
            return
        tcp = self._motion.kinematics.tcp_matrix(q)[:3, 3]
        if np.linalg.norm(tcp[:2] - self._grasp_xy()) > _REFINE_RADIUS:
            return
        estimate = self._perception.locate_in_wrist(observation, self._target_color,
                                                    prior=self._target,
                                                    radius=self._config.refine_radius)
        if estimate is not None:
            self._target[:2] = estimate.position[:2]
            # Of two same-colour blocks, the one at the target (base tasks: the largest).
            prior = self._target if self._parsed.relation else None
            yaw = self._perception.block_yaw_in_wrist(observation, self._target_color,
                                                      prior=prior)
            if yaw is not None:
                now = yaw_of(self._motion.kinematics.tcp_matrix(q)[:3, :3])
                candidates = yaw + np.arange(-4, 5) * math.pi / 2
                self._yaw = float(candidates[np.argmin(np.abs(candidates - now))])
            self._events.append(f'{REFINED_EVENT}: {self._target[0]:.4f} {self._target[1]:.4f}')
        self._refined = True

    def _grasp_held(self, observation: PolicyObservation) -> bool:
        if WRIST_VIEW not in observation.images:
            return True
        fraction = self._perception.wrist_fraction(observation, self._target_color,
                                                   self._config.grasp_check_region)
        held = fraction >= self._config.grasp_check_fraction
        note = ''
        if not held and self._config.assume_held_when_unseen and not (
                self._perception.seen_in_wrist(observation, self._target_color)):
            held, note = True, ' (not seen at all: assumed held)'
        self._events.append(f'grasp check: {fraction:.2f} of the fingers region is '
                            f'{self._target_color}{note}')
        return held

    def _perceive(self, observation: PolicyObservation) -> None:
        q = observation.joint_position
        if self._phase == _LOCATE:
            self._locate(observation)
        if self._phase == _APPROACH and self._target is not None:
            self._refine(observation, q)
        if self._phase == _CHECK:
            if self._grasp_held(observation):
                self._set_phase(_CARRY)
            elif self._attempts <= self._config.max_retries:
                self._gripper = 0.0
                estimate = self._perception.locate_in_wrist(
                    observation, self._target_color, prior=self._target)
                if estimate is None:
                    estimate = self._perception.locate(observation, self._target_color,
                                                       prior=self._target)
                if estimate is not None:
                    self._target[:2] = estimate.position[:2]
                self._new_attempt()
                self._set_phase(_APPROACH, 'grasp failed: retry')
            else:
                self._gripper = 0.0
                self._set_phase(_RETREAT, 'grasp failed')

    # -- motion ---------------------------------------------------------------------

    def _grasp_xy(self) -> np.ndarray:
        # The hand's x axis (along the pads) and y axis (closing) in the base at the yaw.
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        return self._target[:2] + self._offset[0] * np.array([c, s]) + (
            self._offset[1] * np.array([s, -c]))

    def _place_height(self) -> float:
        goal = self._parsed.goal
        if goal == 'bowl':
            surface = _BOWL_RIM + 0.01
        elif goal == 'towel':
            surface = _TOWEL_TOP
        else:
            surface = self._goal_top
        return surface + _GRIP_DEPTH + self._config.place_clearance

    def _plan_push(self) -> None:
        offset = self._goal[:2] - self._target[:2]
        norm = float(np.linalg.norm(offset))
        self._push_direction = offset / norm if norm > 1e-6 else np.array([1.0, 0.0])
        self._offset = self._rng.normal(0.0, 1.0, 2) * self._config.grasp_noise
        angle = math.atan2(self._push_direction[1], self._push_direction[0]) + math.pi / 2
        candidates = angle + np.arange(-4, 5) * math.pi
        self._yaw = float(candidates[np.argmin(np.abs(candidates))])
        self._gripper = 1.0

    def _goal_of(self, phase: str, tcp: np.ndarray) -> Tuple[np.ndarray, Optional[float]]:
        """Grasp-point goal [3] and speed limit (None: default) of a motion phase."""
        config = self._config
        if phase == _APPROACH:
            xy = self._grasp_xy()
            return np.array([xy[0], xy[1], config.grasp_height + config.approach_height]), None
        if phase in (_DESCEND, _CLOSE):
            xy = self._grasp_xy()
            return np.array([xy[0], xy[1], config.grasp_height]), config.descend_speed
        if phase in (_LIFT, _RETREAT):
            return np.array([tcp[0], tcp[1], config.lift_height]), None
        if phase == _CARRY:
            return np.array([self._goal[0], self._goal[1], config.lift_height]), None
        if phase in (_LOWER, _RELEASE):
            return (np.array([self._goal[0], self._goal[1], self._place_height()]),
                    config.descend_speed)
        start = self._target[:2] + self._offset - self._push_direction * (
            _PUSH_CONTACT + _PUSH_BACKOFF)
        if phase == _BEHIND:
            return np.array([start[0], start[1], config.grasp_height + config.approach_height]), \
                None
        if phase == _PUSH_DOWN:
            return np.array([start[0], start[1], config.grasp_height]), config.descend_speed
        # Aim past the end of the push, so that the speed stays up against the block's
        # friction; the push ends when the grasp point passes the end (see _advance).
        end = self._push_end() + self._push_direction * _PUSH_LEAD
        return np.array([end[0], end[1], config.grasp_height]), config.push_speed

    def _push_end(self) -> np.ndarray:
        return self._goal[:2] + self._offset - self._push_direction * (
            _PUSH_CONTACT - _PUSH_OVERSHOOT)

    def _advance(self, phase: str, error: float, q: np.ndarray) -> None:
        """Move on from a phase whose goal is ``error`` m away (predicted)."""
        timeout = self._phase_steps > self._config.phase_timeout
        reached = error < _REACHED.get(phase, 0.02)
        if phase == _PUSH:
            tcp = self._motion.kinematics.tcp_matrix(q)[:3, 3]
            reached = float(np.dot(tcp[:2] - self._push_end(), self._push_direction)) >= 0.0
        why = 'timeout' if timeout and not reached else ''
        if phase == _APPROACH and (reached or timeout):
            if not self._refined and not timeout:
                # Above the target: look at it in the wrist view before descending.
                self._needs_observation = True
                return
            self._set_phase(_DESCEND, why)
        elif phase == _DESCEND and (reached or timeout):
            self._set_phase(_CLOSE, why)
        elif phase == _CLOSE and self._phase_steps >= self._config.close_steps:
            self._set_phase(_LIFT)
        elif phase == _LIFT and (reached or timeout):
            self._set_phase(_CHECK)
            self._needs_observation = True
        elif phase == _CARRY and (reached or timeout):
            self._set_phase(_LOWER, why)
        elif phase == _LOWER and (reached or timeout):
            self._gripper = 0.0
            self._set_phase(_RELEASE, why)
        elif phase == _RELEASE and self._phase_steps >= self._config.release_steps:
            self._set_phase(_RETREAT)
        elif phase == _RETREAT and (reached or timeout):
            self._set_phase(_HOME if self._config.go_home else _DONE, why)
        elif phase == _BEHIND and (reached or timeout):
            self._set_phase(_PUSH_DOWN, why)
        elif phase == _PUSH_DOWN and (reached or timeout):
            self._set_phase(_PUSH, why)
        elif phase == _PUSH and (reached or self._phase_steps > 3 * self._config.phase_timeout):
            self._set_phase(_RETREAT)
        elif phase == _HOME and (np.max(np.abs(q - DROID_RESET_POSE)) < _HOME_TOLERANCE
                                 or timeout):
            self._set_phase(_DONE)

    def _action(self, q: np.ndarray) -> np.ndarray:
        """One action [7 command + gripper] from predicted joints q [7] (advances phases)."""
        phase = self._phase
        if phase in (_LOCATE, _CHECK, _DONE) or self._needs_observation:
            return np.zeros(ARM_DOF)
        self._phase_steps += 1
        if phase == _HOME:
            self._advance(phase, 0.0, q)
            return self._motion.command_to_joints(q, DROID_RESET_POSE)
        tcp = self._motion.kinematics.tcp_matrix(q)[:3, 3]
        goal, _ = self._goal_of(phase, tcp)
        self._advance(phase, float(np.linalg.norm(goal - tcp)), q)
        if self._needs_observation or self._phase in (_CHECK, _DONE):
            return np.zeros(ARM_DOF)
        if self._phase == _HOME:
            return self._motion.command_to_joints(q, DROID_RESET_POSE)
        if self._phase == _CLOSE:
            self._gripper = 1.0
        goal, speed = self._goal_of(self._phase, tcp)
        return self._motion.command_towards(q, goal, self._yaw, speed)

    # -- the policy interface -------------------------------------------------------

    def infer(self, observation: PolicyObservation) -> np.ndarray:
        """Return the next chunk [chunk, 8]: DROID-normalised velocities and the gripper.

        Raises:
            ValueError: no instruction (reset first, or one in the observation), or an
                observation without the exterior views' images and calibration.

        """
        if self._parsed is None:
            if not observation.instruction:
                raise ValueError('the scripted policy needs an instruction: call reset() or '
                                 'pass it in the observation')
            self.reset(observation.instruction)
        missing = [view for view in EXTERIOR_VIEWS
                   if view not in observation.images or view not in observation.calibration]
        if missing:
            raise ValueError(f'the scripted policy needs images and calibration of '
                             f'{", ".join(EXTERIOR_VIEWS)}; missing {", ".join(missing)}')
        self._needs_observation = False
        self._perceive(observation)
        q = np.array(observation.joint_position, dtype=np.float64)
        qd = self._qd
        actions = np.zeros((self._config.chunk, ACTION_DIM))
        for k in range(self._config.chunk):
            command = self._action(q)
            actions[k, :ARM_DOF] = command
            actions[k, ARM_DOF] = self._gripper
            q, qd = self._motion.response.predict(q, qd, command)
        self._qd = qd
        return actions


def make_scripted_policy(name: str, seed: int = 0) -> Policy:
    """Return the graded scripted policy ``NAME[@CHUNK]`` of :data:`SCRIPTED_POLICIES`, seeded.

    ``@CHUNK`` sets the actions per inference (default: the config's 8); 15 matches the
    world model's 1-s chunk, so an imagined episode needs half the predictions.

    Raises:
        ValueError: unknown name (the message lists the names) or a bad chunk length.

    """
    base, separator, chunk = name.partition('@')
    if base not in SCRIPTED_POLICIES:
        raise ValueError(f'unknown scripted policy {base!r} (choices: '
                         f'{", ".join(SCRIPTED_POLICIES)})')
    config = SCRIPTED_POLICIES[base]
    if separator:
        if not chunk.isdigit():
            raise ValueError(f'scripted policy chunk must be an integer, got {name!r}')
        config = replace(config, chunk=int(chunk))
    return ScriptedPickPolicy(config, int(seed), name=f'scripted:{name}')
