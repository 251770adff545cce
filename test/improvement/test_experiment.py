"""The closed-loop experiment: before, imagine, export, fine-tune, after; resume; report."""

import argparse
from dataclasses import replace
import json
import shlex
import shutil

import pytest
import torch

from ctrl_world_ros.bag.rewrite import set_episode_outcome
from ctrl_world_ros.cli.improve_experiment import add_command, config_from_args
from ctrl_world_ros.data.lerobot import read_lerobot
from ctrl_world_ros.evaluation.policy_eval import Judgement, read_results
from ctrl_world_ros.improvement.experiment import ExperimentConfig, NO_KEPT, run_experiment
from ctrl_world_ros.improvement.experiment_statistics import TEST_NAME
from ctrl_world_ros.improvement.finetune import finetuned_fingerprint
from ctrl_world_ros.improvement.results import read_rollouts
from ctrl_world_ros.policies.bc import BCConfig, BCNetwork, load_bc, save_bc, WEIGHTS_FILE
from ctrl_world_ros.training.bc import BCTrainConfig

TINY = BCConfig(image_height=24, image_width=32, chunk=8, execute=8, channels=(8, 16),
                view_features=8, hidden=32, word_dim=8,
                vocabulary=('block', 'bowl', 'in', 'put', 'red', 'the'))
FAST = BCTrainConfig(steps=3, batch_size=8, warmup_steps=1, log_every=1,
                     validation_fraction=0.0, validate_every=0)
STAGES = ('before', 'imagine', 'dataset_kept', 'dataset_unfiltered', 'policy_after',
          'policy_unfiltered', 'after', 'after_unfiltered')


class CountingJudge:
    """Judges every episode a success (or a failure); counts its calls."""

    def __init__(self, success=True):
        self.success = success
        self.calls = 0

    def __call__(self, first, final, calibration, instruction):
        self.calls += 1
        return Judgement(success=self.success, instruction_followed=self.success,
                         reason='judged by the test')


