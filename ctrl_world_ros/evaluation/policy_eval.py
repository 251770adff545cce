"""Policy-in-the-loop evaluation: each policy on the simulator and in the world model.

For every (policy, task, seed) trial the simulator is reset to the seed's scene; its first
observation starts two episodes of the same policy (built afresh with the same seed):

- the **real** one in the simulator, judged by the simulator's ground truth
  (``DroidSimEnv.evaluate``) and, to measure the image judge, by the image judge on its
  final frames (at the simulator's and at the world model's resolution);
- the **imagined** one in the world model (an ``ImaginationEngine`` started from the same
  first images and joints), judged by the image judge (or later by a human label).

Both run through the episode runner (``policies/runtime.py``; the simulator and the world
model as its environments: ``evaluation/environments.py``) until the step budget or until
the policy says it is done (``policy.done``, for policies that have it), both are recorded
to MCAP in the node's episode format, and one JSON line per trial is appended to
``results.jsonl`` (flushed and fsynced, so an interrupted run resumes after its last whole
trial). A trial that raises is logged to ``errors.jsonl`` and skipped. No rclpy: the ROS
path is ``policy_client_node`` (the same runner).
"""

from dataclasses import asdict, dataclass, field
from pathlib import Path
import sys
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple, TYPE_CHECKING, Union

import cv2
import numpy as np

from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.bag.episode_writer import EpisodeWriter
from ctrl_world_ros.evaluation.environments import (  # noqa: F401 (scene_start re-exported)
    copy_views, ImaginedEnvironment, OpenWriter, scene_start, SimEnvironment)
from ctrl_world_ros.evaluation.records import read_records, run_batch, write_settings
from ctrl_world_ros.evaluation.scene_settings import ImaginedSceneSettings, own_fields_first
from ctrl_world_ros.model.loading import LoadedModel
from ctrl_world_ros.policies.base import CameraCalibration, Policy
from ctrl_world_ros.policies.registry import make_policy
from ctrl_world_ros.policies.runtime import PolicyAgent, run_episode, Stage
from ctrl_world_ros.robot.validation import check_int
from ctrl_world_ros.rollout.engine import ImaginationEngine
from ctrl_world_ros.rollout.initial_observation import InitialObservation
from ctrl_world_ros.rollout.session import build_engine, load_world_model
from ctrl_world_ros.rollout.settings import ImaginationSettings
from ctrl_world_ros.sim.tasks import TASKS

if TYPE_CHECKING:
    from ctrl_world_ros.sim.env import DroidSimEnv

PathLike = Union[str, Path]
RESULTS_FILE = 'results.jsonl'
ERRORS_FILE = 'errors.jsonl'
CONFIG_FILE = 'evaluation.json'
DEFAULT_TASKS = ('pick_place', 'stack', 'place_on_towel')


