"""Tests of the impedance adapter and of leave-one-episode-out cross-validation."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ctrl_world_ros.data.droid_annotation import DroidEpisode, load_droid_episodes
from ctrl_world_ros.robot.adapters import (ImpedanceAdapter, load_adapter, NaiveAdapter,
                                           OfficialAdapter, shipped_adapter_names)
from ctrl_world_ros.robot.adapters.chunks import ChunkSet, extract_chunks
from ctrl_world_ros.robot.adapters.crossval import cross_validate, refit_fitters, RefitBudget
from ctrl_world_ros.robot.adapters.evaluation import joint_mae
from ctrl_world_ros.robot.adapters.gripper import GripperModel
from ctrl_world_ros.robot.adapters.impedance import ImpedanceConfig, ImpedanceModel, READY_POSE
from ctrl_world_ros.robot.adapters.impedance_fit import (fit_impedance, fit_impedance_chunks,
                                                         halted_chunks, ImpedanceFitConfig,
                                                         measure_command_phase)

DECOUPLED = ImpedanceConfig(hybrid=False, payload=False)
"""Independent joints: each joint's stiffness, damping and friction are identifiable."""

TRUE_STIFFNESS = np.array([120.0, 200.0, 90.0, 150.0, 60.0, 100.0, 40.0])
TRUE_DAMPING = np.array([20.0, 35.0, 15.0, 30.0, 10.0, 18.0, 8.0])
TRUE_FRICTION = np.array([1.5, 3.0, 1.0, 2.5, 0.8, 1.2, 0.5])


def _true_model() -> ImpedanceModel:
    model = ImpedanceModel(DECOUPLED)
    with torch.no_grad():
        model.log_kq.copy_(torch.from_numpy(np.log(TRUE_STIFFNESS)))
        model.log_dq.copy_(torch.from_numpy(np.log(TRUE_DAMPING)))
        model.log_fc.copy_(torch.from_numpy(np.log(TRUE_FRICTION)))
    return model


