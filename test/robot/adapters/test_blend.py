"""Tests of the blend of the fitted impedance model with the official adapter."""

from pathlib import Path

import numpy as np
import pytest
import torch

from ctrl_world_ros.data.droid_annotation import DroidEpisode, load_droid_episodes
from ctrl_world_ros.robot.adapters import (ImpedanceAdapter, load_adapter, NaiveAdapter,
                                           OfficialAdapter)
from ctrl_world_ros.robot.adapters.blend import (BLEND_WEIGHT, BlendAdapter, BlendConfig,
                                                 nested_weight_selection, WEIGHT_GRID)
from ctrl_world_ros.robot.adapters.chunks import extract_chunks
from ctrl_world_ros.robot.adapters.crossval import (blend_fitter, cross_validate,
                                                    refit_fitters, RefitBudget)
from ctrl_world_ros.robot.adapters.evaluation import joint_mae
from ctrl_world_ros.robot.adapters.impedance import ImpedanceConfig, ImpedanceModel
from ctrl_world_ros.robot.adapters.impedance_fit import fit_impedance, ImpedanceFitConfig
from ctrl_world_ros.robot.adapters.mlp import JointDeltaMLP
from ctrl_world_ros.robot.adapters.official import OFFICIAL_CONFIG


def _random_official(path: Path) -> Path:
    """Write a state_dict of the official adapter's shape (random weights) to ``path``."""
    torch.manual_seed(0)
    torch.save(JointDeltaMLP(OFFICIAL_CONFIG, dtype=torch.float32).state_dict(), path)
    return path