@dataclass(frozen=True)
class PolicyEvalConfig(ImaginedSceneSettings):
    """What to evaluate and how.

    Attributes:
        policies: policy specs (``policies/registry.py``), e.g. 'scripted:picker_expert'.
        tasks: simulator task names.
        seeds: trials per (policy, task).
        first_seed: simulator seed of the first trial (trial i uses first_seed + i; the
            training datasets draw their scene seeds at random from [0, 2**31)).
        max_steps: step budget of each episode (15 steps = 1 s).
        imagine: also run each trial in the world model (False: simulator only).
        record: write both episodes to MCAP.

    The image size and the world model are its :class:`ImaginedSceneSettings` fields.
    """

    policies: Tuple[str, ...]
    tasks: Tuple[str, ...] = DEFAULT_TASKS
    seeds: int = 20
    first_seed: int = 0
    max_steps: int = 225
    imagine: bool = True
    record: bool = True

    def __post_init__(self) -> None:
        """Validate policies, tasks, counts and sizes (policy specs are parsed here)."""
        object.__setattr__(self, 'policies', tuple(self.policies))
        object.__setattr__(self, 'tasks', tuple(self.tasks))
        if not self.policies:
            raise ValueError('give at least one policy')
        if len(set(self.policies)) != len(self.policies):
            raise ValueError(f'policies repeat: {list(self.policies)}')
        for spec in self.policies:
            make_policy(spec, 0).close()
        unknown = [task for task in self.tasks if task not in TASKS]
        if not self.tasks or unknown:
            raise ValueError(f'unknown task(s) {unknown} (known: {sorted(TASKS)})')
        for name in ('seeds', 'max_steps', 'image_height', 'image_width'):
            check_int(name, getattr(self, name), 1, 'an integer')
        check_int('first_seed', self.first_seed, 0, 'an integer')

    def imagination(self) -> ImaginationSettings:
        """Return the world-model settings of the imagined episodes (the node's defaults else)."""
        return ImaginationSettings(model=self.model, device=self.device,
                                   sampler_preset=self.sampler_preset, adapter=self.adapter)

    def to_dict(self) -> dict:
        """Return a JSON-ready dict of the fields (its own first, then the scene's)."""
        return own_fields_first({key: list(value) if isinstance(value, tuple) else value
                                 for key, value in asdict(self).items()}, ImaginedSceneSettings)


@dataclass(frozen=True)
class Trial:
    """One (policy, task, seed) combination."""

    policy: str
    task: str
    seed: int

    @property
    def key(self) -> str:
        """Return the trial's identity in ``results.jsonl``."""
        return f'{self.policy}|{self.task}|{self.seed}'

    def episode_stem(self) -> str:
        """Return the file stem of the trial's episodes (policy spec made file-safe)."""
        safe = ''.join(c if c.isalnum() or c in '-_' else '_' for c in self.policy)
        return f'{safe}/{self.task}/seed_{self.seed:06d}'


def plan_trials(config: PolicyEvalConfig) -> List[Trial]:
    """Return every trial of ``config``, policy-major, then task, then seed."""
    return [Trial(policy, task, config.first_seed + index) for policy in config.policies
            for task in config.tasks for index in range(config.seeds)]


@dataclass(frozen=True)
class Judgement:
    """A judge's verdict on one episode.

    Attributes:
        success: the task was done.
        instruction_followed: the instructed object moved and no other did.
        reason: a short human-readable why.

    """

    success: bool
    instruction_followed: bool
    reason: str = ''


Judge = Callable[[Mapping[str, np.ndarray], Mapping[str, np.ndarray],
                  Mapping[str, CameraCalibration], str], Judgement]
"""judge(first_images, final_images, calibration, instruction) -> Judgement (images by view)."""


@dataclass
class EpisodeResult:
    """What one episode did: its final and first images, steps and wall time."""

    first_images: Dict[str, np.ndarray]
    final_images: Dict[str, np.ndarray]
    steps: int
    wall_s: float
    path: Optional[Path] = None
    extra: Dict[str, object] = field(default_factory=dict)


def _episode_metadata(trial: Trial, kind: str, model_name: str, checkpoint_hash: str,
                      instruction: str, extra: Optional[Mapping[str, object]] = None
                      ) -> EpisodeMetadata:
    return EpisodeMetadata(
        model_name=model_name, checkpoint_hash=checkpoint_hash, seed=trial.seed,
        instruction=instruction, initial_observation=f'sim:{trial.task}:{trial.seed}',
        extra={'source': 'ctrl_world_ros.evaluation.policy_eval', 'episode_kind': kind,
               'policy': trial.policy, 'task': trial.task, **(extra or {})})


def _recording(path: Optional[Path], trial: Trial, kind: str, model_name: str,
               checkpoint_hash: str, extra: Optional[Mapping[str, object]]
               ) -> Optional[OpenWriter]:
    """Return how an environment opens the episode's file (None: not recorded)."""
    if path is None:
        return None

    def open_writer(instruction: str) -> EpisodeWriter:
        metadata = _episode_metadata(trial, kind, model_name, checkpoint_hash, instruction,
                                     extra)
        return EpisodeWriter(path.with_name(path.name + '.partial'), metadata, overwrite=True)

    return open_writer