@pytest.fixture(autouse=True, scope='module')
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope='module')
def base(tmp_path_factory):
    """Return the folder of an (untrained) tiny base policy."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        network = BCNetwork(TINY)
    return save_bc(network, tmp_path_factory.mktemp('base') / 'policy')


def _config(base, **changes):
    settings = {'base_policy': str(base), 'tasks': ('pick_place',), 'base_tasks': ('stack',),
                'eval_seeds': 1, 'before_first_seed': 10, 'imagine_first_seed': 20,
                'after_first_seed': 30, 'imagine_seeds': 1, 'rollouts': 2, 'max_steps': 15,
                'prelude_steps': 8, 'image_height': 48, 'image_width': 80,
                'model': 'random:tiny', 'finetune': FAST}
    return ExperimentConfig(**{**settings, **changes})


@pytest.fixture(scope='module')
def experiment(base, tmp_path_factory):
    """Run the experiment once with a judge that keeps every imagined rollout."""
    out = tmp_path_factory.mktemp('experiment')
    judge = CountingJudge(success=True)
    report = run_experiment(_config(base), out, judge, progress=False, log=lambda text: None)
    return out, report, judge


def test_config_refuses_bad_settings(base, tmp_path):
    with pytest.raises(ValueError, match='overlap'):
        _config(base, after_first_seed=10)
    with pytest.raises(ValueError, match='overlap'):
        _config(base, eval_seeds=15)  # before 10..24 reaches the imagined scenes at 20
    with pytest.raises(ValueError, match='both downstream and base'):
        _config(base, base_tasks=('pick_place',))
    with pytest.raises(ValueError, match='bc policy folder'):
        _config(tmp_path / 'missing')
    with pytest.raises(ValueError, match='unknown task'):
        _config(base, tasks=('juggle',))
    with pytest.raises(ValueError, match='eval_seeds'):
        _config(base, eval_seeds=0)
    assert _config(base).seed_ranges() == {'before': (10, 10), 'imagine': (20, 20),
                                           'after': (30, 30)}


def test_every_stage_runs_and_the_report_compares_before_and_after(experiment, base):
    out, report, judge = experiment
    for stage in STAGES:
        assert (out / stage).is_dir(), stage
    rollouts = read_rollouts(out / 'imagine')
    assert [r['seed'] for r in rollouts] == [20, 20] and all(r['success'] for r in rollouts)
    assert len(read_lerobot(out / 'dataset_kept')) == 2
    assert len(read_lerobot(out / 'dataset_unfiltered')) == 2
    seeds = {}
    for arm in ('before', 'after', 'after_unfiltered'):
        records = read_results(out / arm)
        assert sorted(r['task'] for r in records) == ['pick_place', 'stack']
        assert all('imagined' not in r for r in records)  # simulator only
        seeds[arm] = {r['seed'] for r in records}
    assert seeds == {'before': {10}, 'after': {30}, 'after_unfiltered': {30}}
    policies = {r['policy'] for r in read_results(out / 'after')}
    assert policies == {f'bc:{(out / "policy_after").resolve()}'}
    tuned = load_bc(out / 'policy_after')
    assert tuned.metadata['finetune']['dataset_episodes'] == 2
    assert tuned.metadata['finetune']['base'] == str(base.resolve())

    saved = json.loads((out / 'report.json').read_text())
    assert saved == report
    assert set(report['tasks']) == {'pick_place', 'stack'}
    for task, entry in report['tasks'].items():
        assert entry['n'] == 1
        for arm in ('before', 'after', 'after_unfiltered'):
            detail = entry[f'{arm}_detail']
            assert entry[arm] == detail['rate'] == 0.0  # an untrained policy picks nothing
            assert detail['n'] == 1 and 0.0 == detail['ci95'][0] < detail['ci95'][1] < 1.0
        test = entry['tests']['after_vs_before']
        assert test['test'] == TEST_NAME and test['p_value'] == pytest.approx(1.0)
    assert report['tasks']['pick_place']['role'] == 'downstream'
    assert report['tasks']['stack']['role'] == 'base'
    assert report['kept'] == {'pick_place': 2}
    assert report['tasks']['pick_place']['imagined'] == 2
    assert report['loop']['tried'] == 2 and report['loop']['kept'] == 2
    assert report['after_reason'] is None
    assert report['policies']['after'] == str(out / 'policy_after')
    markdown = (out / 'report.md').read_text()
    assert '| pick_place | downstream |' in markdown and report['command'] in markdown
    assert (out / 'improvement.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    # before-eval (2 tasks) + 2 imagined rollouts + 2 after-evals (2 tasks each): the real
    # episodes are judged too (judge agreement)
    assert judge.calls == 2 + 2 + 2 * 2


def test_the_reproduce_command_parses_back_to_the_same_config(experiment, base):
    out, report, _ = experiment
    parser = argparse.ArgumentParser()
    add_command(parser.add_subparsers(dest='command'))
    argv = shlex.split(report['command'])
    assert argv[:3] == ['ctrl-world', 'improve', 'experiment']
    args = parser.parse_args(argv[2:])
    assert args.out == str(out.resolve())
    config = config_from_args(args)
    # the test's fine-tuning warm-up and log interval have no option: said in the report
    assert report['command_omits'] == ['finetune.log_every', 'finetune.warmup_steps']
    assert '`finetune.warmup_steps`' in (out / 'report.md').read_text()
    tuned = replace(_config(base).finetune, log_every=config.finetune.log_every,
                    warmup_steps=config.finetune.warmup_steps)
    assert config == _config(base, finetune=tuned)
    assert config.command_omits() == []


def test_a_rerun_skips_the_finished_stages(experiment, base):
    out, report, _ = experiment
    judge = CountingJudge(success=False)
    stamp = (out / 'policy_after' / WEIGHTS_FILE).stat().st_mtime_ns
    logs = []
    again = run_experiment(_config(base), out, judge, progress=False, log=logs.append)
    assert judge.calls == 0
    assert again == report
    assert (out / 'policy_after' / WEIGHTS_FILE).stat().st_mtime_ns == stamp
    skipped = [line.split(':')[0] for line in logs if 'skipped' in line]
    assert skipped == ['before', 'imagine', 'dataset_kept', 'dataset_unfiltered', 'after',
                       'after_unfiltered']
    with pytest.raises(ValueError, match='other settings'):
        run_experiment(_config(base, max_steps=16), out, judge, progress=False)


def test_nothing_kept_means_no_after_but_the_unfiltered_control_runs(experiment, base,
                                                                     tmp_path):
    source, _, _ = experiment
    out = tmp_path / 'relabelled'
    shutil.copytree(source, out)
    for record in read_rollouts(out / 'imagine'):  # a person rejects every rollout
        set_episode_outcome(out / 'imagine' / record['file'], 'failure', labeller='human:test')
    judge = CountingJudge(success=True)
    report = run_experiment(_config(base), out, judge, progress=False, log=lambda text: None)
    assert report['kept'] == {'pick_place': 0} and report['loop']['human_labels'] == 2
    assert report['after_reason'] == NO_KEPT
    for entry in report['tasks'].values():
        assert entry['after'] is None and entry['after_detail'] is None
        assert entry['after_reason'] == NO_KEPT
        assert entry['tests']['after_vs_before'] is None
        assert entry['after_unfiltered'] == 0.0
    assert report['policies']['after'] is None
    assert not (out / 'policy_after').exists() and not (out / 'after').exists()
    assert not (out / 'dataset_kept').exists()
    assert len(read_lerobot(out / 'dataset_unfiltered')) == 2
    assert finetuned_fingerprint(out / 'policy_unfiltered') is not None
    assert NO_KEPT in (out / 'report.md').read_text()


def test_the_simulator_control_is_marked_as_such(base, tmp_path):
    config = _config(base, imagination='simulator', base_tasks=(), rollouts=1)
    report = run_experiment(config, tmp_path, CountingJudge(success=True), progress=False,
                            log=lambda text: None)
    rollouts = read_rollouts(tmp_path / 'imagine')
    assert [r['imagination'] for r in rollouts] == ['simulator']
    assert report['config']['imagination'] == 'simulator'
    assert 'Control run: the rollouts ran in the simulator' in (tmp_path / 'report.md').read_text()
    assert '--imagine-in simulator' in shlex.join(config.command(tmp_path))
