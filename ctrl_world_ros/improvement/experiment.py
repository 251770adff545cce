"""The closed-loop improvement experiment: before, imagine, fine-tune, after (and a control).

:func:`run_experiment` runs the paper's Algorithm 1 end to end for a BC policy, each stage
into a subfolder of the experiment's folder, resumable (a finished stage is skipped):

1. ``before/``: the base policy in the simulator only (ground-truth success) on the base
   and the downstream tasks, seeds ``before_first_seed`` + i;
2. ``imagine/``: the improvement loop (``improvement/loop.py``) of the base policy on the
   downstream tasks in the world model, scenes ``imagine_first_seed`` + i; its summary
   (tried, kept, why the rest were rejected);
3. ``dataset_kept/`` (the kept rollouts) and ``dataset_unfiltered/`` (every judged
   rollout: the control), LeRobot v2.1 datasets;
4. ``policy_after/`` and ``policy_unfiltered/``: the base policy fine-tuned on each
   (``improvement/finetune.py``);
5. ``after/`` and ``after_unfiltered/``: the fine-tuned policies in the simulator on the
   same tasks with fresh seeds ``after_first_seed`` + i (disjoint from the before and the
   imagined scenes).

When nothing was kept there is no fine-tuned policy and no "after": the report says so
(``after`` null with its reason); the unfiltered control still runs if any rollout was
judged. ``stages.json`` records what each derived stage was built from (the judged
records, the policy fingerprint), so a human relabelling of rollouts followed by a rerun
rebuilds exactly the stages it affects. The result: ``report.json``, ``report.md`` and
``improvement.png`` (success rates with 95 % Wilson intervals; Fisher's exact test of
after vs before per task). No rclpy.
"""

from contextlib import closing
from dataclasses import asdict, dataclass, replace
import hashlib
import json
from pathlib import Path
import shlex
import shutil
import sys
from typing import Callable, Dict, List, Mapping, Optional, Tuple, Union

from ctrl_world_ros.data.lerobot import is_lerobot_root
from ctrl_world_ros.evaluation.policy_eval import (
    ERRORS_FILE, Judge, plan_trials, PolicyEvalConfig, PolicyEvaluation, read_results)
from ctrl_world_ros.evaluation.policy_report import json_safe
from ctrl_world_ros.evaluation.records import read_records, write_json, write_settings
from ctrl_world_ros.improvement.experiment_report import (
    ARMS, improvement_plot, markdown_experiment)
from ctrl_world_ros.improvement.experiment_statistics import (
    fisher_test, success_rate, TEST_NAME)
from ctrl_world_ros.improvement.finetune import finetune_policy, finetuned_fingerprint
from ctrl_world_ros.improvement.loop import (
    ImproveConfig, ImprovementLoop, plan_rollouts, ROLLOUTS_FILE, RolloutSettings)
from ctrl_world_ros.improvement.perturbations import ParaphraseConfig
from ctrl_world_ros.improvement.results import export_rollouts, read_rollouts, write_summary
from ctrl_world_ros.policies.bc import load_bc
from ctrl_world_ros.robot.validation import check_int
from ctrl_world_ros.training.bc import BCTrainConfig

PathLike = Union[str, Path]
CONFIG_FILE = 'experiment.json'
STAGES_FILE = 'stages.json'
NO_KEPT = 'no kept imagined rollout to fine-tune on'
NO_JUDGED = 'no judged imagined rollout to fine-tune on'

DEFAULT_FINETUNE = BCTrainConfig(steps=500, learning_rate=3e-4, warmup_steps=25,
                                 validation_fraction=0.0, validate_every=0)
"""Fine-tuning settings of an experiment unless given."""


def policy_spec(folder: PathLike) -> str:
    """Return the policy spec of a BC policy folder (its resolved path)."""
    return f'bc:{Path(folder).resolve()}'


