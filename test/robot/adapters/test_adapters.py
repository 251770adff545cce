"""Tests of the joint-velocity -> joint-position adapters (ctrl_world_ros.robot.adapters)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from ctrl_world_ros.data.droid_annotation import DroidEpisode, load_droid_episodes
from ctrl_world_ros.robot.adapters import (ImpedanceAdapter, load_adapter, MLPAdapter,
                                           NaiveAdapter, OfficialAdapter,
                                           shipped_adapter_names, TrackingAdapter)
from ctrl_world_ros.robot.adapters.chunks import extract_chunks, holdout_split
from ctrl_world_ros.robot.adapters.evaluation import evaluate_adapters, joint_mae
from ctrl_world_ros.robot.adapters.impedance import OBSERVER_HISTORY
from ctrl_world_ros.robot.adapters.mlp import (JointDeltaMLP, MLPConfig, MLPTrainConfig,
                                               train_mlp)
from ctrl_world_ros.robot.adapters.tracking import (fit_tracking, TrackingConfig,
                                                    TrackingFitConfig)

OFFICIAL_FILE = Path('official_adapter') / 'model2_15_9.pth'


class NeedsCode:
    """An object whose unpickling needs this module's code (refused by weights_only)."""

    def __init__(self):
        self.payload = 42


def _synthetic_episode(seed: int, steps: int = 120) -> DroidEpisode:
    """Return a smooth random episode whose joints follow the commands with a lag."""
    rng = np.random.default_rng(seed)
    v = np.cumsum(rng.normal(0, 0.05, (steps, 7)), axis=0).clip(-1, 1)
    q = np.zeros((steps, 7))
    q[0] = rng.uniform(-0.5, 0.5, 7) + np.array([0, -0.6, 0, -2.4, 0, 1.9, 0])
    change = np.zeros(7)
    for t in range(steps - 1):
        change = 0.5 * change + 0.025 * v[t]
        q[t + 1] = q[t] + change
    return DroidEpisode(path=Path(f'synthetic_{seed}.json'), episode_id=seed, instruction='',
                        success=True, joint_position=q, cartesian_position=np.zeros((steps, 6)),
                        gripper_position=np.zeros(steps), joint_velocity=v,
                        gripper_action=np.zeros(steps))


@pytest.fixture(scope='module')
def synthetic_episodes():
    return [_synthetic_episode(seed) for seed in range(3)]


@pytest.fixture(scope='module')
def shipped():
    return {name: load_adapter(name) for name in ('naive', *shipped_adapter_names())}


@pytest.fixture(scope='module')
def official(droid_dir):
    return OfficialAdapter.from_path(droid_dir / OFFICIAL_FILE)


@pytest.fixture(scope='module')
def train_chunks(droid_train_episodes):
    return extract_chunks(load_droid_episodes(droid_train_episodes))


@pytest.fixture(scope='module')
def val_chunks(droid_val_episodes):
    return extract_chunks(load_droid_episodes(droid_val_episodes))


