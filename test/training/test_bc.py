"""Behaviour cloning: demonstrations and their chunk targets, training, fine-tuning."""

from dataclasses import replace
import json

import numpy as np
import pytest
import torch

from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.data.episode_frames import find_episodes, resize_views
from ctrl_world_ros.policies.bc import BCConfig, BCNetwork, BCPolicy
from ctrl_world_ros.policies.blob_features import blob_feature_series, FEATURE_COLORS
from ctrl_world_ros.robot.description import finger_to_gripper
from ctrl_world_ros.training.bc import (
    augment_images, bc_losses, BCTrainConfig, split_episodes, train_bc)
from ctrl_world_ros.training.demonstrations import (
    chunk_targets, DemoFilter, load_demonstrations, read_demonstration)

TINY = BCConfig(image_height=12, image_width=20, chunk=8, execute=8, channels=(8, 16),
                view_features=8, hidden=32, word_dim=8)
EVERY_EPISODE = DemoFilter(behaviours=(), success_only=False)
FAST = BCTrainConfig(steps=4, batch_size=8, warmup_steps=1, log_every=2, validate_every=2,
                     validation_fraction=0.0, demo_filter=EVERY_EPISODE)


@pytest.fixture(scope='module')
def demos(sim_dataset):
    """Return the four tiny simulator episodes at the tiny policy's input size."""
    return load_demonstrations([sim_dataset], TINY, EVERY_EPISODE)


def _recorded(path):
    with EpisodeReader(path) as reader:
        actions = np.array([np.asarray(m.message.data) for m in reader.messages(T.ACTION)])
        wrist = reader.images(T.WRIST_IMAGE).frames
        joints = reader.joint_states(T.JOINT_STATES, num_joints=8).positions
        instruction = reader.metadata.instruction
    return actions, wrist, joints, instruction


def test_targets_are_the_next_recorded_actions_padded_at_the_end(demos, sim_dataset):
    files = find_episodes([sim_dataset])
    assert demos.sources == tuple(str(f) for f in files)
    for number, path in enumerate(files):
        actions, wrist, joints, instruction = _recorded(path)
        rows = np.flatnonzero(demos.episode == number)
        count = len(actions)
        assert len(rows) == count  # one step per action; the last image has none
        assert demos.instructions[number] == instruction
        targets, mask = demos.targets[rows], demos.mask[rows]
        for step in (0, 5, count - TINY.chunk, count - 3, count - 1):
            valid = min(TINY.chunk, count - step)
            np.testing.assert_allclose(targets[step, :valid], actions[step:step + valid],
                                       atol=1e-6)
            assert mask[step].tolist() == [True] * valid + [False] * (TINY.chunk - valid)
            np.testing.assert_array_equal(targets[step, valid:, :7], 0.0)
            np.testing.assert_allclose(targets[step, valid:, 7], actions[-1, 7])
        # observation i is the one before action i: images, joints and gripper of step i
        np.testing.assert_array_equal(demos.images[rows[7], 2],
                                      resize_views(wrist[7], TINY.image_height,
                                                   TINY.image_width))
        np.testing.assert_allclose(demos.joints[rows], joints[:count, :7], atol=1e-6)
        np.testing.assert_allclose(demos.gripper[rows], finger_to_gripper(joints[:count, 7]),
                                   atol=1e-6)


def test_chunk_targets_normal_and_short_episodes():
    actions = np.arange(3 * 8, dtype=float).reshape(3, 8) / 30.0
    targets, mask = chunk_targets(actions, 5)
    assert targets.shape == (3, 5, 8) and mask.shape == (3, 5)
    np.testing.assert_allclose(targets[1, :2], actions[1:])
    np.testing.assert_allclose(targets[2, 1:, 7], actions[-1, 7])
    assert mask.sum(1).tolist() == [3, 2, 1]


def test_filter_keeps_the_selected_episodes(sim_dataset):
    experts = load_demonstrations([sim_dataset], TINY, DemoFilter(success_only=False))
    behaviours = []
    for path in find_episodes([sim_dataset]):
        with EpisodeReader(path) as reader:
            behaviours.append(reader.metadata.extra['behaviour'])
    wanted = [str(p) for p, b in zip(find_episodes([sim_dataset]), behaviours) if b == 'expert']
    assert list(experts.sources) == wanted and wanted
    first = load_demonstrations([sim_dataset], TINY,
                                DemoFilter(behaviours=(), success_only=False, max_episodes=1))
    assert first.num_episodes == 1
    # the tiny episodes stop after 3 s: none succeeds, so the default filter keeps none
    with pytest.raises(ValueError, match='no demonstration accepted'):
        load_demonstrations([sim_dataset], TINY)


