"""Tests of adapter histories: validation, chunk histories and the impedance observer."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from ctrl_world_ros.data.droid_annotation import DroidEpisode
from ctrl_world_ros.robot.actions import normalize_joint_velocity
from ctrl_world_ros.robot.adapters import ImpedanceAdapter, NaiveAdapter
from ctrl_world_ros.robot.adapters.base import AdapterHistory, HistoryBuffer
from ctrl_world_ros.robot.adapters.chunks import chunk_histories, extract_chunks
from ctrl_world_ros.robot.adapters.evaluation import (closed_loop_chunks, joint_mae,
                                                      predict_chunks, roll_closed_loop,
                                                      score_closed_loop)
from ctrl_world_ros.robot.adapters.impedance import (HistoryConfig, ImpedanceConfig,
                                                     ImpedanceModel, OBSERVER_HISTORY)
from ctrl_world_ros.robot.adapters.impedance_fit import select_history

READY = np.array([0.0, -0.6, 0.0, -2.4, 0.0, 1.9, 0.0])
TORQUE = np.array([0.6, -0.8, 0.5, 0.7, -0.4, 0.6, -0.5])
"""A constant external joint torque (model units): a drift of a few mrad per step."""


def _adapter(history: HistoryConfig = HistoryConfig(), warmup_steps: int = 3
             ) -> ImpedanceAdapter:
    """Independent joints with fixed physical values (no payload, no Jacobian)."""
    config = ImpedanceConfig(hybrid=False, payload=False, warmup_steps=warmup_steps)
    model = ImpedanceModel(config)
    with torch.no_grad():
        model.log_kq.copy_(torch.log(torch.tensor([120., 200., 90., 150., 60., 100., 40.])))
        model.log_dq.copy_(torch.log(torch.tensor([20., 35., 15., 30., 10., 18., 8.])))
        model.log_fc.copy_(torch.log(torch.tensor([1.5, 3.0, 1.0, 2.5, 0.8, 1.2, 0.5])))
    return ImpedanceAdapter(model, history=history)


def _commands(seed: int, steps: int) -> np.ndarray:
    """Slowly varying commands, DROID-normalised."""
    rng = np.random.default_rng(seed)
    knots = rng.uniform(-0.7, 0.7, (steps // 20 + 2, 7))
    grid = np.linspace(0, len(knots) - 1, steps)
    return np.stack([np.interp(grid, np.arange(len(knots)), knots[:, j]) for j in range(7)],
                    axis=1)


def _episode(seed: int, torque=None, steps: int = 80) -> DroidEpisode:
    """Return an episode the model itself produces continuously, optionally under a torque."""
    v = _commands(seed, steps)
    q0 = READY + np.random.default_rng(seed).uniform(-0.2, 0.2, 7)
    disturbance = None if torque is None else torch.from_numpy(np.asarray(torque))[None]
    with torch.no_grad():
        q, _ = _adapter().simulate(torch.from_numpy(q0)[None],
                                   torch.from_numpy(normalize_joint_velocity(v[:-1]))[None],
                                   disturbance=disturbance)
    positions = np.concatenate([q0[None], q[0].numpy()])
    return DroidEpisode(path=Path(f'history_{seed}.json'), episode_id=seed, instruction='',
                        success=True, joint_position=positions,
                        cartesian_position=np.zeros((steps, 6)),
                        gripper_position=np.zeros(steps), joint_velocity=v,
                        gripper_action=np.zeros(steps))


def _history(episode: DroidEpisode, start: int, steps: int) -> AdapterHistory:
    return AdapterHistory(episode.joint_velocity[start - steps:start],
                          episode.joint_position[start - steps:start + 1])


def test_history_shapes_and_values_are_checked():
    with pytest.raises(ValueError, match='P >= 1'):
        AdapterHistory(np.zeros((0, 7)), np.zeros((1, 7)))
    with pytest.raises(ValueError, match='one more step'):
        AdapterHistory(np.zeros((3, 7)), np.zeros((3, 7)))
    with pytest.raises(ValueError, match='NaN or Inf'):
        AdapterHistory(np.full((2, 7), np.nan), np.zeros((3, 7)))
    history = AdapterHistory(np.arange(35.).reshape(5, 7), np.arange(42.).reshape(6, 7))
    last = history.last(2)
    assert last.steps == 2 and history.last(9).steps == 5
    np.testing.assert_array_equal(last.positions, history.positions[-3:])
    with pytest.raises(ValueError, match='steps must be an int >= 1'):
        history.last(0)


def test_a_history_that_does_not_end_at_q0_is_refused():
    adapter = _adapter(HistoryConfig(steps=2))
    v = np.zeros((15, 7))
    history = AdapterHistory(np.zeros((2, 7)), np.tile(READY, (3, 1)))
    with pytest.raises(ValueError, match='from q0'):
        adapter.predict(READY + 0.01, v, history)
    with pytest.raises(ValueError, match='do not match q0'):
        adapter.predict(READY[None], v[None], history)
    batched = AdapterHistory(np.zeros((2, 2, 7)), np.tile(READY, (2, 3, 1)))
    with pytest.raises(ValueError, match='batch sizes differ'):
        adapter.predict(np.tile(READY, (3, 1)), np.zeros((3, 15, 7)), batched)
    with pytest.raises(ValueError, match='AdapterHistory or None'):
        adapter.predict(READY, v, 'history')


def test_adapters_without_history_use_ignore_it():
    episode = _episode(0)
    history = _history(episode, 30, 5)
    q0, v = episode.joint_position[30], episode.joint_velocity[30:45]
    for adapter in (NaiveAdapter(), _adapter()):  # the second: steps 0
        np.testing.assert_array_equal(adapter.predict(q0, v, history), adapter.predict(q0, v))


def test_a_still_history_changes_nothing():
    # at rest (no command, no motion) the observer starts the chunk from rest, as the
    # adapter without a history does with no warm-up; the torque estimate is 0
    v = _commands(3, 15)
    still = AdapterHistory(np.zeros((10, 7)), np.tile(READY, (11, 1)))
    plain = _adapter(warmup_steps=0)
    for config in (HistoryConfig(steps=10, gain=1.0),
                   HistoryConfig(steps=10, gain=1.0, disturbance=True)):
        adapter = plain.with_history(config)
        np.testing.assert_allclose(adapter.predict(READY, v, still), plain.predict(READY, v),
                                   atol=1e-12)
        np.testing.assert_allclose(adapter.estimate_disturbance(still), 0.0, atol=1e-9)


def test_the_observer_continues_the_arm_state():
    # the episode is the model's own continuous response: a history of its last steps
    # gives the chunk the arm's real velocity, the warm-up from rest only guesses it
    episodes = [_episode(seed) for seed in range(2)]
    chunks = extract_chunks(episodes)
    plain = _adapter()
    observer = plain.with_history(HistoryConfig(steps=5, gain=1.0))
    without = joint_mae(plain, chunks)
    with_history = joint_mae(observer, chunks, episodes, 5)
    assert with_history < 0.3 * without
    # chunks at the episode start have no history: predicted as without one
    first = chunks.start == 0
    np.testing.assert_array_equal(predict_chunks(observer, chunks, episodes, 5)[first],
                                  plain.predict(chunks.q0[first], chunks.velocities[first]))


def test_the_disturbance_observer_predicts_a_known_torque_better():
    episodes = [_episode(seed, TORQUE) for seed in range(2)]
    chunks = extract_chunks(episodes)
    plain = _adapter()
    warm = plain.with_history(HistoryConfig(steps=10, gain=1.0))
    observer = plain.with_history(HistoryConfig(steps=10, gain=1.0, disturbance=True,
                                                ridge=1e-6))
    late = chunks.start >= 10  # a full history of 10 steps
    errors = {}
    for name, adapter in (('plain', plain), ('warm', warm), ('observer', observer)):
        predicted = predict_chunks(adapter, chunks, episodes, 10)
        errors[name] = float(np.mean(np.abs(predicted - chunks.targets)[late]))
    assert errors['observer'] < 0.6 * errors['warm'] and errors['warm'] < errors['plain']
    # from the episode start the history simulation is the episode's own (the same
    # warm-up): the estimate is the torque up to the linearisation
    estimate = observer.estimate_disturbance(_history(episodes[0], 10, 10))
    np.testing.assert_allclose(estimate, TORQUE, atol=0.05)


def test_chunk_histories_group_by_available_steps():
    episodes = [_episode(0, steps=40), _episode(1, steps=40)]
    chunks = extract_chunks(episodes)
    groups = chunk_histories(episodes, chunks, 7)
    seen = np.concatenate([indices for indices, _ in groups])
    assert sorted(seen) == list(range(len(chunks)))
    for indices, history in groups:
        starts = chunks.start[indices]
        if history is None:
            assert np.all(starts == 0)
            continue
        assert np.all(np.minimum(starts, 7) == history.steps)
        np.testing.assert_array_equal(history.positions[:, -1], chunks.q0[indices])
    with pytest.raises(ValueError, match='does not start'):
        chunk_histories(episodes[::-1], chunks, 7)
    with pytest.raises(ValueError, match='int >= 0'):
        chunk_histories(episodes, chunks, -1)
    with pytest.raises(ValueError, match='needs the episodes'):
        predict_chunks(_adapter(), chunks, None, 3)


def test_select_history_prefers_the_disturbance_estimate_under_a_torque():
    episodes = [_episode(seed, TORQUE) for seed in range(2)]
    candidates = (HistoryConfig(), HistoryConfig(steps=5, gain=1.0),
                  HistoryConfig(steps=10, gain=1.0, disturbance=True, ridge=1e-6))
    chosen = select_history(_adapter(), episodes, candidates)
    assert chosen.history_config == candidates[2]
    errors = [row['joint_mae_rad'] for row in chosen.metadata['history_selection']]
    assert errors[2] == min(errors) and len(errors) == 3
    with pytest.raises(ValueError, match='no history candidate'):
        select_history(_adapter(), episodes, ())


def test_history_settings_are_checked_and_saved(tmp_path):
    for kwargs, message in (({'steps': -1}, 'steps'), ({'steps': True}, 'steps'),
                            ({'gain': -0.5}, 'gain'), ({'gain': float('nan')}, 'gain'),
                            ({'steps': 3, 'disturbance': True, 'ridge': 0.0}, 'ridge'),
                            ({'disturbance': True}, 'needs history steps')):
        with pytest.raises(ValueError, match=message):
            HistoryConfig(**kwargs)
    config = HistoryConfig(steps=4, gain=0.5, disturbance=True, ridge=1e-3)
    adapter = _adapter(config)
    copy = ImpedanceAdapter.load(adapter.save(tmp_path / 'a.json'))
    assert copy.history_config == config
    episode = _episode(2, TORQUE)
    history = _history(episode, 20, 4)
    q0, v = episode.joint_position[20], episode.joint_velocity[20:35]
    np.testing.assert_array_equal(copy.predict(q0, v, history), adapter.predict(q0, v, history))
    with pytest.raises(ValueError, match='must be a HistoryConfig'):
        ImpedanceAdapter(adapter.model, history={'steps': 1})


def test_the_history_buffer_keeps_the_last_steps_and_starts_empty():
    buffer = HistoryBuffer(4)
    with pytest.raises(ValueError, match='reset the history buffer'):
        buffer.record(np.zeros((2, 7)), np.zeros((2, 7)))
    buffer.reset(READY)
    assert buffer.history() is None  # no step yet: the adapter predicts without one
    v = np.arange(21.).reshape(3, 7)
    q = READY + np.arange(1., 4.)[:, None]
    buffer.record(v, q)
    short = buffer.history()
    assert short.steps == 3  # fewer than 4 steps so far
    np.testing.assert_array_equal(short.positions, np.concatenate([READY[None], q]))
    buffer.record(v + 100, q + 100)
    full = buffer.history()
    assert full.steps == 4
    np.testing.assert_array_equal(full.velocities, np.concatenate([v[2:], v + 100]))
    np.testing.assert_array_equal(full.positions, np.concatenate([q[1:], q + 100]))
    buffer.reset(READY)
    assert buffer.history() is None
    none = HistoryBuffer(0)
    none.reset(READY)
    none.record(v, q)
    assert none.history() is None
    with pytest.raises(ValueError, match='one shape'):
        buffer.record(v, q[:2])
    for steps in (-1, True, 2.0):
        with pytest.raises(ValueError, match='int >= 0'):
            HistoryBuffer(steps)


def test_the_closed_loop_feeds_back_the_adapters_own_predictions():
    episode = _episode(4, TORQUE, steps=50)  # 3 back-to-back chunks
    adapter = _adapter(OBSERVER_HISTORY)
    assert adapter.history_steps == 10 and NaiveAdapter().history_steps == 0
    rolled = roll_closed_loop(adapter, episode)
    assert rolled.shape == (45, 7) and closed_loop_chunks(episode) == 3
    q, v = episode.joint_position, episode.joint_velocity
    np.testing.assert_array_equal(rolled[:15], adapter.predict(q[0], v[:15]))  # no history
    own = np.concatenate([q[:1], rolled])
    second = adapter.predict(rolled[14], v[15:30], AdapterHistory(v[5:15], own[5:16]))
    np.testing.assert_array_equal(rolled[15:30], second)
    assert not np.allclose(second, adapter.predict(rolled[14], v[15:30]))
    third = adapter.predict(rolled[29], v[30:45], AdapterHistory(v[20:30], own[20:31]))
    np.testing.assert_array_equal(rolled[30:], third)
    score = score_closed_loop(adapter, episode)
    error = np.abs(rolled - q[1:46])
    assert score.joint_mae_rad == pytest.approx(error.mean())
    assert score.final_joint_error_rad == pytest.approx(error[-1].mean())
    assert score.chunk_joint_mae_rad == pytest.approx(error.reshape(3, -1).mean(axis=1))
    # without a history the chunks just start where the last one ended (small
    # commands: the naive integration stays inside the joint limits)
    slow = replace(episode, joint_velocity=0.1 * v)
    naive = roll_closed_loop(NaiveAdapter(), slow)
    np.testing.assert_allclose(naive, NaiveAdapter().predict(q[0], 0.1 * v[:45]), atol=1e-12)
    with pytest.raises(ValueError, match='too short'):
        roll_closed_loop(adapter, _episode(5, steps=15))