def _random_inputs(batch: int, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    q0 = np.array([0, -0.6, 0, -2.4, 0, 1.9, 0]) + rng.uniform(-0.3, 0.3, (batch, 7))
    return q0, rng.uniform(-0.6, 0.6, (batch, steps, 7))


# --- interface and validation ---------------------------------------------------------

def test_naive_integrates_droid_targets():
    q0, v = _random_inputs(1, 5)
    v[0, 2, 0] = 2.0  # rescaled by DROID
    out = NaiveAdapter().predict(q0[0], v[0])
    step = v[0].copy()
    step[2] /= 2.0
    np.testing.assert_allclose(out, q0[0] + 0.2 * np.cumsum(step, axis=0))
    assert out.dtype == np.float64


@pytest.mark.parametrize('q0, v, message', [
    (np.zeros(6), np.zeros((3, 7)), r'q0 must have shape'),
    (np.zeros(7), np.zeros((3, 6)), r'velocities must have shape \[N, 7\]'),
    (np.zeros((2, 7)), np.zeros((3, 7)), r'velocities must have shape \[B, N, 7\]'),
    (np.zeros((2, 7)), np.zeros((3, 4, 7)), r'batch sizes differ'),
    (np.zeros(7), np.zeros((0, 7)), r'no step'),
    (np.full(7, np.nan), np.zeros((3, 7)), r'q0 holds NaN or Inf at index \(0,\)'),
    (np.zeros(7), np.full((3, 7), np.inf), r'velocities holds NaN or Inf'),
])
def test_inputs_are_validated(q0, v, message):
    with pytest.raises(ValueError, match=message):
        NaiveAdapter().predict(q0, v)


def test_registry_names_and_errors():
    assert shipped_adapter_names() == ('impedance', 'tracking', 'mlp')
    assert isinstance(load_adapter('naive'), NaiveAdapter)
    with pytest.raises(ValueError, match="did you mean 'tracking'"):
        load_adapter('trackng')
    with pytest.raises(ValueError, match='needs a file'):
        load_adapter('official')
    with pytest.raises(ValueError, match='takes no file'):
        load_adapter('naive:/x')
    with pytest.raises(FileNotFoundError):
        load_adapter('mlp:/nonexistent/file.safetensors')


def test_the_impedance_history_spec_names_the_observer_settings(tmp_path):
    adapter = load_adapter('impedance_history')
    plain = load_adapter('impedance')
    assert isinstance(adapter, ImpedanceAdapter) and adapter.history_config == OBSERVER_HISTORY
    assert adapter.history_steps == 10 and plain.history_steps == 0
    q0, v = _random_inputs(1, 15)
    np.testing.assert_array_equal(adapter.predict(q0[0], v[0]), plain.predict(q0[0], v[0]))
    from_file = load_adapter(f'impedance_history:{plain.save(tmp_path / "i.json")}')
    assert from_file.history_config == OBSERVER_HISTORY
    for spec, error, message in (
            ('impedance_histroy', ValueError, "did you mean 'impedance_history'"),
            ('impedance_history:', ValueError, 'empty path'),
            ('impedance_history:/nonexistent/file.json', FileNotFoundError, 'no impedance'),
            (f'impedance_history:{tmp_path / "i.json"}x', FileNotFoundError, 'no impedance')):
        with pytest.raises(error, match=message):
            load_adapter(spec)


def test_shipped_files_are_small():
    assets = Path(__file__).resolve().parents[3] / 'ctrl_world_ros' / 'robot' / 'assets'
    total = sum(p.stat().st_size for p in assets.iterdir() if p.is_file())
    assert total < 2_000_000


@pytest.mark.parametrize('name', ['naive', 'impedance', 'tracking', 'mlp'])
def test_batching_equals_per_sample(shipped, name):
    adapter = shipped[name]
    q0, v = _random_inputs(4, 15)
    batched = adapter.predict(q0, v)
    assert batched.shape == (4, 15, 7)
    for i in range(4):
        np.testing.assert_allclose(batched[i], adapter.predict(q0[i], v[i]), atol=1e-6)


@pytest.mark.parametrize('name', ['mlp', 'official'])
def test_fixed_horizon_short_and_long_sequences(shipped, official, name):
    adapter = official if name == 'official' else shipped[name]
    q0, v = _random_inputs(2, 20)
    padded = np.zeros((2, 15, 7))
    padded[:, :6] = v[:, :6]
    np.testing.assert_allclose(adapter.predict(q0, v[:, :6]), adapter.predict(q0, padded)[:, :6])
    long = adapter.predict(q0, v)
    assert long.shape == (2, 20, 7)
    first = adapter.predict(q0, v[:, :15])
    np.testing.assert_allclose(long[:, :15], first)
    second = np.zeros((2, 15, 7))
    second[:, :5] = v[:, 15:]
    np.testing.assert_allclose(long[:, 15:], adapter.predict(first[:, -1], second)[:, :5])


def test_tracking_any_length_is_consistent(shipped):
    adapter = shipped['tracking']
    q0, v = _random_inputs(2, 30)
    long = adapter.predict(q0, v)
    assert long.shape == (2, 30, 7)
    np.testing.assert_allclose(long[:, :7], adapter.predict(q0, v[:, :7]))
    assert np.all(np.isfinite(long))


# --- files ------------------------------------------------------------------------------

def test_official_refuses_files_that_need_code(tmp_path):
    path = tmp_path / 'evil.pth'
    torch.save({'net.0.weight': NeedsCode()}, path)
    with pytest.raises(ValueError, match='needs code execution'):
        OfficialAdapter.from_path(path)


def test_official_rejects_other_state_dicts(tmp_path):
    path = tmp_path / 'other.pth'
    torch.save({'weight': torch.zeros(3)}, path)
    with pytest.raises(ValueError, match='differ from the official'):
        OfficialAdapter.from_path(path)
    with pytest.raises(FileNotFoundError):
        OfficialAdapter.from_path(tmp_path / 'missing.pth')


def test_tracking_and_mlp_round_trip(shipped, tmp_path):
    q0, v = _random_inputs(3, 15, seed=3)
    for name, file in (('tracking', 't.json'), ('mlp', 'm.safetensors')):
        adapter = shipped[name]
        copy = type(adapter).load(adapter.save(tmp_path / file))
        np.testing.assert_array_equal(copy.predict(q0, v), adapter.predict(q0, v))
    (tmp_path / 'bad.json').write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match='not a tracking-adapter file'):
        TrackingAdapter.load(tmp_path / 'bad.json')
    (tmp_path / 'bad.safetensors').write_bytes(b'not safetensors')
    with pytest.raises(ValueError, match='not a safetensors file'):
        MLPAdapter.load(tmp_path / 'bad.safetensors')


