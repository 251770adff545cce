"""Quality evaluation: metrics, the open-loop rollout, and the evaluate CLI end to end."""

from dataclasses import replace
import json

import numpy as np
import pytest
import torch

from ctrl_world_ros.cli.main import main
from ctrl_world_ros.data.episode_frames import find_episodes
from ctrl_world_ros.evaluation.comparison import (
    bootstrap_interval, clip_differences, paired_comparison)
from ctrl_world_ros.evaluation.metrics import clip_metrics, moving_mask, segment_psnr_moving
from ctrl_world_ros.evaluation.quality import (
    copy_last, imagine, load_clips, new_frames_per_chunk, score)
from ctrl_world_ros.model.config import get_config
from ctrl_world_ros.model.sampler import get_sampler_preset
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.rollout.history import HistoryConfig


@pytest.fixture(autouse=True, scope='module')
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def test_metrics_reward_the_truth_and_find_the_moving_pixels():
    truth = torch.zeros(4, 3, 32, 32)
    truth[:, :, 8:16, 8:16] = torch.linspace(0.2, 0.8, 4)[:, None, None, None]
    first = truth[0]
    mask = moving_mask(truth, first)
    assert int(mask.sum()) == 64 and bool(mask[10, 10]) and not bool(mask[0, 0])
    perfect = clip_metrics(truth, truth, mask)
    still = clip_metrics(first[None].expand_as(truth), truth, mask)
    assert perfect['psnr'] > 90 and perfect['ssim'] == pytest.approx(1.0)
    assert still['psnr_moving'] < still['psnr']  # the error sits in the moving region
    assert still['psnr_moving'] < 20
    assert 'psnr_moving' not in clip_metrics(truth, truth, torch.zeros(32, 32, dtype=bool))
    half_right = torch.cat([truth[:2], first[None].expand(2, -1, -1, -1)])
    early, late = segment_psnr_moving(half_right, truth, mask, 2)
    assert early > 90 and late < 20  # the second segment holds all the error
    with pytest.raises(ValueError, match='do not split'):
        segment_psnr_moving(truth, truth, mask, 3)


def _per_clip(values_by_view):
    return {view: {'psnr_moving': values} for view, values in values_by_view.items()}


def test_paired_comparison_measures_differences_clip_by_clip():
    per_clip = {
        'model': _per_clip({'a': [14.0, 15.0, 16.0, 13.0], 'b': [12.0, 12.0, 12.0, 12.0]}),
        'same': _per_clip({'a': [14.0, 15.0, 16.0, 13.0], 'b': [12.0, 12.0, 12.0, 12.0]}),
        'worse': _per_clip({'a': [12.0, 13.0, 14.0, 14.0], 'b': [11.0, 11.0, 11.0, 12.0]}),
        'one_view': _per_clip({'a': [15.0, 16.0, 17.0, 14.0], 'b': [None] * 4}),
    }
    assert clip_differences(per_clip, 'model', 'worse') == [1.5, 1.5, 1.5, -0.5]
    assert clip_differences(per_clip, 'model', 'one_view') == [-1.0] * 4  # on view a only
    comparison = paired_comparison(per_clip, 'model')
    assert comparison['reference'] == 'model' and set(comparison['vs']) == {
        'same', 'worse', 'one_view'}
    assert comparison['vs']['same'] == {'difference': 0.0, 'ci95': [0.0, 0.0], 'wins': 0,
                                        'clips': 4}
    worse = comparison['vs']['worse']
    assert worse['difference'] == pytest.approx(1.0) and worse['wins'] == 3
    assert -0.5 <= worse['ci95'][0] < 1.0 < worse['ci95'][1] <= 1.5
    assert comparison['vs']['one_view']['ci95'] == [-1.0, -1.0]
    with pytest.raises(ValueError, match='reference'):
        paired_comparison(per_clip, 'missing')
    low, high = bootstrap_interval(np.random.default_rng(1).normal(2.0, 1.0, 400))
    assert 1.7 < low < 2.0 < high < 2.3


def test_imagine_rolls_out_every_chunk(sim_dataset):
    torch.manual_seed(0)
    model = CtrlWorldModel(get_config('tiny')).eval()
    config = model.config
    frames = 2 * new_frames_per_chunk(model)
    clips, _ = load_clips(find_episodes([sim_dataset]), config.view_height,
                          config.view_width, frames)
    assert clips
    sampler = get_sampler_preset('fast')
    history = HistoryConfig(indices=(0, -1))
    predicted = imagine(model, clips[:3], 2, history, sampler, batch_size=2, progress=False)
    assert predicted.shape == (3, frames) + clips[0].images.shape[1:]
    assert predicted.dtype == np.uint8
    again = imagine(model, clips[:3], 2, history, sampler, batch_size=2, progress=False)
    np.testing.assert_array_equal(predicted, again)  # seeded
    results = score({'copy_last': copy_last(clips[:3], frames), 'model': predicted},
                    clips[:3])
    assert set(results['methods']) == {'copy_last', 'model'}
    assert set(results['unavailable']) == {'lpips', 'fid', 'fvd'}