@dataclass(frozen=True)
class ExperimentConfig(RolloutSettings):
    """What the experiment runs.

    Attributes:
        base_policy: folder of the BC policy to improve (``save_bc``); stored resolved.
        tasks: downstream tasks: imagined, fine-tuned on and evaluated.
        base_tasks: tasks evaluated before and after only (does the fine-tune forget?).
        eval_seeds: simulator episodes per task of each evaluation.
        before_first_seed: simulator seed of the first before-evaluation episode.
        imagine_first_seed: simulator seed of the first imagined scene.
        after_first_seed: simulator seed of the first after-evaluation episode (fresh:
            the three seed ranges must not overlap).
        imagine_seeds: imagined scenes per downstream task.
        finetune: the fine-tuning settings (both fine-tunes).
        replay: MCAP demonstrations (files or folders) mixed into both fine-tunes, e.g.
            the base policy's training data; stored resolved.
        record_evaluations: write the simulator episodes of the evaluations to MCAP.

    The imagined rollouts run as its :class:`RolloutSettings` fields say; ``max_steps``
    is also the step budget of the simulator evaluations, ``image_height`` and
    ``image_width`` their image size.
    """

    base_policy: str
    tasks: Tuple[str, ...]
    base_tasks: Tuple[str, ...] = ()
    eval_seeds: int = 20
    before_first_seed: int = 1_000_000
    imagine_first_seed: int = 2_000_000
    after_first_seed: int = 3_000_000
    imagine_seeds: int = 10
    finetune: BCTrainConfig = DEFAULT_FINETUNE
    replay: Tuple[str, ...] = ()
    record_evaluations: bool = False

    def __post_init__(self) -> None:
        """Validate the fields (the base policy is loaded once; paths are resolved)."""
        if not isinstance(self.base_policy, (str, Path)) or not str(self.base_policy):
            raise ValueError(f'base_policy must be a folder, got {self.base_policy!r}')
        try:
            load_bc(self.base_policy)
        except (FileNotFoundError, ValueError) as error:
            raise ValueError(f'base_policy must be a bc policy folder: {error}') from error
        object.__setattr__(self, 'base_policy', str(Path(self.base_policy).resolve()))
        for name in ('tasks', 'base_tasks', 'replay'):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f'{name} must be a sequence, got {value!r}')
            object.__setattr__(self, name, tuple(str(item) for item in value))
        object.__setattr__(self, 'replay',
                           tuple(str(Path(path).resolve()) for path in self.replay))
        overlap = sorted(set(self.tasks) & set(self.base_tasks))
        if overlap:
            raise ValueError(f'tasks {overlap} are both downstream and base tasks')
        check_int('eval_seeds', self.eval_seeds, 1, 'an integer')
        for name in ('before_first_seed', 'imagine_first_seed', 'after_first_seed'):
            check_int(name, getattr(self, name), 0, 'an integer')
        ranges = self.seed_ranges()
        names = list(ranges)
        for number, one in enumerate(names):
            for other in names[number + 1:]:
                (a, b), (c, d) = ranges[one], ranges[other]
                if a <= d and c <= b:
                    raise ValueError(f'the {one} seeds {a}..{b} overlap the {other} seeds '
                                     f'{c}..{d}; the after-evaluation needs fresh scenes')
        if not isinstance(self.finetune, BCTrainConfig):
            raise ValueError(f'finetune must be a BCTrainConfig, got {self.finetune!r}')
        if not isinstance(self.record_evaluations, bool):
            raise ValueError(f'record_evaluations must be a bool, got '
                             f'{self.record_evaluations!r}')
        for path in self.replay:
            if not Path(path).exists():
                raise ValueError(f'replay demonstrations {path} do not exist')
        self.improve_config()
        self.evaluation_config(self.base_policy, self.before_first_seed)

    @property
    def evaluation_tasks(self) -> Tuple[str, ...]:
        """Return the tasks of every evaluation: the base tasks, then the downstream ones."""
        return self.base_tasks + self.tasks

    def seed_ranges(self) -> Dict[str, Tuple[int, int]]:
        """Return the first and last simulator seed of each stage: before, imagine, after."""
        return {'before': (self.before_first_seed, self.before_first_seed + self.eval_seeds - 1),
                'imagine': (self.imagine_first_seed,
                            self.imagine_first_seed + self.imagine_seeds - 1),
                'after': (self.after_first_seed, self.after_first_seed + self.eval_seeds - 1)}

    def improve_config(self) -> ImproveConfig:
        """Return the improvement loop's settings (the base policy on the downstream tasks)."""
        return ImproveConfig(
            policy=policy_spec(self.base_policy), tasks=self.tasks, seeds=self.imagine_seeds,
            first_seed=self.imagine_first_seed, **self.rollout_settings())

    def evaluation_config(self, policy_folder: PathLike, first_seed: int) -> PolicyEvalConfig:
        """Return a simulator-only evaluation of a BC policy folder (it must exist)."""
        return PolicyEvalConfig(
            policies=(policy_spec(policy_folder),), tasks=self.evaluation_tasks,
            seeds=self.eval_seeds, first_seed=first_seed, max_steps=self.max_steps,
            imagine=False, record=self.record_evaluations, **self.scene_settings())

    def to_dict(self) -> dict:
        """Return a JSON-ready dict of the fields."""
        data = {key: list(value) if isinstance(value, tuple) else value
                for key, value in asdict(self).items()}
        data['paraphrases'] = asdict(self.paraphrases)
        data['finetune'] = self.finetune.to_dict()
        return data

    def command(self, out: PathLike) -> List[str]:
        """Return the ``ctrl-world improve experiment`` argv that runs this experiment.

        Settings without a command-line option (paraphrase command count and timeout,
        fine-tuning settings other than steps, learning rate, batch size and seed) are
        left out; ``experiment.json`` holds them all.
        """
        argv = ['ctrl-world', 'improve', 'experiment', '--base-policy', self.base_policy,
                '--tasks', *self.tasks]
        if self.base_tasks:
            argv += ['--base-tasks', *self.base_tasks]
        options = (('--eval-seeds', self.eval_seeds), ('--before-seed', self.before_first_seed),
                   ('--imagine-seed', self.imagine_first_seed),
                   ('--after-seed', self.after_first_seed),
                   ('--imagine-seeds', self.imagine_seeds), ('--rollouts', self.rollouts),
                   ('--max-steps', self.max_steps),
                   ('--paraphrase-fraction', self.paraphrase_fraction),
                   ('--arm-fraction', self.arm_fraction), ('--arm-offset', self.arm_offset_rad),
                   ('--prelude-steps', self.prelude_steps), ('--height', self.image_height),
                   ('--width', self.image_width), ('--model', self.model),
                   ('--sampler', self.sampler_preset), ('--device', self.device),
                   ('--adapter', self.adapter), ('--imagine-in', self.imagination),
                   ('--finetune-steps', self.finetune.steps),
                   ('--finetune-lr', self.finetune.learning_rate),
                   ('--finetune-batch-size', self.finetune.batch_size),
                   ('--finetune-seed', self.finetune.seed))
        for name, value in options:
            argv += [name, str(value)]
        if self.paraphrases.file:
            argv += ['--paraphrases', self.paraphrases.file]
        if self.paraphrases.command:
            argv += ['--paraphrase-command', self.paraphrases.command]
        if not self.paraphrases.templates:
            argv.append('--no-template-paraphrases')
        for path in self.replay:
            argv += ['--replay', path]
        if self.record_evaluations:
            argv.append('--record-evaluations')
        return argv + ['--out', str(Path(out).resolve())]

    def command_omits(self) -> List[str]:
        """Return the settings :meth:`command` cannot carry that differ from its defaults."""
        finetune = replace(DEFAULT_FINETUNE, steps=self.finetune.steps,
                           learning_rate=self.finetune.learning_rate,
                           batch_size=self.finetune.batch_size, seed=self.finetune.seed)
        paraphrases = replace(self.paraphrases, command_count=ParaphraseConfig.command_count,
                              command_timeout_s=ParaphraseConfig.command_timeout_s)
        omitted = [f'finetune.{key}' for key, value in finetune.to_dict().items()
                   if self.finetune.to_dict()[key] != value]
        omitted += [f'paraphrases.{key}' for key, value in asdict(paraphrases).items()
                    if asdict(self.paraphrases)[key] != value]
        return sorted(omitted)


