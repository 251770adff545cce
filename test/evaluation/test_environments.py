import numpy as np
import pytest

from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.episode_writer import EpisodeWriter
from ctrl_world_ros.evaluation.environments import (
    ImaginedEnvironment, scene_start, SimEnvironment)
from ctrl_world_ros.evaluation.policy_eval import open_world_model
from ctrl_world_ros.policies.registry import HoldPolicy, JointInterpolationPolicy
from ctrl_world_ros.policies.runtime import PolicyAgent, run_episode, Stage
from ctrl_world_ros.robot.camera import VIEWS
from ctrl_world_ros.rollout.settings import ImaginationSettings
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv

TARGET = [0.2, -0.5, 0.1, -2.3, 0.1, 2.0, 0.6]


class Watching(PolicyAgent):
    """A policy agent that keeps the observations it was given."""

    def __init__(self, policy):
        super().__init__(policy)
        self.seen = []

    def act(self, observation):
        self.seen.append(observation)
        return super().act(observation)


@pytest.fixture(scope='module')
def sim():
    env = DroidSimEnv(DroidSimConfig(image_height=48, image_width=80))
    yield env
    env.close()


def _opener(path, opened):
    def open_writer(instruction):
        opened.append(instruction)
        return EpisodeWriter(path, EpisodeMetadata(model_name='test', instruction=instruction),
                             overwrite=True)
    return open_writer


def _topic_counts(path):
    with EpisodeReader(path) as reader:
        return {name: info.message_count for name, info in reader.topics().items()}


def test_the_simulator_runs_a_prelude_then_the_policy_and_records_every_step(sim, tmp_path):
    opened = []
    environment = SimEnvironment(sim, 'pick_place', 3, 'pick up the red block',
                                 _opener(tmp_path / 'sim.mcap', opened))
    prelude = Watching(JointInterpolationPolicy(TARGET, steps=10, chunk=10))
    policy = Watching(HoldPolicy(chunk=15))
    starts = run_episode(environment, [Stage(prelude, 10), Stage(policy, 20)])
    environment.writer.close()
    assert starts == [0, 10] and environment.steps == 30
    assert opened == ['pick up the red block']
    assert environment.task_instruction != 'pick up the red block'  # the task's own words
    assert environment.start.source == 'sim:pick_place:3'
    assert [o.step for o in prelude.seen] == [0] and [o.step for o in policy.seen] == [10, 25]
    seen = policy.seen[0]
    assert seen.instruction == 'pick up the red block' and sorted(seen.calibration) == sorted(
        environment.calibration)
    assert seen.images['wrist'].shape == (48, 80, 3)
    np.testing.assert_array_equal(environment.first_images['wrist'],
                                  prelude.seen[0].images['wrist'])
    counts = _topic_counts(tmp_path / 'sim.mcap')
    assert counts[T.ACTION] == 30 and counts[T.JOINT_STATES] == 31  # first frame + 30 steps
    assert counts[T.INSTRUCTION] == 1


def test_an_unrecorded_simulator_episode_writes_nothing(sim):
    environment = SimEnvironment(sim, 'stack', 0)
    assert run_episode(environment, [Stage(PolicyAgent(HoldPolicy()), 5)]) == [0]
    assert environment.writer is None and environment.steps == 5
    assert environment.instruction == environment.task_instruction


def test_the_world_model_imagines_each_chunk_in_engine_chunks_and_records_it(sim, tmp_path):
    observation = sim.reset(task='pick_place', seed=1)
    start = scene_start(observation, 'pick_place', 1, sim.rig_calibration())
    imagination = ImaginationSettings(model='random:tiny')
    engine, loaded = open_world_model(imagination, log=lambda text: None)
    size = (loaded.model.config.view_height, loaded.model.config.view_width, 3)
    opened = []
    environment = ImaginedEnvironment(engine, imagination, start, 1, sim.calibration(),
                                      open_writer=_opener(tmp_path / 'imagined.mcap', opened))
    policy = Watching(JointInterpolationPolicy(TARGET, steps=20, chunk=20))
    assert run_episode(environment, [Stage(policy, 25)]) == [0]
    environment.writer.close()
    assert environment.steps == 25 and opened == [start.instruction]
    assert [o.step for o in policy.seen] == [0, 20]  # chunks of 20: engine chunks 15 + 5
    assert policy.seen[1].images['wrist'].shape == size  # the model's frames
    np.testing.assert_array_equal(environment.first_images['wrist'],
                                  policy.seen[0].images['wrist'])
    assert sorted(environment.images) == sorted(VIEWS)
    assert np.abs(policy.seen[1].joint_position - policy.seen[0].joint_position).max() > 0.05
    counts = _topic_counts(tmp_path / 'imagined.mcap')
    assert counts[T.ACTION] == 25 and counts[T.JOINT_STATES] == 26
