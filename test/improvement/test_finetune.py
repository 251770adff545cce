"""Fine-tuning on exported rollouts: LeRobot -> demonstrations, train, save, skip when done."""

from dataclasses import replace
import json

import numpy as np
import pytest
import torch

from ctrl_world_ros.data.lerobot_writer import LeRobotWriter
from ctrl_world_ros.improvement.finetune import (
    FINETUNE_KEY, finetune_policy, finetuned_fingerprint, lerobot_demonstrations)
from ctrl_world_ros.policies.bc import BCConfig, BCNetwork, load_bc, save_bc, WEIGHTS_FILE
from ctrl_world_ros.training.bc import BCTrainConfig
from ctrl_world_ros.training.demonstrations import DemoFilter

TINY = BCConfig(image_height=24, image_width=32, chunk=8, execute=8, channels=(8, 16),
                view_features=8, hidden=32, word_dim=8,
                vocabulary=('block', 'bowl', 'in', 'put', 'red', 'the'))
FAST = BCTrainConfig(steps=3, batch_size=8, warmup_steps=1, log_every=1,
                     validation_fraction=0.0, validate_every=0)
KEYS = {'exterior_1': 'exterior_image_1_left', 'exterior_2': 'exterior_image_2_left',
        'wrist': 'wrist_image_left'}


@pytest.fixture(autouse=True, scope='module')
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _episode(length, seed, size=(48, 64)):
    """Return LeRobotWriter frames: smooth moving gradients (codec-friendly), random state."""
    rng = np.random.default_rng(seed)
    height, width = size
    ys, xs = np.mgrid[0:height, 0:width]
    frames = {}
    for number, key in enumerate(KEYS.values()):
        video = np.empty((length, height, width, 3), np.uint8)
        for step in range(length):
            base = (xs * 3 + ys * 2 + 8 * step + 40 * number) % 256
            video[step] = np.stack([base, 255 - base, np.full_like(base, 60 * number)], -1)
        frames[key] = video
    frames['joint_position'] = rng.uniform(-1.0, 1.0, (length, 7))
    frames['gripper_position'] = rng.uniform(0.0, 1.0, length)
    frames['actions'] = np.concatenate([rng.uniform(-0.5, 0.5, (length, 7)),
                                        rng.uniform(0.0, 1.0, (length, 1))], axis=1)
    return frames


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
    """Return a LeRobot dataset of two episodes and what was written."""
    root = tmp_path_factory.mktemp('lerobot') / 'kept'
    written = [(_episode(12, 0), 'put the red block in the bowl'),
               (_episode(9, 1), 'please put the red block in the bowl')]
    with LeRobotWriter(root, fps=15, key_convention='openpi_droid', image_size=(48, 64)) as w:
        for frames, task in written:
            w.add_episode(frames, task)
    return root, written


