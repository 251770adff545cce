"""The episode runner: one loop (reset, observe, act, apply until done) for every robot.

After the openpi client runtime's Environment / Agent / Runtime split:

- an :class:`Environment` is what the loop drives: it starts an episode (``reset``,
  returning its instruction), counts its control steps (``steps``), gives the policy's
  observation (``observe``) and executes a chunk of actions (``apply``). The simulator
  and the world model (``evaluation/environments.py``) and the ROS robot of the policy
  client node (``ros/policy_client_robot.py``, whose stream mode paces each chunk to the
  clock) are environments.
- an :class:`Agent` chooses the actions; :class:`PolicyAgent` runs a
  :class:`~ctrl_world_ros.policies.base.Policy` with checked, DROID-normalised actions.
- :func:`run_episode` resets the environment and the agents and drives each
  :class:`Stage` in turn (e.g. an arm prelude, then the policy) with its own step
  budget; :func:`drive` is the loop of one stage.
"""

import abc
from dataclasses import dataclass
from typing import Callable, List, Optional, Sequence

import numpy as np

from ctrl_world_ros.policies.base import check_action_chunk, Policy, PolicyObservation
from ctrl_world_ros.robot.actions import ARM_DOF, normalize_joint_velocity


class Environment(abc.ABC):
    """A robot the runner drives, one episode at a time (15 Hz control steps)."""

    @abc.abstractmethod
    def reset(self) -> str:
        """Start an episode; return the instruction the agents are told."""

    @property
    @abc.abstractmethod
    def steps(self) -> int:
        """Return the control steps run since the episode started."""

    @abc.abstractmethod
    def observe(self) -> PolicyObservation:
        """Return the observation the next actions are chosen from."""

    @abc.abstractmethod
    def apply(self, actions: np.ndarray) -> None:
        """Execute actions [N, 8] (7 DROID joint velocities, gripper), one per step."""


class Agent(abc.ABC):
    """Chooses the next actions of an episode from its observations."""

    def reset(self, instruction: str) -> None:
        """Start an episode with ``instruction`` (default: nothing to do)."""

    @abc.abstractmethod
    def act(self, observation: PolicyObservation) -> np.ndarray:
        """Return the next actions, float [N, 8], N >= 1."""

    @property
    def done(self) -> bool:
        """Return True when the agent has finished its episode (default: never)."""
        return False


class PolicyAgent(Agent):
    """A policy as an agent: checked actions, velocities DROID-normalised, gripper in [0, 1].

    It is done when the policy says so (``policy.done``, for policies that have it).
    """

    def __init__(self, policy: Policy):
        """Run ``policy`` (not closed here: its owner closes it)."""
        self.policy = policy

    def reset(self, instruction: str) -> None:
        """Reset the policy."""
        self.policy.reset(instruction)

    def act(self, observation: PolicyObservation) -> np.ndarray:
        """Return the policy's actions [N, 8], normalised as DROID does and clipped."""
        actions = check_action_chunk(self.policy.infer(observation), self.policy.name)
        actions[:, :ARM_DOF] = normalize_joint_velocity(actions[:, :ARM_DOF])
        actions[:, ARM_DOF] = np.clip(actions[:, ARM_DOF], 0.0, 1.0)
        return actions

    @property
    def done(self) -> bool:
        """Return the policy's ``done`` (False for policies without one)."""
        return bool(getattr(self.policy, 'done', False))


@dataclass(frozen=True)
class Stage:
    """One agent's part of an episode.

    Attributes:
        agent: what chooses the actions.
        max_steps: its step budget, counted from where it takes over (15 steps = 1 s;
            None: until the agent is done or the environment raises).

    """

    agent: Agent
    max_steps: Optional[int] = None


def drive(environment: Environment, agent: Agent, max_steps: Optional[int] = None,
          horizon: Optional[int] = None) -> int:
    """Run ``agent`` in ``environment`` until ``max_steps`` more steps or it is done.

    Each turn observes, asks the agent for actions, keeps the first ``horizon`` of them
    (None: all) and no more than the budget left, and applies them. Returns the steps run.
    """
    first = environment.steps
    end = None if max_steps is None else first + max_steps
    while True:
        step = environment.steps
        if (end is not None and step >= end) or agent.done:
            return step - first
        actions = agent.act(environment.observe())
        if horizon:
            actions = actions[:horizon]
        if end is not None:
            actions = actions[:end - step]
        environment.apply(actions)


def run_episode(environment: Environment, stages: Sequence[Stage],
                horizon: Optional[int] = None,
                started: Optional[Callable[[str], None]] = None) -> List[int]:
    """Run one episode: reset the environment and every stage's agent, drive the stages.

    Args:
        environment: the robot.
        stages: the agents in turn, each with its budget (see :func:`drive`).
        horizon: actions executed per inference at most (None: the whole chunk).
        started: called with the instruction once everything is reset.

    Returns:
        The step each stage took over at.

    """
    instruction = environment.reset()
    for stage in stages:
        stage.agent.reset(instruction)
    if started is not None:
        started(instruction)
    starts = []
    for stage in stages:
        starts.append(environment.steps)
        drive(environment, stage.agent, stage.max_steps, horizon)
    return starts
