"""Scripted image-based policies: motion from joints, configs, graded variants, episodes.

Episodes run on the simulator at the world model's 64x96 (rendered directly, the cheap
size) and one at 192x320; the policy sees only images, joints and the exterior
calibration, the tests read the simulator's ground truth.
"""

from dataclasses import replace

import mujoco
import numpy as np
import pytest

from ctrl_world_ros.policies.base import check_action_chunk, PolicyObservation
from ctrl_world_ros.policies.motion import (
    ArmKinematics, down_rotation, MotionConfig, MotionController, yaw_of)
from ctrl_world_ros.policies.perception import Perception
from ctrl_world_ros.policies.registry import make_policy
from ctrl_world_ros.policies.scripted import make_scripted_policy, ScriptedPickPolicy
from ctrl_world_ros.policies.scripted_config import SCRIPTED_POLICIES, ScriptedPolicyConfig
from ctrl_world_ros.robot.description import DROID_RESET_POSE
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv

MAX_STEPS = 225


@pytest.fixture(scope='module')
def env():
    with DroidSimEnv(DroidSimConfig(render=False, image_height=64, image_width=96)) as sim:
        yield sim


@pytest.fixture(scope='module')
def motion():
    return MotionController()


def _observation(env, instruction=None, images=None) -> PolicyObservation:
    return PolicyObservation(
        images=env.render() if images is None else images,
        joint_position=env.joint_position(), gripper_position=env.gripper_position(),
        instruction=env.episode.instruction if instruction is None else instruction,
        step=env.step_count, calibration=env.calibration())


def _run(env, policy, task, seed, until=None):
    """Run an episode; return the final observation (stops early at phase ``until``)."""
    env.reset(task=task, seed=seed)
    policy.reset(env.episode.instruction)
    while env.step_count < MAX_STEPS and not policy.done:
        if until is not None and policy.phase == until:
            break
        actions = check_action_chunk(policy.infer(_observation(env)))
        assert actions.shape == (policy.config.chunk, 8)
        assert np.all(np.abs(actions[:, :7]) <= 1.0 + 1e-9)
        assert np.all((actions[:, 7] >= 0.0) & (actions[:, 7] <= 1.0))
        for action in actions[:MAX_STEPS - env.step_count]:
            env.step(action)
    return _observation(env)


# -- motion ---------------------------------------------------------------------------


def test_kinematics_match_the_simulator(env, motion):
    env.reset(seed=2)
    kinematics = motion.kinematics
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(np.r_[rng.uniform(-0.5, 0.5, 7), 0.0])
        q = env.joint_position()
        mujoco.mj_forward(env.model, env.data)  # link poses of the current joints
        np.testing.assert_allclose(kinematics.tcp_matrix(q)[:3, 3], env.tcp_position(),
                                   atol=1e-6)
        np.testing.assert_allclose(kinematics.flange_matrix(q)[:3, 3], env.flange_pose()[:3],
                                   atol=1e-6)
    q = env.joint_position()
    jacobian = kinematics.tcp_jacobian(q)
    eps = 1e-6
    for joint in range(7):
        step = np.eye(7)[joint] * eps
        numeric = (kinematics.tcp_matrix(q + step)[:3, 3]
                   - kinematics.tcp_matrix(q - step)[:3, 3]) / (2 * eps)
        np.testing.assert_allclose(jacobian[:3, joint], numeric, atol=1e-6)
    with pytest.raises(ValueError, match='7 finite'):
        kinematics.tcp_matrix(np.zeros(6))
    with pytest.raises(ValueError, match='tcp_offset'):
        ArmKinematics(tcp_offset=-1.0)