def _episode(seed: int, steps: int = 60) -> DroidEpisode:
    """Return an arm that lags its commands (first-order), with a gripper that follows."""
    rng = np.random.default_rng(seed)
    v = np.cumsum(rng.normal(0, 0.08, (steps, 7)), axis=0).clip(-1, 1)
    q = np.zeros((steps, 7))
    q[0] = np.array([0, -0.6, 0, -2.4, 0, 1.9, 0]) + rng.uniform(-0.3, 0.3, 7)
    change = np.zeros(7)
    for t in range(steps - 1):
        change = 0.5 * change + 0.025 * v[t]
        q[t + 1] = q[t] + change
    grip = (np.arange(steps) > steps // 2).astype(float)
    return DroidEpisode(path=Path(f'lag_{seed}.json'), episode_id=seed, instruction='',
                        success=True, joint_position=q, cartesian_position=np.zeros((steps, 6)),
                        gripper_position=np.concatenate([[0.0], grip[:-1]]),
                        joint_velocity=v, gripper_action=grip)


@pytest.fixture(scope='module')
def episodes():
    return [_episode(seed) for seed in range(3)]


@pytest.fixture(scope='module')
def fitted(episodes):
    return fit_impedance(episodes, ImpedanceConfig(), ImpedanceFitConfig(max_iterations=5))


def test_blend_is_the_weighted_mean_of_its_adapters(fitted, episodes):
    naive = NaiveAdapter()
    chunks = extract_chunks(episodes)
    q0, v = chunks.q0, chunks.velocities
    for weight in (0.0, 0.3, BLEND_WEIGHT, 1.0):
        blend = BlendAdapter(fitted, naive, BlendConfig(weight))
        np.testing.assert_allclose(blend.predict(q0, v), weight * fitted.predict(q0, v)
                                   + (1 - weight) * naive.predict(q0, v), atol=1e-12)
        assert blend.predict(q0[0], v[0]).shape == (15, 7)
    blend = BlendAdapter(fitted, naive)
    assert blend.weight == BLEND_WEIGHT and blend.metadata['blend_weight'] == BLEND_WEIGHT
    errors = blend.weight_errors(chunks)
    assert len(errors) == len(WEIGHT_GRID)
    for weight, error in zip(WEIGHT_GRID, errors):
        assert error == pytest.approx(joint_mae(BlendAdapter(fitted, naive, BlendConfig(weight)),
                                                chunks), rel=1e-12)
    # the error of a mean is at most the mean of the errors (triangle inequality)
    middle = WEIGHT_GRID.index(0.5)
    assert errors[middle] <= 0.5 * (errors[0] + errors[-1]) + 1e-15


def test_the_gripper_follows_the_fitted_model(fitted):
    g0, commands = np.zeros(2), np.ones((2, 15))
    blend = BlendAdapter(fitted, NaiveAdapter())
    np.testing.assert_array_equal(blend.predict_gripper(g0, commands),
                                  fitted.predict_gripper(g0, commands))
    with pytest.raises(AttributeError, match='models no gripper'):
        BlendAdapter(NaiveAdapter(), fitted).predict_gripper(g0, commands)


@pytest.mark.parametrize('weight', [-0.1, 1.5, True, 'half', float('nan')])
def test_config_rejects_bad_weights(weight):
    with pytest.raises(ValueError, match='blend weight'):
        BlendConfig(weight)


def test_nested_selection_chooses_each_fold_on_the_others():
    weights = (0.0, 0.5, 1.0)
    errors = [[3.0, 2.0, 1.0], [1.0, 2.0, 3.0], [1.0, 2.0, 9.0]]
    report = nested_weight_selection(errors, weights)
    # fold 0: the others' means are 1, 2, 6 -> weight 0; fold 1: 2, 2, 5 -> 0 (first);
    # fold 2: 2, 2, 2 -> 0
    assert [f['weight'] for f in report['folds']] == [0.0, 0.0, 0.0]
    assert report['joint_mae_rad'] == pytest.approx((3.0 + 1.0 + 1.0) / 3)
    assert report['weight_all_folds'] == 0.0
    assert report['joint_mae_rad_all_folds'] == pytest.approx(5.0 / 3)
    with pytest.raises(ValueError, match='>= 2 folds'):
        nested_weight_selection([[1.0, 2.0, 3.0]], weights)
    with pytest.raises(ValueError, match='>= 2 folds'):
        nested_weight_selection([[1.0, 2.0], [1.0, 2.0]], weights)


def test_registry_blends_the_shipped_impedance_with_the_official_file(tmp_path):
    with pytest.raises(ValueError, match='needs a file'):
        load_adapter('blend')
    path = _random_official(tmp_path / 'official.pth')
    blend = load_adapter(f'blend:{path}')
    assert isinstance(blend, BlendAdapter) and blend.weight == BLEND_WEIGHT
    assert isinstance(blend.fitted, ImpedanceAdapter)
    assert isinstance(blend.official, OfficialAdapter)
    q0, v = np.zeros(7), np.full((15, 7), 0.2)
    np.testing.assert_allclose(
        blend.predict(q0, v), BLEND_WEIGHT * load_adapter('impedance').predict(q0, v)
        + (1 - BLEND_WEIGHT) * OfficialAdapter.from_path(path).predict(q0, v), atol=1e-12)
    with pytest.raises(FileNotFoundError):
        load_adapter(f'blend:{tmp_path / "missing.pth"}')


def test_cross_validation_refits_the_blend_once_per_fold(episodes, monkeypatch):
    from ctrl_world_ros.robot.adapters import crossval
    calls = []
    real_fit = crossval.fit_impedance
    monkeypatch.setattr(crossval, 'fit_impedance',
                        lambda *args: calls.append(1) or real_fit(*args))
    fitters = refit_fitters(['impedance'], RefitBudget(max_iterations=2))
    fitters['blend'] = blend_fitter(NaiveAdapter(), refit_fitters(
        ['impedance'], RefitBudget(max_iterations=2))['impedance'])
    report = cross_validate(episodes, {'naive': NaiveAdapter()}, fitters)
    assert len(calls) == len(episodes)  # the blend reuses its fold's impedance fit
    nested = report['blend_weights']['nested']
    assert list(nested) == ['blend'] and report['blend_weights']['grid'] == list(WEIGHT_GRID)
    for fold in report['folds']:
        scores = fold['adapters']
        grid = scores['blend']['weight_errors']
        assert grid[-1] == pytest.approx(scores['impedance']['joint_mae_rad'], rel=1e-12)
        assert grid[0] == pytest.approx(scores['naive']['joint_mae_rad'], rel=1e-12)
        assert 'weight_errors' not in scores['impedance']
        assert set(fold['gripper_mae']) == {'command', 'impedance', 'blend'}
    assert len(nested['blend']['folds']) == len(episodes)


# --- real DROID samples ----------------------------------------------------------------

@pytest.mark.shared_data
def test_a_real_fold_blend_beats_both_parts(droid_dir):
    # fold of the shortest held-out episode, a small refit budget: the blend at the shipped
    # weight is below the official weights and the refit alone on the unseen episode
    paths = sorted((droid_dir / 'droid_subset' / 'annotation').glob('*/*.json'))
    droid = load_droid_episodes(paths)
    held = min(range(len(droid)), key=lambda i: droid[i].num_steps)
    train = [e for i, e in enumerate(droid) if i != held]
    shipped = load_adapter('impedance')
    fitted = fit_impedance(train, shipped.config, ImpedanceFitConfig(
        max_iterations=20, stride=5, shrink_weight=shipped.metadata['fit']['shrink_weight']))
    official = OfficialAdapter.from_path(droid_dir / 'official_adapter' / 'model2_15_9.pth')
    chunks = extract_chunks([droid[held]])
    blend = joint_mae(BlendAdapter(fitted, official), chunks)
    assert blend < joint_mae(official, chunks) and blend < joint_mae(fitted, chunks)


def test_an_untrained_impedance_model_blends(tmp_path):
    # the blend takes any adapter pair, files need not come from a fit
    blend = BlendAdapter(ImpedanceAdapter(ImpedanceModel(ImpedanceConfig())),
                         OfficialAdapter.from_path(_random_official(tmp_path / 'o.pth')),
                         BlendConfig(0.5))
    assert np.all(np.isfinite(blend.predict(np.zeros((2, 7)), np.zeros((2, 20, 7)))))
    with pytest.raises(ValueError, match='BlendConfig'):
        BlendAdapter(NaiveAdapter(), NaiveAdapter(), 0.5)


def test_a_nested_selection_refits_each_pair_once(monkeypatch):
    from ctrl_world_ros.robot.adapters import crossval
    episodes = [_episode(seed, steps=40) for seed in range(4)]
    trained = []
    real_fit = crossval.fit_impedance
    monkeypatch.setattr(crossval, 'fit_impedance', lambda train, *args: trained.append(
        sorted(e.episode_id for e in train)) or real_fit(train, *args))
    fitters = {'blend': blend_fitter(NaiveAdapter(), refit_fitters(
        ['impedance'], RefitBudget(max_iterations=2))['impedance'])}
    report = cross_validate(episodes, {}, fitters, nested=['blend'])
    # 4 outer refits on 3 episodes, then one per pair of held-out episodes on 2
    assert len(trained) == 4 + 6
    pairs = sorted(tuple(t) for t in trained if len(t) == 2)
    assert pairs == sorted(tuple(sorted(set(range(4)) - {a, b}))
                           for a in range(4) for b in range(a))
    inner = report['blend_weights']['inner']['blend']
    for fold, chosen in zip(report['folds'], inner['folds']):
        nested = fold['adapters']['blend']['nested']
        assert nested['weight'] == WEIGHT_GRID[int(np.argmin(nested['inner_weight_errors']))]
        assert chosen['joint_mae_rad'] == fold['adapters']['blend']['weight_errors'][
            WEIGHT_GRID.index(chosen['weight'])]
    assert inner['joint_mae_rad'] == pytest.approx(np.mean([f['joint_mae_rad']
                                                            for f in inner['folds']]))
    with pytest.raises(ValueError, match='needs blend fitters'):
        cross_validate(episodes, {}, fitters, nested=['impedance'])
    with pytest.raises(ValueError, match='>= 3 episodes'):
        cross_validate(episodes[:2], {}, fitters, nested=['blend'])