def _finish_episode(writer: Optional[EpisodeWriter], path: Optional[Path], success: bool,
                    labeller: str) -> None:
    """Close a recorded episode with its outcome and move it to its final name."""
    if writer is not None:
        writer.close(outcome='success' if success else 'failure', labeller=labeller)
        writer.path.replace(path)


@dataclass(frozen=True)
class Prelude:
    """A motion the world model imagines before the trial's policy takes over.

    Attributes:
        policy: what moves the arm (e.g. a ``JointInterpolationPolicy`` to a random arm
            state); it sees the trial's instruction.
        steps: control steps it runs (15 = 1 s); the episode's step budget starts after
            it. The judge still compares with the scene's first frames (the prelude moves
            only the arm, and a world model may already blur the scene during it).

    """

    policy: Policy
    steps: int


def _stages(policy: Policy, prelude: Optional[Prelude], max_steps: int) -> List[Stage]:
    """Return the runner's stages of an episode: the prelude (if any), then the policy."""
    stages = [] if prelude is None else [Stage(PolicyAgent(prelude.policy), prelude.steps)]
    return stages + [Stage(PolicyAgent(policy), max_steps)]


def _close_episode(policy: Policy, prelude: Optional[Prelude],
                   writer: Optional[EpisodeWriter]) -> None:
    """Close an episode's policies and, unless it was finished, its recording."""
    policy.close()
    if prelude is not None:
        prelude.policy.close()
    if writer is not None and not writer.closed:
        writer.close()


def run_sim_episode(env: 'DroidSimEnv', trial: Trial, config: PolicyEvalConfig,
                    path: Optional[Path], instruction: Optional[str] = None,
                    prelude: Optional[Prelude] = None,
                    extra: Optional[Mapping[str, object]] = None) -> Tuple[EpisodeResult, dict]:
    """Run the trial's policy in the simulator; return the episode and the ground truth.

    ``instruction``, ``prelude`` and ``extra`` as in :func:`run_imagined_episode`; the
    result's ``first_images`` are the scene's first frames (before a prelude) and its
    ``extra`` holds 'instruction' (the task's), 'calibration', 'start' (the scene's first
    observation) and 'policy_start_step'.
    """
    started = time.perf_counter()
    environment = SimEnvironment(env, trial.task, trial.seed, instruction, _recording(
        path, trial, 'real', 'simulator', '', extra))
    policy = make_policy(trial.policy, trial.seed)
    try:
        policy_start = run_episode(environment, _stages(policy, prelude, config.max_steps))[-1]
        evaluation = env.evaluate()
        truth = {'success': bool(evaluation.success),
                 'instruction_followed': bool(evaluation.instruction_followed),
                 'moved_distractors': list(evaluation.moved_distractors)}
        _finish_episode(environment.writer, path, evaluation.success, 'simulator')
    finally:
        _close_episode(policy, prelude, environment.writer)
    final = copy_views(environment.observation.images)
    result = EpisodeResult(environment.first_images, final, environment.steps - policy_start,
                           time.perf_counter() - started, path,
                           {'instruction': environment.task_instruction,
                            'calibration': environment.calibration,
                            'start': environment.start, 'policy_start_step': policy_start})
    return result, truth