def test_response_predicts_the_arm_and_commands_reach_a_goal(env, motion):
    env.reset(seed=0)
    goal, yaw = np.array([0.55, 0.12, 0.08]), 0.4
    qd = np.zeros(7)
    for chunk in range(6):
        q = env.joint_position()
        predicted, qd_chunk = q.copy(), qd
        commands = []
        for _ in range(8):
            command = motion.command_towards(predicted, goal, yaw)
            commands.append(command)
            predicted, qd_chunk = motion.response.predict(predicted, qd_chunk, command)
        for command in commands:
            env.step(np.r_[command, 0.0])
        qd = qd_chunk
        # Open-loop prediction over a chunk within a centimetre at the grasp point.
        error = np.linalg.norm(motion.kinematics.tcp_matrix(predicted)[:3, 3]
                               - env.tcp_position())
        assert error < 0.01, (chunk, error)
    tcp = motion.kinematics.tcp_matrix(env.joint_position())
    assert np.linalg.norm(tcp[:3, 3] - goal) < 0.01
    assert abs(yaw_of(tcp[:3, :3]) - yaw) < 0.03
    np.testing.assert_allclose(tcp[:3, :3][:, 2], down_rotation(yaw)[:, 2], atol=0.03)
    # Back home in joint space.
    for _ in range(40):
        env.step(np.r_[motion.command_to_joints(env.joint_position(), DROID_RESET_POSE), 0.0])
    assert np.max(np.abs(env.joint_position() - DROID_RESET_POSE)) < 0.05


def test_motion_config_validation():
    with pytest.raises(ValueError, match='max_speed'):
        MotionConfig(max_speed=0.0)
    with pytest.raises(ValueError, match='config must be a MotionConfig'):
        MotionController(config='fast')


# -- configs and the registry ----------------------------------------------------------


@pytest.mark.parametrize('kwargs, message', [
    ({'chunk': 0}, 'chunk'),
    ({'grasp_noise': -0.01}, 'grasp_noise'),
    ({'wrong_object_probability': 1.5}, 'wrong_object_probability'),
    ({'max_retries': -1}, 'max_retries'),
    ({'grasp_check_region': (0.6, 0.5, 0.4, 0.9)}, 'grasp_check_region'),
    ({'refine_in_wrist': 1}, 'refine_in_wrist'),
    ({'motion': {}}, 'motion'),
])
def test_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ScriptedPolicyConfig(**kwargs)


def test_graded_policies_and_registry():
    assert list(SCRIPTED_POLICIES) == ['picker_expert', 'picker_sloppy', 'picker_confused',
                                       'picker_poor']
    with pytest.raises(TypeError):
        SCRIPTED_POLICIES['mine'] = ScriptedPolicyConfig()
    expert, sloppy, confused, poor = SCRIPTED_POLICIES.values()
    assert expert.grasp_noise == 0 and expert.wrong_object_probability == 0
    assert sloppy.grasp_noise > 0 and confused.wrong_object_probability > 0
    assert poor.grasp_noise > 0 and poor.wrong_object_probability > 0
    assert poor.max_retries == 0 < expert.max_retries
    with pytest.raises(ValueError, match='picker_expert, picker_sloppy'):
        make_scripted_policy('picker_best', 0)
    policy = make_policy('scripted:picker_sloppy', seed=3)
    assert isinstance(policy, ScriptedPickPolicy) and policy.name == 'scripted:picker_sloppy'
    assert policy.config == sloppy


def test_policy_refuses_what_it_cannot_do(env):
    env.reset(task='pick_place', seed=0)
    policy = make_scripted_policy('picker_expert', 0)
    with pytest.raises(ValueError, match='matches no task template'):
        policy.reset('fold the towel')
    observation = _observation(env, instruction='')
    with pytest.raises(ValueError, match='needs an instruction'):
        make_scripted_policy('picker_expert', 0).infer(observation)
    images = {'wrist': env.render()['wrist']}
    with pytest.raises(ValueError, match='exterior_1, exterior_2'):
        policy.infer(_observation(env, images=images))


def test_wrong_object_probability_and_determinism(env):
    wrong = 0
    trials = 12
    expert = make_scripted_policy('picker_expert', 0)
    for seed in range(trials):
        env.reset(task='pick_place', seed=seed)
        observation = _observation(env)
        confused = make_scripted_policy('picker_confused', seed)
        confused.reset(observation.instruction)
        first = confused.infer(observation)
        wrong += confused.target_color != confused.task.target
        again = make_scripted_policy('picker_confused', seed)
        again.reset(observation.instruction)
        np.testing.assert_array_equal(again.infer(observation), first)
        expert.reset(observation.instruction)
        expert.infer(observation)
        assert expert.target_color == expert.task.target
    assert 0.3 * trials <= wrong <= 0.95 * trials