def test_configs_reject_bad_values():
    with pytest.raises(ValueError, match='-1'):
        TrackingConfig(ar_order=-1)
    with pytest.raises(ValueError, match='knots'):
        TrackingConfig(knots=(0.2, 0.1))
    with pytest.raises(ValueError, match='0'):
        MLPConfig(hidden=0)
    with pytest.raises(ValueError, match='delta bounds'):
        MLPConfig(delta_low=(0.0,) * 7, delta_high=(0.0,) * 7)
    with pytest.raises(ValueError, match='epochs'):
        MLPTrainConfig(epochs=0)
    with pytest.raises(ValueError, match='holdout_fraction'):
        TrackingFitConfig(holdout_fraction=1.5)


def test_official_state_dict_keys_match_module():
    keys = set(JointDeltaMLP(MLPConfig(hidden=8)).state_dict())
    assert keys == {f'net.{i}.{p}' for i in (0, 2, 4) for p in ('weight', 'bias')}


# --- fitting (tiny budgets, synthetic data) --------------------------------------------

def test_chunks_and_holdout_split(synthetic_episodes):
    chunks = extract_chunks(synthetic_episodes)
    assert len(chunks) == 3 * len(range(0, 120 - 15, 5))
    np.testing.assert_array_equal(chunks.targets[0], synthetic_episodes[0].joint_position[1:16])
    head, tail = holdout_split(synthetic_episodes, 0.5)
    assert (head.start + 15 < 60).all() and (tail.start >= 60).all()


def test_tracking_fit_improves_on_the_initial_model(synthetic_episodes):
    config = TrackingFitConfig(candidates=(TrackingConfig(ar_order=1, input_order=1,
                                                          knots=(), hybrid=False),),
                               max_iterations=10)
    adapter = fit_tracking(synthetic_episodes, config)
    chunks = extract_chunks(synthetic_episodes)
    assert joint_mae(adapter, chunks) < 0.2 * joint_mae(NaiveAdapter(), chunks)
    assert adapter.metadata['train_joint_mae_rad'] == pytest.approx(joint_mae(adapter, chunks))


def test_mlp_training_is_deterministic(synthetic_episodes):
    config = MLPConfig(hidden=8, residual=False)
    train = MLPTrainConfig(epochs=2, batch_size=32, seed=7, progress=False)
    first = train_mlp(synthetic_episodes, config, train)
    second = train_mlp(synthetic_episodes, config, train)
    for key, value in first.module.state_dict().items():
        torch.testing.assert_close(value, second.module.state_dict()[key], rtol=0, atol=0)
    assert 'heldout_joint_mae_rad' in first.metadata
    with pytest.raises(ValueError, match='tracking model'):
        train_mlp(synthetic_episodes, MLPConfig(hidden=8), train)


# --- real DROID samples ----------------------------------------------------------------

@pytest.mark.shared_data
def test_official_reproduces_published_error(official, train_chunks, val_chunks):
    assert joint_mae(official, train_chunks) < 0.02
    assert joint_mae(official, val_chunks) < 0.02


@pytest.mark.shared_data
def test_naive_overshoots(shipped, val_chunks):
    assert joint_mae(shipped['naive'], val_chunks) > 0.1


@pytest.mark.shared_data
@pytest.mark.parametrize('name', ['tracking', 'mlp'])
def test_shipped_adapters_beat_the_official_one_on_val(shipped, official, val_chunks, name):
    assert joint_mae(shipped[name], val_chunks) <= joint_mae(official, val_chunks)


@pytest.mark.shared_data
@pytest.mark.parametrize('name', ['tracking', 'mlp'])
def test_shipped_adapters_near_the_official_one_on_train(shipped, official, train_chunks,
                                                         name):
    # Measured: tracking 0.0168, mlp 0.0153, official 0.0146 rad. The official weights
    # were most likely trained on all of DROID, these episodes included (in-sample for
    # it); ours were selected by leave-one-episode-out error, not by training error.
    assert joint_mae(shipped[name], train_chunks) <= 1.2 * joint_mae(official, train_chunks)


@pytest.mark.shared_data
def test_evaluation_report(shipped, droid_val_episodes):
    report = evaluate_adapters(load_droid_episodes(droid_val_episodes), shipped)
    assert report['episodes'] == 2 and report['chunks'] > 0
    assert report['fk']['max_position_error_m'] < 1e-6
    assert report['fk']['max_rotation_error_rad'] < 1e-6
    assert set(report['adapters']) == {'naive', 'impedance', 'tracking', 'mlp'}
    assert report['adapters']['naive']['ee_position_mae_m'] > 0.05