def _check_config_file(out: Path, config: ExperimentConfig) -> None:
    """Write the experiment's settings, or check a resumed one was started with the same."""
    write_settings(out / CONFIG_FILE, config.to_dict(), 'an experiment', ignore=('device',))


class _Stages:
    """``stages.json``: what each derived stage was last built from."""

    def __init__(self, out: Path) -> None:
        self._path = out / STAGES_FILE
        self._data: Dict[str, dict] = (json.loads(self._path.read_text(encoding='utf-8'))
                                       if self._path.is_file() else {})

    def get(self, name: str) -> dict:
        return dict(self._data.get(name, {}))

    def put(self, name: str, value: Mapping) -> None:
        self._data[name] = dict(value)
        write_json(self._path, self._data)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def _run(runner: Union[PolicyEvaluation, ImprovementLoop], folder: Path, what: str,
         progress: bool, log: Callable[[str], None]) -> None:
    """Run a batch's pending items, closing it whatever happens; log how many ran."""
    with closing(runner):
        ran, failed = runner.run(progress=progress)
    log(f'{folder.name}: {ran} {what} run' + (f', {failed} failed' if failed else ''))


def _evaluate(config: PolicyEvalConfig, folder: Path, judge: Judge, progress: bool,
              log: Callable[[str], None]) -> None:
    """Run an evaluation's pending trials (nothing to start when none is pending)."""
    done = {record['key'] for record in read_results(folder)}
    if all(trial.key in done for trial in plan_trials(config)):
        log(f'{folder.name}: done, skipped')
        return
    _run(PolicyEvaluation(config, folder, judge, log=log), folder, 'trials', progress, log)