# -- episodes -------------------------------------------------------------------------


@pytest.mark.parametrize('task, seed', [('pick_place', 0), ('stack', 1),
                                        ('place_on_towel', 2), ('push_to_region', 1)])
def test_expert_episode_succeeds(env, task, seed):
    policy = make_scripted_policy('picker_expert', seed)
    _run(env, policy, task, seed)
    evaluation = env.evaluate()
    assert evaluation.success and evaluation.instruction_followed, policy.events
    assert policy.done and env.step_count < MAX_STEPS
    # It ends at the reset pose, leaving the exterior views clear.
    assert np.max(np.abs(env.joint_position() - DROID_RESET_POSE)) < 0.1


@pytest.mark.parametrize('task, seed', [('pick_place_spatial', 0), ('pick_place_size', 1),
                                        ('pick_place_size', 2), ('pick_place_unseen', 3)])
def test_expert_does_the_downstream_tasks(env, task, seed):
    policy = make_scripted_policy('picker_expert', seed)
    _run(env, policy, task, seed)
    evaluation = env.evaluate()
    assert evaluation.success and evaluation.instruction_followed, policy.events
    assert policy.target_color == env.episode.target.split('_')[0]
    assert policy.done


def test_confused_policy_takes_another_referred_block(env):
    wrong = 0
    trials = 10
    for seed in range(trials):
        env.reset(task='pick_place_spatial', seed=seed)
        observation = _observation(env)
        confused = make_scripted_policy('picker_confused', seed)
        confused.reset(observation.instruction)
        confused.infer(observation)
        took_wrong = 'takes a wrong block' in confused.events
        wrong += took_wrong
        # The other blocks have other colours: the colour tells which one it took.
        assert (confused.target_color != env.episode.target.split('_')[0]) == took_wrong
    assert 0.3 * trials <= wrong <= 0.95 * trials


def test_expert_at_full_resolution():
    with DroidSimEnv(DroidSimConfig(render=False)) as full:
        policy = make_scripted_policy('picker_expert', 5)
        _run(full, policy, 'pick_place', 5)
        assert full.success(), policy.events


def test_grasp_check_sees_the_held_block(env):
    policy = make_scripted_policy('picker_expert', 4)
    held = _run(env, policy, 'pick_place', 4, until='carry')
    assert policy.phase == 'carry' and env.episode.target in env.held_objects()
    perception = Perception()
    region = policy.config.grasp_check_region
    assert perception.wrist_fraction(held, policy.task.target, region) > 0.4
    env.reset(task='pick_place', seed=4)
    assert perception.wrist_fraction(_observation(env), policy.task.target, region) < 0.05


def test_failed_grasp_is_retried_once(env):
    # Seed 2 of picker_sloppy misses the first grasp and succeeds on the retry.
    policy = make_scripted_policy('picker_sloppy', 2)
    _run(env, policy, 'pick_place', 2)
    assert any('retry' in event for event in policy.events)
    assert env.success()
    # Without retries the same miss is final.
    poor = ScriptedPickPolicy(replace(SCRIPTED_POLICIES['picker_sloppy'], max_retries=0), 2)
    _run(env, poor, 'pick_place', 2)
    assert any('grasp failed' in event for event in poor.events)
    assert not any('retry' in event for event in poor.events)
    assert not env.success() and poor.done


def test_a_chunk_suffix_sets_the_actions_per_inference():
    from ctrl_world_ros.policies.registry import make_policy
    policy = make_policy('scripted:picker_expert@15', seed=3)
    assert policy.name == 'scripted:picker_expert@15'
    with pytest.raises(ValueError, match='integer'):
        make_policy('scripted:picker_expert@many')