def _smooth_commands(rng: np.random.Generator, steps: int) -> np.ndarray:
    """Slowly varying commands that visit the dead zone and large speeds."""
    knots = rng.uniform(-0.8, 0.8, (steps // 20 + 2, 7))
    knots[rng.random(knots.shape) < 0.3] = 0.0
    grid = np.linspace(0, len(knots) - 1, steps)
    return np.stack([np.interp(grid, np.arange(len(knots)), knots[:, j]) for j in range(7)],
                    axis=1)


def _simulated_episode(adapter: ImpedanceAdapter, seed: int, steps: int = 150
                       ) -> DroidEpisode:
    """Return an episode whose joints are ``adapter``'s continuous response to commands."""
    rng = np.random.default_rng(seed)
    v = _smooth_commands(rng, steps)
    q0 = np.array([0.0, -0.6, 0.0, -2.4, 0.0, 1.9, 0.0]) + rng.uniform(-0.3, 0.3, 7)
    q = np.concatenate([q0[None], adapter.predict(q0, v[:-1])])
    return DroidEpisode(path=Path(f'simulated_{seed}.json'), episode_id=seed, instruction='',
                        success=True, joint_position=q, cartesian_position=np.zeros((steps, 6)),
                        gripper_position=np.zeros(steps), joint_velocity=v,
                        gripper_action=np.zeros(steps))


@pytest.fixture(scope='module')
def simulated():
    adapter = ImpedanceAdapter(_true_model())
    return [_simulated_episode(adapter, seed) for seed in range(3)]


def test_fit_recovers_a_simulated_arm():
    # chunks simulated by the model itself (its warm-up included): the fit recovers the
    # parameters; the steady-state rate per command (stiffness / damping) and the dead
    # zone (friction / stiffness) closely, the overall scale (the inertia's lag) less
    adapter = ImpedanceAdapter(_true_model())
    rng = np.random.default_rng(0)
    count = 300
    v = np.stack([_smooth_commands(rng, 40)[rng.integers(0, 25):][:15] for _ in range(count)])
    q0 = np.array([0, -0.6, 0, -2.4, 0, 1.9, 0]) + rng.uniform(-0.3, 0.3, (count, 7))
    targets = adapter.predict(q0, v) + rng.normal(0, 1e-4, (count, 15, 7))
    chunks = ChunkSet(q0, v, targets, np.zeros(count, dtype=np.int64),
                      np.zeros(count, dtype=np.int64))
    model = fit_impedance_chunks(chunks, DECOUPLED, ImpedanceFitConfig(max_iterations=100,
                                                                       prior_weight=0.0))
    stiffness, damping, friction = (getattr(model, name).detach().exp().numpy()
                                    for name in ('log_kq', 'log_dq', 'log_fc'))
    np.testing.assert_allclose(stiffness / damping, TRUE_STIFFNESS / TRUE_DAMPING, rtol=0.05)
    np.testing.assert_allclose(friction / stiffness, TRUE_FRICTION / TRUE_STIFFNESS, rtol=0.1)
    np.testing.assert_allclose(stiffness, TRUE_STIFFNESS, rtol=0.35)


def test_fit_on_simulated_episodes_predicts_them(simulated):
    # whole episodes: the arm's history before a chunk is not the model's warm-up, the
    # fit trades the overall scale for it but keeps the steady-state rate per command
    model = fit_impedance_chunks(extract_chunks(simulated, stride=3), DECOUPLED,
                                 ImpedanceFitConfig(max_iterations=60, prior_weight=0.0))
    ratio = (model.log_kq - model.log_dq).detach().exp().numpy()
    np.testing.assert_allclose(ratio, TRUE_STIFFNESS / TRUE_DAMPING, rtol=0.1)
    evaluation = extract_chunks(simulated)
    truth = joint_mae(ImpedanceAdapter(_true_model()), evaluation)
    assert joint_mae(ImpedanceAdapter(model), evaluation) <= 1.05 * truth
    assert truth < 0.05 * joint_mae(NaiveAdapter(), evaluation)


def test_friction_makes_a_dead_zone():
    adapter = ImpedanceAdapter(_true_model())
    q0 = np.zeros(7)
    # below friction / (0.2 stiffness) the joints stick; well above it they move
    small = np.tile(0.5 * TRUE_FRICTION / (0.2 * TRUE_STIFFNESS), (15, 1))
    np.testing.assert_allclose(adapter.predict(q0, small), 0.0, atol=1e-12)
    large = adapter.predict(q0, np.full((15, 7), 0.5))
    assert np.all(np.diff(large[:, :], axis=0) > 0)


def test_command_phase_delays_the_response():
    def adapter(phase: float) -> ImpedanceAdapter:
        config = ImpedanceConfig(hybrid=False, payload=False, command_phase=phase,
                                 warmup_steps=0)
        return ImpedanceAdapter(ImpedanceModel(config))

    v = np.full((3, 7), 0.6)
    assert np.all(adapter(0.1).predict(np.zeros(7), v)[0] > adapter(0.9).predict(np.zeros(7),
                                                                                 v)[0])


def test_any_length_batching_and_rescaling():
    adapter = ImpedanceAdapter(ImpedanceModel(ImpedanceConfig(payload=True)))
    rng = np.random.default_rng(0)
    q0 = np.array([0, -0.6, 0, -2.4, 0, 1.9, 0]) + rng.uniform(-0.3, 0.3, (3, 7))
    v = rng.uniform(-0.6, 0.6, (3, 32, 7))
    long = adapter.predict(q0, v)
    assert long.shape == (3, 32, 7) and np.all(np.isfinite(long))
    np.testing.assert_allclose(long[:, :7], adapter.predict(q0, v[:, :7]))
    np.testing.assert_allclose(long[1], adapter.predict(q0[1], v[1]), atol=1e-12)
    # DROID rescales a vector whose largest element exceeds 1
    np.testing.assert_allclose(adapter.predict(q0, 3 * v / np.abs(v).max(-1, keepdims=True)),
                               adapter.predict(q0, v / np.abs(v).max(-1, keepdims=True)))


def test_round_trip_and_bad_files(tmp_path):
    adapter = ImpedanceAdapter(ImpedanceModel(ImpedanceConfig(payload=True)), {'note': 'x'})
    q0, v = np.zeros((2, 7)), np.full((2, 15, 7), 0.3)
    adapter.gripper = GripperModel(delay=2, gain=0.4, rate=0.1)
    copy = ImpedanceAdapter.load(adapter.save(tmp_path / 'a.json'))
    np.testing.assert_array_equal(copy.predict(q0, v), adapter.predict(q0, v))
    assert copy.metadata == {'note': 'x'} and copy.config == adapter.config
    assert copy.gripper == adapter.gripper
    data = json.loads((tmp_path / 'a.json').read_text())
    assert set(data['physical']) >= {'joint_stiffness', 'inertia', 'friction'}
    data['parameters']['log_kq'] = [1.0, 2.0]
    (tmp_path / 'b.json').write_text(json.dumps(data))
    with pytest.raises(ValueError, match="'log_kq' has shape"):
        ImpedanceAdapter.load(tmp_path / 'b.json')
    (tmp_path / 'c.json').write_text('{"format": "ctrl_world_ros.tracking_adapter"}')
    with pytest.raises(ValueError, match='not an impedance-adapter file'):
        ImpedanceAdapter.load(tmp_path / 'c.json')
    with pytest.raises(FileNotFoundError):
        load_adapter(f'impedance:{tmp_path / "missing.json"}')


@pytest.mark.parametrize('kwargs, message', [
    ({'command_phase': 1.0}, 'command_phase'),
    ({'substeps': 0}, 'substeps'),
    ({'warmup_steps': -1}, 'warmup_steps'),
    ({'hybrid': False}, 'payload needs hybrid'),
])
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ImpedanceConfig(**kwargs)


def test_fit_config_rejects_bad_values():
    with pytest.raises(ValueError, match='max_iterations'):
        ImpedanceFitConfig(max_iterations=0)
    with pytest.raises(ValueError, match='-1'):
        ImpedanceFitConfig(prior_weight=-1.0)
    with pytest.raises(ValueError, match='epochs'):
        RefitBudget(epochs=0)


def test_halted_chunks_are_detected_and_left_out(simulated):
    episode = simulated[0]
    q = episode.joint_position.copy()
    q[60:80] = q[60]  # the controller halts: the arm stands still while commanded
    v = episode.joint_velocity.copy()
    v[60:80] = 0.5
    halted = DroidEpisode(path=episode.path, episode_id=episode.episode_id, instruction='',
                          success=True, joint_position=q,
                          cartesian_position=episode.cartesian_position,
                          gripper_position=episode.gripper_position, joint_velocity=v,
                          gripper_action=episode.gripper_action)
    mask = halted_chunks(extract_chunks([halted]))
    starts = extract_chunks([halted]).start
    assert mask[(starts >= 50) & (starts < 75)].all() and not mask[starts >= 85].any()
    adapter = fit_impedance([halted], DECOUPLED, ImpedanceFitConfig(max_iterations=2))
    assert adapter.metadata['halted_chunks_left_out'] > 0


def test_cross_validation_refits_each_fold(simulated):
    fitters = refit_fitters(['impedance'], RefitBudget(max_iterations=3))
    folds = []
    report = cross_validate(simulated, {'naive': NaiveAdapter()}, fitters, on_fold=folds.append)
    assert report['episodes'] == 3 and len(report['folds']) == 3 and folds == report['folds']
    for index, fold in enumerate(report['folds']):
        assert fold['held_out']['episode_id'] == str(index)
        assert str(index) not in fold['train_episodes']
        assert fold['adapters']['impedance']['refit'] and not fold['adapters']['naive']['refit']
        assert set(fold['gripper_mae']) == {'command', 'impedance'}
    naive = [f['adapters']['naive']['joint_mae_rad'] for f in report['folds']]
    assert report['mean']['naive']['joint_mae_rad'] == pytest.approx(np.mean(naive))
    assert report['best'] == 'impedance'
    with pytest.raises(ValueError, match='>= 2 episodes'):
        cross_validate(simulated[:1], {'naive': NaiveAdapter()}, {})
    with pytest.raises(ValueError, match='cannot refit'):
        refit_fitters(['official'])


# --- real DROID samples ----------------------------------------------------------------

@pytest.fixture(scope='module')
def droid_episodes(droid_dir):
    """Every DROID episode with 15 Hz commands in ../shared (train and val)."""
    return load_droid_episodes(sorted((droid_dir / 'droid_subset' / 'annotation').glob(
        '*/*.json')))


@pytest.mark.shared_data
def test_shipped_impedance_fits_the_samples(droid_dir, droid_episodes):
    assert 'impedance' in shipped_adapter_names()
    shipped = load_adapter('impedance')
    official = OfficialAdapter.from_path(droid_dir / 'official_adapter' / 'model2_15_9.pth')
    chunks = extract_chunks(droid_episodes)
    # fit on these episodes: an in-sample check that the file is the fitted one
    assert joint_mae(shipped, chunks) <= joint_mae(official, chunks)
    assert shipped.metadata['fit_episodes'] == [str(e.episode_id) for e in droid_episodes]


@pytest.mark.shared_data
def test_a_real_fold_generalises(droid_episodes):
    # fold of the shortest held-out episode, tiny budget: the refit already beats naive
    # tenfold on the unseen episode
    held = min(range(len(droid_episodes)), key=lambda i: droid_episodes[i].num_steps)
    train = [e for i, e in enumerate(droid_episodes) if i != held]
    adapter = fit_impedance(train, load_adapter('impedance').config,
                            ImpedanceFitConfig(max_iterations=20, stride=5))
    chunks = extract_chunks([droid_episodes[held]])
    assert joint_mae(adapter, chunks) < 0.1 * joint_mae(NaiveAdapter(), chunks)


@pytest.mark.shared_data
def test_commands_arrive_near_the_end_of_a_step(droid_dir):
    # DROID's recorded targets are q + 0.2 v with q the joints when the command arrived
    paths = sorted((droid_dir / 'droid_subset' / 'annotation').glob('*/*.json'))
    phase = measure_command_phase(paths)
    assert phase == pytest.approx(ImpedanceConfig().command_phase, abs=0.01)
    clips = sorted((droid_dir / 'droid_new_setup').glob('annotation/*/*.json'))
    with pytest.raises(ValueError, match='no 15 Hz field'):
        measure_command_phase(clips[:1])


# --- pose-dependent torque offsets, shrinkage ------------------------------------------

def test_pose_bias_acts_away_from_the_ready_pose():
    plain = ImpedanceModel(DECOUPLED)
    posed = ImpedanceModel(ImpedanceConfig(hybrid=False, payload=False, pose_bias=True))
    gain = np.zeros((7, 7))
    gain[1, 1] = 40.0  # joint 2 pushed along its own offset from the ready pose
    with torch.no_grad():
        posed.bias_gain.copy_(torch.from_numpy(gain.ravel()))
    ready = np.array(READY_POSE)
    v = np.full((15, 7), 0.3)
    np.testing.assert_allclose(ImpedanceAdapter(posed).predict(ready, v),
                               ImpedanceAdapter(plain).predict(ready, v), atol=1e-12)
    away = ready + np.array([0.0, 0.2, 0, 0, 0, 0, 0])
    delta = ImpedanceAdapter(posed).predict(away, v) - ImpedanceAdapter(plain).predict(away, v)
    assert delta[-1, 1] > 1e-3 and np.all(np.abs(np.delete(delta, 1, axis=1)) < 1e-12)


def test_fit_with_pose_bias_learns_a_pose_dependent_load():
    truth = ImpedanceModel(ImpedanceConfig(hybrid=False, payload=False, pose_bias=True))
    gain = np.zeros((7, 7))
    gain[1, 1], gain[3, 1] = 60.0, -40.0
    with torch.no_grad():
        truth.load_parameters_dict({**_true_model().parameters_dict(),
                                    'bias_gain': gain.ravel().tolist()})
    episodes = [_simulated_episode(ImpedanceAdapter(truth), seed) for seed in range(3)]
    chunks = extract_chunks(episodes, stride=3)
    fit = ImpedanceFitConfig(max_iterations=60, prior_weight=0.0)
    errors = {}
    for pose_bias in (False, True):
        config = ImpedanceConfig(hybrid=False, payload=False, pose_bias=pose_bias)
        model = fit_impedance_chunks(chunks, config, fit)
        errors[pose_bias] = joint_mae(ImpedanceAdapter(model), extract_chunks(episodes))
    assert errors[True] < 0.7 * errors[False]


def test_files_without_the_pose_gains_still_load(tmp_path):
    adapter = ImpedanceAdapter(ImpedanceModel(ImpedanceConfig()))
    data = adapter.to_json()
    del data['parameters']['bias_gain']  # written before the pose-dependent offsets
    (tmp_path / 'old.json').write_text(json.dumps(data))
    q0, v = np.zeros((2, 7)), np.full((2, 15, 7), 0.3)
    np.testing.assert_array_equal(ImpedanceAdapter.load(tmp_path / 'old.json').predict(q0, v),
                                  adapter.predict(q0, v))
    data['config']['pose_bias'] = True  # a structure that uses them needs them
    (tmp_path / 'posed.json').write_text(json.dumps(data))
    with pytest.raises(ValueError, match='differ from the expected'):
        ImpedanceAdapter.load(tmp_path / 'posed.json')


def test_shrinkage_pulls_the_joints_together(simulated):
    chunks = extract_chunks(simulated, stride=5)
    spread = {}
    for weight in (0.0, 1.0):
        fit = ImpedanceFitConfig(max_iterations=30, prior_weight=0.0, shrink_weight=weight)
        model = fit_impedance_chunks(chunks, DECOUPLED, fit)
        spread[weight] = float(model.log_kq.detach().std())
    assert spread[1.0] < 0.5 * spread[0.0]
    for name in ('shrink_weight', 'pose_bias_weight'):
        with pytest.raises(ValueError, match=name):
            ImpedanceFitConfig(**{name: -1.0})


def test_refits_use_the_fit_settings_of_the_shipped_file(monkeypatch):
    from ctrl_world_ros.robot.adapters import crossval
    shipped = ImpedanceAdapter(ImpedanceModel(ImpedanceConfig()), {'fit': {
        'shrink_weight': 0.3, 'pose_bias_weight': 0.02, 'removed_setting': 1}})
    monkeypatch.setattr(crossval, 'shipped_adapter_names', lambda: ('impedance',))
    monkeypatch.setattr(crossval, 'load_adapter', lambda spec: shipped)
    recipe = crossval._shipped_impedance_fit()
    assert recipe.shrink_weight == 0.3 and recipe.pose_bias_weight == 0.02
    assert recipe.max_iterations == ImpedanceFitConfig.max_iterations


def test_a_recipe_fitter_refits_the_structure_and_settings_of_its_file(simulated):
    from ctrl_world_ros.robot.adapters.crossval import recipe_fitter
    recipe = ImpedanceAdapter(ImpedanceModel(ImpedanceConfig(
        hybrid=False, payload=False, pose_bias=True)), {'fit': {'pose_bias_weight': 0.05,
                                                                'prior_weight': 0.0}})
    fitted = recipe_fitter(recipe, RefitBudget(max_iterations=2))(simulated[:2], {})
    assert fitted.config == recipe.config
    assert fitted.metadata['fit']['pose_bias_weight'] == 0.05
    assert fitted.metadata['fit']['max_iterations'] == 2
    assert fitted.metadata['fit_episodes'] == ['0', '1']