def test_evaluate_quality_cli_writes_the_reports(sim_dataset, tmp_path, capsys):
    out = tmp_path / 'report'
    code = main(['evaluate', 'quality', '--episodes', str(sim_dataset), '--model', 'tiny',
                 '--chunks', '2', '--out', str(out), '--quiet', '--history-modes', 'stride',
                 'pose', '--block-persistence'])
    assert code == 0
    results = json.loads((out / 'quality.json').read_text())
    names = set(results['methods'])
    assert names == {'copy_last', 'vae_reconstruction', 'tiny:stride', 'tiny:pose'}
    for table in results['methods'].values():
        assert set(table) == {'exterior_1', 'exterior_2', 'wrist', 'mean'}
        assert set(table['mean']) == {'psnr', 'ssim', 'psnr_moving', 'ssim_moving'}
    assert results['clips'] >= 1 and results['chunks'] == 2
    report = (out / 'quality.md').read_text()
    assert '| copy_last |' in report and 'tiny:stride against each method' in report
    assert (out / 'strip.png').stat().st_size > 0 and (out / 'horizon.png').stat().st_size > 0
    comparison = results['comparison']
    assert comparison['reference'] == 'tiny:stride'
    assert set(comparison['vs']) == {'copy_last', 'vae_reconstruction', 'tiny:pose'}
    for entry in comparison['vs'].values():
        assert entry['ci95'][0] <= entry['difference'] <= entry['ci95'][1]
        assert entry['clips'] == results['clips']
    assert comparison['vs']['copy_last']['difference'] == pytest.approx(
        results['methods']['tiny:stride']['mean']['psnr_moving']
        - results['methods']['copy_last']['mean']['psnr_moving'], abs=1e-6)
    assert results['horizon_segment_frames'] == results['frames'] // 2  # frames per chunk
    assert all(len(values) == 2 for values in results['horizon'].values())
    assert len(results['per_clip']['tiny:pose']['wrist']['ssim']) == results['clips']
    persistence = results['block_persistence']
    assert set(persistence) == {'copy_last', 'vae_reconstruction', 'tiny:stride', 'tiny:pose'}
    assert len(persistence['tiny:pose']['per_chunk']) == 2 and persistence['copy_last']['seen']
    assert '#### Block persistence' in report
    capsys.readouterr()
    assert main(['evaluate', 'quality', '--episodes', str(sim_dataset), '--model', 'tiny',
                 '--chunks', '500', '--out', str(out), '--quiet']) == 2
    assert 'no episode has' in capsys.readouterr().err
    assert main(['evaluate', 'quality', '--episodes', str(sim_dataset), '--model', 'tiny',
                 '--references-only', '--ablation', 'x=tiny', '--out', str(out)]) == 2
    assert '--references-only' in capsys.readouterr().err
    for naming in (['--name', 'x', '--ablation', 'x=tiny'], ['--ablation', 'copy_last=tiny'],
                   ['--name', 'a:b']):
        assert main(['evaluate', 'quality', '--episodes', str(sim_dataset), '--model', 'tiny',
                     '--out', str(out), *naming]) == 2
        error = capsys.readouterr().err
        assert 'model name' in error or 'must be unique' in error, error
    assert main(['evaluate', 'quality', '--episodes', str(sim_dataset), '--model', 'tiny',
                 '--name', 'mine', '--chunks', '1', '--max-clips', '1', '--history-modes',
                 'stride', '--out', str(tmp_path / 'named'), '--quiet']) == 0
    named = json.loads((tmp_path / 'named' / 'quality.json').read_text())
    assert 'mine:stride' in named['methods'] and set(named['models']) == {'mine'}
    assert named['comparison']['reference'] == 'mine:stride'
    assert main(['evaluate', 'quality', '--episodes', str(sim_dataset), '--model', 'tiny',
                 '--chunks', '2', '--out', str(out), '--quiet', '--references-only',
                 '--block-persistence']) == 0
    references = json.loads((out / 'quality.json').read_text())
    assert set(references['methods']) == {'copy_last', 'vae_reconstruction'}
    assert 'comparison' not in references and set(references['block_persistence']) == {
        'copy_last', 'vae_reconstruction'}


def test_a_single_view_model_is_scored_on_its_view(sim_dataset):
    torch.manual_seed(0)
    model = CtrlWorldModel(replace(get_config('tiny'), num_views=1)).eval()
    frames = new_frames_per_chunk(model)
    clips, _ = load_clips(find_episodes([sim_dataset]), model.config.view_height,
                          model.config.view_width, frames)
    predicted = imagine(model, clips[:2], 1, HistoryConfig(indices=(0, -1)),
                        get_sampler_preset('fast'), progress=False)
    assert predicted.shape[2] == 1
    table = score({'single': predicted}, clips[:2])['methods']['single']
    assert table['wrist']['psnr'] is None and table['exterior_1']['psnr'] is not None
    assert table['mean']['psnr'] == pytest.approx(table['exterior_1']['psnr'])