def _imagine(config: ImproveConfig, folder: Path, judge: Judge, progress: bool,
             log: Callable[[str], None]) -> dict:
    """Run the improvement loop's pending rollouts; return its summary."""
    done = {record['key'] for record in read_records(folder / ROLLOUTS_FILE)}
    if all(rollout.key in done for rollout in plan_rollouts(config)):
        log(f'{folder.name}: done, skipped')
    else:
        _run(ImprovementLoop(config, folder, judge, log=log), folder, 'rollouts', progress, log)
    return write_summary(folder)


def _export(imagine: Path, dataset: Path, kept_only: bool, stages: _Stages, progress: bool,
            log: Callable[[str], None]) -> int:
    """Export the kept (or all judged) rollouts unless the dataset already holds them."""
    records = [record for record in read_rollouts(imagine)
               if record['success'] or not kept_only]
    selection = sorted((r['key'], bool(r['success']), r['labeller']) for r in records)
    fingerprint = hashlib.sha256(json.dumps(selection).encode('utf-8')).hexdigest()
    state = stages.get(dataset.name)
    if state.get('records') == fingerprint and (not records or is_lerobot_root(dataset)):
        log(f'{dataset.name}: done, skipped')
        return len(records)
    if records:
        count = export_rollouts(imagine, dataset, kept_only=kept_only, progress=progress)
        log(f'{dataset.name}: {count} rollouts exported')
    else:
        _remove(dataset)
        count = 0
        log(f'{dataset.name}: nothing to export')
    stages.put(dataset.name, {'records': fingerprint, 'episodes': count})
    return count


def _finetuned(config: ExperimentConfig, out: Path, dataset: str, policy: str, episodes: int,
               progress: bool, log: Callable[[str], None]) -> Optional[str]:
    """Fine-tune on a dataset (skipped when done); return the policy's fingerprint or None."""
    folder = out / policy
    if not episodes:
        _remove(folder)
        return None
    finetune_policy(config.base_policy, out / dataset, folder, config.finetune,
                    replay=config.replay, progress=progress, log=log)
    return finetuned_fingerprint(folder)


def _evaluate_finetuned(config: ExperimentConfig, out: Path, name: str, policy: str,
                        fingerprint: Optional[str], stages: _Stages, judge: Judge,
                        progress: bool, log: Callable[[str], None]) -> None:
    """Evaluate a fine-tuned policy; results of an earlier policy are dropped first."""
    folder = out / name
    if stages.get(name).get('policy') != fingerprint:
        _remove(folder)
        stages.put(name, {'policy': fingerprint})
    if fingerprint is None:
        log(f'{name}: no fine-tuned policy, not evaluated')
        return
    _evaluate(config.evaluation_config(out / policy, config.after_first_seed), folder, judge,
              progress, log)


def _arm_counts(folder: Path, config: Optional[PolicyEvalConfig]) -> Dict[str, Tuple[int, int]]:
    """Return task -> (successes, trials) of an evaluation's planned trials (ground truth)."""
    if config is None:
        return {}
    planned = {trial.key for trial in plan_trials(config)}
    counts: Dict[str, Tuple[int, int]] = {}
    for record in read_results(folder):
        if record['key'] not in planned:
            continue
        hits, total = counts.get(record['task'], (0, 0))
        counts[record['task']] = (hits + bool(record['real']['success']), total + 1)
    return counts