@pytest.fixture(scope='module')
def base(tmp_path_factory):
    """Return the folder of an (untrained) tiny base policy."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        network = BCNetwork(TINY)
    return save_bc(network, tmp_path_factory.mktemp('base') / 'policy')


def test_a_lerobot_dataset_becomes_the_demonstrations_it_was_written_from(dataset):
    root, written = dataset
    episodes = lerobot_demonstrations(root)
    assert len(episodes) == 2
    for episode, (frames, task) in zip(episodes, written):
        length = len(frames['actions'])
        assert episode['instruction'] == task
        assert episode['source'].endswith('.parquet')
        assert sorted(episode['images']) == sorted(KEYS)
        for view, key in KEYS.items():
            images = episode['images'][view]
            assert images.shape == (length, 48, 64, 3) and images.dtype == np.uint8
            error = np.abs(images.astype(float) - frames[key].astype(float)).mean()
            assert error < 6.0, (view, error)  # lossy video, but the same frames
        assert episode['joints'].shape == (length, 7)
        assert episode['gripper'].shape == (length,)
        assert episode['actions'].shape == (length, 8)
        np.testing.assert_allclose(episode['joints'], frames['joint_position'], atol=1e-6)
        np.testing.assert_allclose(episode['gripper'], frames['gripper_position'], atol=1e-6)
        np.testing.assert_allclose(episode['actions'], frames['actions'], atol=1e-6)
    small = lerobot_demonstrations(root, image_size=(24, 32))
    assert small[0]['images']['wrist'].shape == (12, 24, 32, 3)


def test_lerobot_demonstrations_refuses_what_is_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match='not a LeRobot dataset'):
        lerobot_demonstrations(tmp_path)


def test_finetune_trains_from_the_base_saves_and_skips_when_done(dataset, base, tmp_path):
    root, _ = dataset
    out = tmp_path / 'tuned'
    logs = []
    assert finetune_policy(base, root, out, FAST, progress=False, log=logs.append) == out
    tuned, original = load_bc(out), load_bc(base)
    # Fine-tuning keeps the architecture and adds the dataset's new words ('please').
    assert tuned.config.vocabulary == original.config.vocabulary + ('please',)
    assert replace(tuned.config, vocabulary=()) == replace(original.config, vocabulary=())
    record = tuned.metadata[FINETUNE_KEY]
    assert record['dataset_episodes'] == 2 and record['replay_episodes'] == 0
    assert record['fingerprint'] == finetuned_fingerprint(out)
    assert tuned.metadata['steps'] == FAST.steps
    assert tuned.metadata['data']['episodes'] == 2
    changed = [name for name, value in tuned.network.state_dict().items()
               if name != 'word_embedding.weight'
               and not torch.equal(value, original.network.state_dict()[name])]
    assert changed  # trained from the base, not a copy of it

    stamp = (out / WEIGHTS_FILE).stat().st_mtime_ns
    finetune_policy(base, root, out, FAST, progress=False, log=logs.append)
    assert (out / WEIGHTS_FILE).stat().st_mtime_ns == stamp
    assert 'already fine-tuned' in logs[-1]

    longer = BCTrainConfig(**{**FAST.to_dict(), 'steps': 4})
    finetune_policy(base, root, out, longer, progress=False, log=logs.append)
    assert load_bc(out).metadata['steps'] == 4  # other inputs: trained again
    assert finetuned_fingerprint(out) != record['fingerprint']
    assert not (tmp_path / 'tuned.partial').exists()


def test_finetune_mixes_replayed_demonstrations(dataset, base, sim_dataset, tmp_path):
    root, _ = dataset
    config = BCTrainConfig(**{**FAST.to_dict(),
                              'demo_filter': DemoFilter(behaviours=(), success_only=False)})
    out = finetune_policy(base, root, tmp_path / 'mixed', config, replay=[sim_dataset],
                          progress=False, log=lambda text: None)
    record = load_bc(out).metadata[FINETUNE_KEY]
    assert record['dataset_episodes'] == 2 and record['replay_episodes'] == 4
    assert record['replay'] == [str(sim_dataset)]


def test_finetune_never_overwrites_the_base_or_a_foreign_folder(dataset, base, tmp_path):
    root, _ = dataset
    with pytest.raises(ValueError, match='overwrite its base'):
        finetune_policy(base, root, base, FAST, progress=False)
    foreign = tmp_path / 'notes'
    foreign.mkdir()
    (foreign / 'todo.txt').write_text('mine')
    with pytest.raises(ValueError, match='not overwritten'):
        finetune_policy(base, root, foreign, FAST, progress=False)
    assert (foreign / 'todo.txt').read_text() == 'mine'
    with pytest.raises(FileNotFoundError):
        finetune_policy(tmp_path / 'no_policy', root, tmp_path / 'x', FAST, progress=False)
    metadata = json.loads((base / 'metadata.json').read_text())
    assert FINETUNE_KEY not in metadata['training']