def test_in_memory_episodes_join_the_recorded_ones(demos):
    rng = np.random.default_rng(0)
    steps = 11
    episode = {'images': {view: rng.integers(0, 256, (steps + 1, 24, 40, 3), dtype=np.uint8)
                          for view in TINY.views},
               'joints': rng.normal(0, 0.2, (steps + 1, 7)), 'gripper': np.linspace(0, 1, 12),
               'actions': np.concatenate([rng.uniform(-1, 1, (steps, 7)),
                                          np.ones((steps, 1))], 1),
               'instruction': 'imagined pick', 'source': 'imagined/0'}
    episode['actions'][0, :7] = [2.0, 0, 0, 0, 0, 0, -1.0]  # DROID rescales |v| > 1
    both = load_demonstrations([find_episodes([demos.sources[0]])[0]], TINY, EVERY_EPISODE,
                               episodes=[episode])
    assert both.num_episodes == 2 and both.sources[1] == 'imagined/0'
    rows = np.flatnonzero(both.episode == 1)
    assert len(rows) == steps
    np.testing.assert_allclose(both.targets[rows[0], 0, :7], [1.0, 0, 0, 0, 0, 0, -0.5])
    np.testing.assert_allclose(both.targets[rows[3], :, :7], episode['actions'][3:11, :7],
                               atol=1e-6)
    assert both.mask[rows[-1]].sum() == 1
    assert both.images.shape[2:] == (TINY.image_height, TINY.image_width, 3)
    assert 'imagined' in both.vocabulary()
    with pytest.raises(ValueError, match="lacks 'actions'"):
        load_demonstrations([], TINY, episodes=[{k: v for k, v in episode.items()
                                                 if k != 'actions'}])
    with pytest.raises(ValueError, match='no images of views'):
        load_demonstrations([], TINY, episodes=[{**episode, 'images': {}}])