def summarize_experiment(config: ExperimentConfig, out: PathLike) -> dict:
    """Return the report of an experiment folder (what its stages have produced so far)."""
    out = Path(out)
    stages = _Stages(out)
    fingerprints = {'after': stages.get('after').get('policy'),
                    'after_unfiltered': stages.get('after_unfiltered').get('policy')}
    folders = {'before': out / 'before', 'after': out / 'after',
               'after_unfiltered': out / 'after_unfiltered'}
    policies = {'before': config.base_policy, 'after': out / 'policy_after',
                'after_unfiltered': out / 'policy_unfiltered'}
    evaluations = {'before': config.evaluation_config(config.base_policy,
                                                      config.before_first_seed)}
    for arm in ('after', 'after_unfiltered'):
        present = fingerprints[arm] is not None and finetuned_fingerprint(
            policies[arm]) == fingerprints[arm]
        evaluations[arm] = config.evaluation_config(
            policies[arm], config.after_first_seed) if present else None
    counts = {arm: _arm_counts(folders[arm], evaluations[arm]) for arm in ARMS}
    datasets = {'kept': stages.get('dataset_kept').get('episodes', 0),
                'unfiltered': stages.get('dataset_unfiltered').get('episodes', 0)}
    reasons = {'after': None if evaluations['after'] else NO_KEPT,
               'after_unfiltered': None if evaluations['after_unfiltered'] else NO_JUDGED}
    loop = (json.loads((out / 'imagine' / 'report.json').read_text(encoding='utf-8'))
            if (out / 'imagine' / 'report.json').is_file() else None)
    tasks = {}
    for task in config.evaluation_tasks:
        entry: Dict[str, object] = {
            'role': 'downstream' if task in config.tasks else 'base', 'n': config.eval_seeds}
        for arm in ARMS:
            if evaluations[arm] is None:
                entry[arm], entry[f'{arm}_detail'] = None, None
                entry[f'{arm}_reason'] = reasons[arm]
                continue
            detail = success_rate(*counts[arm].get(task, (0, 0)))
            entry[arm], entry[f'{arm}_detail'] = detail['rate'], detail
        before = counts['before'].get(task, (0, 0))
        entry['tests'] = {f'{arm}_vs_before': fisher_test(counts[arm].get(task, (0, 0)), before)
                          if evaluations[arm] is not None else None
                          for arm in ('after', 'after_unfiltered')}
        if task in config.tasks and loop is not None:
            row = loop['by_task'].get(task, {'tried': 0, 'kept': 0})
            entry['imagined'], entry['kept'] = row['tried'], row['kept']
        tasks[task] = entry
    errors = {arm: len(read_records(folders[arm] / ERRORS_FILE)) for arm in ARMS}
    return {
        'tasks': tasks, 'downstream_tasks': list(config.tasks),
        'base_tasks': list(config.base_tasks), 'significance_test': TEST_NAME,
        'interval': 'Wilson score, 95 %',
        'loop': None if loop is None else {key: loop[key] for key in (
            'tried', 'judged', 'errors', 'kept', 'human_labels', 'rejected', 'by_task',
            'by_perturbation')},
        'kept': {task: entry.get('kept', 0) for task, entry in tasks.items()
                 if entry['role'] == 'downstream'},
        'datasets': datasets, 'after_reason': reasons['after'],
        'after_unfiltered_reason': reasons['after_unfiltered'],
        'policies': {arm: str(policies[arm]) if evaluations[arm] is not None else None
                     for arm in ARMS},
        'seeds': {name: list(span) for name, span in config.seed_ranges().items()},
        'evaluation_errors': errors, 'config': config.to_dict(),
        'command': shlex.join(config.command(out)), 'command_omits': config.command_omits()}


def write_experiment_report(config: ExperimentConfig, out: PathLike) -> dict:
    """Write ``report.json``, ``report.md`` and ``improvement.png``; return the report."""
    out = Path(out)
    report = json_safe(summarize_experiment(config, out))
    write_json(out / 'report.json', report)
    (out / 'report.md').write_text(markdown_experiment(report), encoding='utf-8')
    improvement_plot(report, out / 'improvement.png')
    return report


def run_experiment(config: ExperimentConfig, out: PathLike, judge: Judge,
                   progress: bool = True,
                   log: Callable[[str], None] = lambda text: print(text, file=sys.stderr)
                   ) -> dict:
    """Run (or resume) every stage of the experiment in ``out``; return its report.

    Args:
        config: what to run.
        out: the experiment's folder (created); a rerun skips the finished stages.
        judge: the image judge of the imagined rollouts.
        progress: show progress bars.
        log: where stage messages and per-episode failures go.

    Raises:
        ValueError: ``out`` holds an experiment with other settings.

    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_config_file(out, config)
    stages = _Stages(out)
    _evaluate(config.evaluation_config(config.base_policy, config.before_first_seed),
              out / 'before', judge, progress, log)
    _imagine(config.improve_config(), out / 'imagine', judge, progress, log)
    episodes = {name: _export(out / 'imagine', out / name, kept_only, stages, progress, log)
                for name, kept_only in (('dataset_kept', True), ('dataset_unfiltered', False))}
    for dataset, policy, evaluation in (('dataset_kept', 'policy_after', 'after'),
                                        ('dataset_unfiltered', 'policy_unfiltered',
                                         'after_unfiltered')):
        fingerprint = _finetuned(config, out, dataset, policy, episodes[dataset], progress, log)
        _evaluate_finetuned(config, out, evaluation, policy, fingerprint, stages, judge,
                            progress, log)
    report = write_experiment_report(config, out)
    log(f'report: {out / "report.md"}')
    return report