def run_imagined_episode(engine: ImaginationEngine, loaded: LoadedModel,
                         imagination: ImaginationSettings, trial: Trial,
                         config: PolicyEvalConfig, start: InitialObservation,
                         calibration: Mapping[str, CameraCalibration],
                         path: Optional[Path], judge: Judge,
                         instruction: Optional[str] = None,
                         prelude: Optional[Prelude] = None,
                         extra: Optional[Mapping[str, object]] = None
                         ) -> Tuple[EpisodeResult, Judgement]:
    """Run the trial's policy in the world model from ``start``; judge it by images.

    Args:
        instruction: what the policy is told (default: ``start.instruction``); the judge
            always reads ``start.instruction`` (the task's own wording).
        prelude: a motion imagined first (recorded; not judged, not in the budget).
        extra: more fields of the episode file's metadata ``extra``.

    The result's ``extra['policy_start_step']`` is the step the policy took over at.
    """
    started = time.perf_counter()
    environment = ImaginedEnvironment(
        engine, imagination, start, trial.seed, calibration, instruction, _recording(
            path, trial, 'imagined', loaded.name, loaded.checkpoint_hash, extra))
    policy = make_policy(trial.policy, trial.seed)
    try:
        policy_start = run_episode(environment, _stages(policy, prelude, config.max_steps))[-1]
        verdict = judge(environment.first_images, environment.images, calibration,
                        start.instruction)
        _finish_episode(environment.writer, path, verdict.success, 'image_judge')
    finally:
        _close_episode(policy, prelude, environment.writer)
    final = copy_views(environment.images)
    return EpisodeResult(environment.first_images, final, environment.steps - policy_start,
                         time.perf_counter() - started, path,
                         {'policy_start_step': policy_start}), verdict


def open_world_model(imagination: ImaginationSettings, log: Callable[[str], None]
                     ) -> Tuple[ImaginationEngine, LoadedModel]:
    """Load the settings' world model and its imagination engine; warn of random weights."""
    loaded = load_world_model(imagination.model, imagination.device)
    if loaded.random_weights:
        log(f'WARNING: model {loaded.source!r} has RANDOM weights: the imagined episodes are '
            'noise')
    return build_engine(imagination, loaded.model), loaded


def resized_views(images: Mapping[str, np.ndarray], height: int,
                  width: int) -> Dict[str, np.ndarray]:
    """Return every view resized to height x width (area interpolation), as the model sees."""
    return {view: cv2.resize(np.asarray(image), (width, height), interpolation=cv2.INTER_AREA)
            for view, image in images.items()}


def read_results(out: PathLike) -> List[dict]:
    """Return the whole trial records of ``out/results.jsonl`` (a torn last line is skipped)."""
    return read_records(Path(out) / RESULTS_FILE)


def _check_config_file(out: Path, config: PolicyEvalConfig) -> None:
    """Write the run's settings, or check a resumed run was started with the same ones."""
    def merge(stored: dict, wanted: Mapping) -> dict:
        return dict(stored, seeds=max(stored['seeds'], wanted['seeds']),
                    policies=list(dict.fromkeys(stored['policies'] + wanted['policies'])))

    write_settings(out / CONFIG_FILE, config.to_dict(), 'a run',
                   keys=('tasks', 'first_seed', 'max_steps', 'image_height', 'image_width',
                         'model', 'sampler_preset', 'imagine'),
                   show_values=True, merge=merge, sort_keys=False)


class WorldModelRun:
    """Base of the resumable runs of judged episodes into a folder, imagined in a world model.

    Args:
        config: the run's settings.
        out: the run's folder (created).
        judge: the image judge (see :data:`Judge`; None for a run that has none).
        log: where failures are reported.
        check_settings: writes the run's settings into ``out``, or checks that a resumed run
            was started with the same ones.

    A subclass sets ``_imagination``, the settings of the world model that
    :meth:`_world_model` loads at its first call.
    """

    def __init__(self, config, out: PathLike, judge: Optional[Judge],
                 log: Callable[[str], None], check_settings: Callable[[Path, Any], None]
                 ) -> None:
        """Create the folder and write or check its settings."""
        self._config = config
        self._out = Path(out)
        self._judge = judge
        self._log = log
        self._out.mkdir(parents=True, exist_ok=True)
        check_settings(self._out, config)
        self._loaded: Optional[LoadedModel] = None
        self._engine: Optional[ImaginationEngine] = None

    def _world_model(self) -> Tuple[ImaginationEngine, LoadedModel]:
        """Return the imagination engine and its model, loaded at the first call."""
        if self._engine is None:
            self._engine, self._loaded = open_world_model(self._imagination, self._log)
        return self._engine, self._loaded