def test_augmentation_shifts_by_whole_pixels_and_jitters():
    generator = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 3, 6, 9, generator=generator)
    assert torch.equal(augment_images(images, 0, 0.0, generator), images)
    shifted = augment_images(images, 1, 0.0, generator)
    padded = torch.nn.functional.pad(images.flatten(0, 1), (1, 1, 1, 1), mode='replicate')
    for index, view in enumerate(shifted.flatten(0, 1)):
        candidates = [padded[index, :, 1 + dy:7 + dy, 1 + dx:10 + dx]
                      for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
        assert any(torch.equal(view, candidate) for candidate in candidates)
    jittered = augment_images(images, 0, 0.3, generator)
    assert not torch.equal(jittered, images)
    assert jittered.min() >= 0 and jittered.max() <= 1


def test_training_overfits_two_episodes(demos, tmp_path):
    two = load_demonstrations([demos.sources[0], demos.sources[2]], TINY, EVERY_EPISODE)
    train = replace(FAST, steps=80, batch_size=16, learning_rate=3e-3, warmup_steps=5,
                    log_every=20, validate_every=0, shift=1)
    log = tmp_path / 'metrics.jsonl'
    policy, history = train_bc(two, TINY, train, progress=False, log=log)
    config = policy.config
    assert config.vocabulary == two.vocabulary()
    torch.manual_seed(0)
    before = bc_losses(BCNetwork(config), two, train)
    after = bc_losses(policy, two, train)
    assert after['loss'] < 0.5 * before['loss']
    assert after['velocity_loss'] < before['velocity_loss']
    assert [r['step'] for r in history] == [20, 40, 60, 80]
    assert [json.loads(line) for line in log.read_text().splitlines()] == history
    assert policy.metadata['data']['episodes'] == 2 and policy.metadata['steps'] == 80


def test_training_is_deterministic_given_the_seed(demos):
    train = replace(FAST, validation_fraction=0.25)
    first, history = train_bc(demos, TINY, train, progress=False)
    second, again = train_bc(demos, TINY, train, progress=False)
    other, _ = train_bc(demos, TINY, replace(train, seed=1), progress=False)
    state, same = first.network.state_dict(), second.network.state_dict()
    assert all(torch.equal(state[k], same[k]) for k in state)
    assert history == again
    assert not torch.equal(state['head.1.weight'], other.network.state_dict()['head.1.weight'])
    # one of the four episodes is held out; its loss is logged before, during and after
    train_episodes, val_episodes = split_episodes(4, 0.25, 0)
    assert len(val_episodes) == 1 and len(train_episodes) == 3
    assert [r['step'] for r in history if 'val_loss' in r] == [0, 2, 4]


def test_fine_tuning_starts_from_the_init_weights(demos):
    base, _ = train_bc(demos, TINY, replace(FAST, validation_fraction=0.25), progress=False)
    saved = {k: v.clone() for k, v in base.network.state_dict().items()}
    tuned, history = train_bc(demos, None, replace(FAST, steps=1, learning_rate=1e-9,
                                                   validation_fraction=0.25),
                              init=base, progress=False)
    assert tuned.config == base.config and tuned.network is not base.network
    for name, value in tuned.network.state_dict().items():
        torch.testing.assert_close(value, saved[name], atol=1e-6, rtol=0)
        assert torch.equal(base.network.state_dict()[name], saved[name])  # init untouched
    _, val_rows = split_episodes(4, 0.25, 0)
    rows = np.flatnonzero(np.isin(demos.episode, val_rows))
    assert history[0]['val_loss'] == pytest.approx(bc_losses(base, demos, FAST, rows)['loss'])
    fresh, _ = train_bc(demos, base.config, replace(FAST, steps=1, learning_rate=1e-9),
                        progress=False)
    assert not torch.allclose(fresh.network.state_dict()['head.1.weight'],
                              saved['head.1.weight'])
    with pytest.raises(ValueError, match='differs from the config of init'):
        train_bc(demos, replace(base.config, hidden=16), FAST, init=base, progress=False)
    with pytest.raises(ValueError, match='init must be a BCPolicy'):
        train_bc(demos, None, FAST, init=base.network, progress=False)


def test_dataset_must_match_the_policy_inputs(demos):
    with pytest.raises(ValueError, match='load the demonstrations with its config'):
        train_bc(demos, replace(TINY, chunk=4, execute=4), FAST, progress=False)
    with pytest.raises(ValueError, match='load the demonstrations with its config'):
        bc_losses(BCPolicy(BCNetwork(replace(TINY, image_width=16))), demos)


@pytest.mark.parametrize('change, message', [
    ({'steps': 0}, 'steps must be an int >= 1'),
    ({'loss': 'huber'}, 'loss must be one of'),
    ({'learning_rate': 0.0}, 'learning_rate must be > 0'),
    ({'jitter': 1.5}, 'jitter must be in'),
    ({'validation_fraction': 1.0}, 'validation_fraction must be in'),
    ({'demo_filter': 'expert'}, 'demo_filter must be a DemoFilter'),
])
def test_train_config_refuses_bad_values(change, message):
    with pytest.raises(ValueError, match=message):
        BCTrainConfig(**change)


def test_filter_refuses_bad_values():
    with pytest.raises(ValueError, match='tasks must be a sequence'):
        DemoFilter(tasks='stack')
    with pytest.raises(ValueError, match='max_episodes must be'):
        DemoFilter(max_episodes=-1)
    assert BCTrainConfig(demo_filter={'tasks': ['stack']}).demo_filter.tasks == ('stack',)


BLOB_TINY = replace(TINY, blob_features=True, blob_count=2)


def test_dataset_stores_the_blob_features_of_the_recorded_frames(demos, sim_dataset):
    path = find_episodes([sim_dataset])[1]
    blobs = load_demonstrations([path], BLOB_TINY, EVERY_EPISODE)
    assert blobs.blobs.shape == (len(blobs), BLOB_TINY.blob_dim)
    assert blobs.blob_colors == FEATURE_COLORS and blobs.blob_count == 2
    assert blobs.blob_colors == BLOB_TINY.blob_colors
    # computed from the recorded 24x40 frames, not from the 12x20 policy input
    episode = read_demonstration(path, BLOB_TINY)
    count = len(blobs)
    expected = blob_feature_series({view: episode['images'][view][:count]
                                    for view in BLOB_TINY.views}, BLOB_TINY.views,
                                   FEATURE_COLORS, 2)
    np.testing.assert_array_equal(blobs.blobs, expected)
    assert blobs.blobs[:, 3::4].sum() > 0  # some blobs are present
    assert demos.blobs is None
    with pytest.raises(ValueError, match='blob features'):
        train_bc(demos, BLOB_TINY, FAST, progress=False)


def test_features_only_training_fits_the_blob_dataset(sim_dataset):
    config = replace(BLOB_TINY, use_images=False)
    data = load_demonstrations([sim_dataset], config, EVERY_EPISODE)
    train = replace(FAST, steps=60, batch_size=16, learning_rate=3e-3, warmup_steps=5,
                    log_every=20, validate_every=0)
    policy, _ = train_bc(data, config, train, progress=False)
    torch.manual_seed(0)
    before = bc_losses(BCNetwork(policy.config), data, train)
    after = bc_losses(policy, data, train)
    assert after['loss'] < 0.7 * before['loss']
    assert policy.config.use_images is False and policy.config.blob_features


def test_calibrated_blob_features_use_the_recorded_calibration(sim_dataset):
    path = find_episodes([sim_dataset])[0]
    episode = read_demonstration(path, TINY)
    assert sorted(episode['calibration']) == ['exterior_1', 'exterior_2']
    calibration = episode['calibration']['exterior_1']
    assert (calibration.width, calibration.height) == (40, 24)
    config = replace(BLOB_TINY, blob_calibrated=True)
    data = load_demonstrations([path], config, EVERY_EPISODE)
    assert data.blob_calibrated and data.blobs.shape[1] == config.blob_dim
    expected = blob_feature_series(
        {view: episode['images'][view][:len(data)] for view in config.views}, config.views,
        FEATURE_COLORS, 2, calibrations=episode['calibration'])
    np.testing.assert_array_equal(data.blobs, expected)
    assert np.abs(data.blobs.reshape(len(data), 3, -1, 2, 8)[:, :2, ..., 6:]).sum() > 0
    with pytest.raises(ValueError, match='calibrated'):
        train_bc(load_demonstrations([path], BLOB_TINY, EVERY_EPISODE), config, FAST,
                 progress=False)
