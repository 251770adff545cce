import numpy as np
import pytest

from ctrl_world_ros.policies.base import Policy, PolicyObservation
from ctrl_world_ros.policies.registry import HoldPolicy, joint_step, JointInterpolationPolicy
from ctrl_world_ros.policies.runtime import (
    Agent, drive, Environment, PolicyAgent, run_episode, Stage)
from ctrl_world_ros.robot.description import DROID_RESET_POSE

TARGET = np.array(DROID_RESET_POSE, float) + 0.2


class ResponseArm(Environment):
    """An arm that moves by the policies' response model (``joint_step``) each step."""

    def __init__(self, instruction='stack the blocks'):
        self.instruction = instruction
        self.chunks = []
        self.events = []

    def reset(self):
        self.events.append('environment reset')
        self.joints = np.array(DROID_RESET_POSE, float)
        self.gripper = 0.0
        self._steps = 0
        return self.instruction

    @property
    def steps(self):
        return self._steps

    def observe(self):
        return PolicyObservation(images={}, joint_position=self.joints,
                                 gripper_position=self.gripper, instruction=self.instruction,
                                 step=self._steps)

    def apply(self, actions):
        self.chunks.append(np.array(actions))
        for action in actions:
            self.joints = self.joints + joint_step(action[:7])
            self.gripper = float(action[7])
            self._steps += 1


class Recording(PolicyAgent):
    """A policy agent that notes its resets and the steps it was asked at."""

    def __init__(self, policy, events):
        super().__init__(policy)
        self.events = events
        self.asked_at = []

    def reset(self, instruction):
        self.events.append(f'{self.policy.name} reset: {instruction}')
        super().reset(instruction)

    def act(self, observation):
        self.asked_at.append(observation.step)
        return super().act(observation)


class Wild(Policy):
    """Returns velocities beyond DROID's range and a gripper beyond [0, 1]; done after two."""

    name = 'wild'

    def __init__(self):
        self.calls = 0

    @property
    def done(self):
        return self.calls >= 2

    def infer(self, observation):
        self.calls += 1
        actions = np.zeros((3, 8))
        actions[:, 0] = 4.0
        actions[:, 1] = -2.0
        actions[:, 7] = 1.5
        return actions


def test_an_episode_resets_everything_then_runs_each_stage_for_its_own_budget():
    arm = ResponseArm()
    prelude = Recording(JointInterpolationPolicy(TARGET, steps=15, chunk=10), arm.events)
    hold = Recording(HoldPolicy(chunk=15), arm.events)
    instructions = []
    starts = run_episode(arm, [Stage(prelude, 15), Stage(hold, 20)],
                         started=lambda text: instructions.append(text))
    assert arm.events == ['environment reset', 'joints reset: stack the blocks',
                          'hold reset: stack the blocks']
    assert instructions == ['stack the blocks']
    assert starts == [0, 15] and arm.steps == 35
    assert [len(chunk) for chunk in arm.chunks] == [10, 5, 15, 5]  # cut to each budget
    assert prelude.asked_at == [0, 10] and hold.asked_at == [15, 30]
    assert np.abs(arm.joints - TARGET).max() < 0.5 * 0.2  # the prelude moved the arm
    np.testing.assert_array_equal(np.concatenate(arm.chunks[2:])[:, :7], 0.0)


def test_the_horizon_keeps_the_first_actions_of_each_chunk():
    arm = ResponseArm()
    arm.reset()
    assert drive(arm, PolicyAgent(HoldPolicy(chunk=15)), max_steps=10, horizon=4) == 10
    assert [len(chunk) for chunk in arm.chunks] == [4, 4, 2]


def test_a_done_agent_stops_and_actions_are_normalised_as_droid_does():
    arm = ResponseArm()
    arm.reset()
    assert drive(arm, PolicyAgent(Wild())) == 6  # no budget: until the policy is done
    actions = np.concatenate(arm.chunks)
    np.testing.assert_allclose(actions[:, :2], [[1.0, -0.5]] * 6)  # divided by the peak
    np.testing.assert_array_equal(actions[:, 7], 1.0)  # the gripper clipped to [0, 1]


def test_a_budget_spent_or_an_agent_done_at_the_start_runs_nothing():
    arm = ResponseArm()
    arm.reset()
    assert drive(arm, PolicyAgent(HoldPolicy()), max_steps=0) == 0
    wild = Wild()
    wild.calls = 2
    assert drive(arm, PolicyAgent(wild), max_steps=30) == 0
    assert arm.chunks == []


def test_bad_actions_are_refused_with_the_policys_name():
    class Broken(Policy):
        name = 'broken'

        def infer(self, observation):
            return np.zeros((2, 7))

    arm = ResponseArm()
    arm.reset()
    with pytest.raises(ValueError, match=r'broken must return actions of shape \[N, 8\]'):
        drive(arm, PolicyAgent(Broken()), max_steps=5)
    assert arm.chunks == []


def test_an_agent_is_done_never_by_default():
    class Constant(Agent):
        def act(self, observation):
            return np.zeros((7, 8))

    arm = ResponseArm()
    arm.reset()
    assert drive(arm, Constant(), max_steps=16) == 16
    assert [len(chunk) for chunk in arm.chunks] == [7, 7, 2]