class PolicyEvaluation(WorldModelRun):
    """Runs the trials of a config into an output folder (resumable).

    Args:
        config: what to evaluate.
        out: the run's folder (created).
        judge: the image judge of imagined episodes (see :data:`Judge`).
        log: where per-trial failures are reported.

    """

    def __init__(self, config: PolicyEvalConfig, out: PathLike, judge: Judge,
                 log: Callable[[str], None] = lambda text: print(text, file=sys.stderr)
                 ) -> None:
        """Prepare the folder; loading the world model waits for the first trial."""
        # The simulator (MuJoCo, the 'sim' extra) is imported where it is started, so that
        # importing this module needs no MuJoCo.
        from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv

        super().__init__(config, out, judge, log, _check_config_file)
        self._env = DroidSimEnv(DroidSimConfig(image_height=config.image_height,
                                               image_width=config.image_width))
        self._imagination = config.imagination()

    def pending(self) -> List[Trial]:
        """Return the trials without a result yet."""
        done = {record['key'] for record in read_results(self._out)}
        return [trial for trial in plan_trials(self._config) if trial.key not in done]

    def _paths(self, trial: Trial) -> Tuple[Optional[Path], Optional[Path]]:
        if not self._config.record:
            return None, None
        base = self._out / 'episodes' / trial.episode_stem()
        base.parent.mkdir(parents=True, exist_ok=True)
        return base.with_name(base.name + '.sim.mcap'), base.with_name(
            base.name + '.imagined.mcap')

    def run_trial(self, trial: Trial) -> dict:
        """Run one trial (simulator, then world model); return its result record."""
        sim_path, imagined_path = self._paths(trial)
        real, truth = run_sim_episode(self._env, trial, self._config, sim_path)
        calibration = real.extra['calibration']
        instruction = real.extra['instruction']
        judged_real = self._judge(real.first_images, real.final_images, calibration,
                                  instruction)
        record = {'key': trial.key, 'policy': trial.policy, 'task': trial.task,
                  'seed': trial.seed, 'instruction': instruction,
                  'real': {**truth, 'steps': real.steps, 'wall_s': round(real.wall_s, 3),
                           'judge': asdict(judged_real),
                           'file': _relative(sim_path, self._out)}}
        if self._config.imagine:
            engine, loaded = self._world_model()
            model_config = loaded.model.config
            size = (model_config.view_height, model_config.view_width)
            low_first = resized_views(real.first_images, *size)
            low_final = resized_views(real.final_images, *size)
            record['real']['judge_model_resolution'] = asdict(self._judge(
                low_first, low_final, calibration, instruction))
            imagined, verdict = run_imagined_episode(
                engine, loaded, self._imagination, trial, self._config, real.extra['start'],
                calibration,
                imagined_path, self._judge)
            record['imagined'] = {'success': verdict.success,
                                  'instruction_followed': verdict.instruction_followed,
                                  'reason': verdict.reason, 'steps': imagined.steps,
                                  'wall_s': round(imagined.wall_s, 3),
                                  'file': _relative(imagined_path, self._out)}
        return record

    def run(self, progress: bool = True) -> Tuple[int, int]:
        """Run every pending trial; return (trials run, trials failed)."""
        return run_batch(self.pending(), self.run_trial, lambda trial: trial.key,
                         self._out / RESULTS_FILE, self._out / ERRORS_FILE,
                         lambda trial: {}, 'trial', 'evaluate policies', self._log, progress)

    def close(self) -> None:
        """Release the simulator."""
        self._env.close()


def _relative(path: Optional[Path], root: Path) -> Optional[str]:
    return None if path is None else str(path.relative_to(root))
