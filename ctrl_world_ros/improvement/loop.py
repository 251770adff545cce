"""The improvement loop (the paper's Algorithm 1): imagine, judge, keep the successes.

For every (task, seed) the simulator is reset to the seed's scene and its first
observation (images, joints, instruction) starts ``rollouts`` imagined episodes of the
policy in the world model (or, with ``initial``, the first frame of each of the user's
episode files does: MCAP episodes or DROID-format annotation JSON, e.g. from a real
robot), each with its own :class:`Perturbation`: rollout 0 is the plain
task, the others may tell the policy a paraphrase of the instruction and may first move
the arm to a random joint state (a linear joint-space motion imagined before the policy
takes over; see :mod:`ctrl_world_ros.improvement.perturbations`). Every rollout is
recorded to MCAP and judged from its images against the task's own instruction (the
image judge, which needs the simulator's calibrated cameras), or left unjudged (no judge:
the user's scenes) for a person to label with ``ctrl-world evaluate label``; a human
label in the episode file takes precedence over the judge's at export.

One JSON line per rollout goes to ``rollouts.jsonl`` (flushed and fsynced: an interrupted
run resumes after its last whole rollout); a rollout that raises goes to
``errors.jsonl`` and is skipped. What a run leaves is read, exported (the kept rollouts
as a LeRobot dataset) and summarised by :mod:`ctrl_world_ros.improvement.results`. Each
rollout is one episode of the runner (``policies/runtime.py``: the
prelude and the policy as its two stages), in the world model or the simulator, through
``evaluation.policy_eval``'s ``run_imagined_episode`` and ``run_sim_episode``. No rclpy.
"""

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
import sys
from typing import Callable, List, Mapping, Optional, Tuple, Union

from ctrl_world_ros.bag.errors import BagError
from ctrl_world_ros.bag.topics import resolve_topics
from ctrl_world_ros.evaluation.environments import scene_start
from ctrl_world_ros.evaluation.policy_eval import (
    Judge, Judgement, PolicyEvalConfig, Prelude, run_imagined_episode, run_sim_episode, Trial,
    WorldModelRun)
from ctrl_world_ros.evaluation.records import read_records, run_batch, write_settings
from ctrl_world_ros.evaluation.scene_settings import ImaginedSceneSettings, own_fields_first
from ctrl_world_ros.improvement.perturbations import (
    ParaphraseConfig, Paraphraser, Perturbation, plan_perturbations)
from ctrl_world_ros.policies.registry import JointInterpolationPolicy, make_policy
from ctrl_world_ros.robot.description import RobotDescription
from ctrl_world_ros.robot.validation import check_int
from ctrl_world_ros.rollout.initial_observation import from_droid_episode, InitialObservation
from ctrl_world_ros.rollout.session import observation_from_episode
from ctrl_world_ros.rollout.settings import SetupError
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.tasks import check_task_name

PathLike = Union[str, Path]
ROLLOUTS_FILE = 'rollouts.jsonl'
ERRORS_FILE = 'errors.jsonl'
CONFIG_FILE = 'improve.json'
INITIAL_SCENE = 'initial'
"""Task name of the rollouts that start from the user's episode files."""
IMAGINATIONS = ('world_model', 'simulator')
"""Where the rollouts run: the world model, or the simulator (an upper-bound control)."""
NOT_JUDGED = 'not judged: awaiting a human label (ctrl-world evaluate label)'
"""Reason recorded for the rollouts of a loop without a judge."""


@dataclass(frozen=True, kw_only=True)
class RolloutSettings(ImaginedSceneSettings):
    """How the imagined rollouts run: the fields ImproveConfig and ExperimentConfig share.

    Attributes:
        rollouts: imagined rollouts per scene (rollout 0 unperturbed).
        max_steps: the policy's step budget per rollout (15 steps = 1 s).
        paraphrase_fraction: chance that a perturbed rollout tells a paraphrase.
        arm_fraction: chance that a perturbed rollout starts from a random arm state.
        arm_offset_rad: largest per-joint offset of a random arm state, rad.
        prelude_steps: steps of the joint motion to a random arm state (15 = 1 s).
        paraphrases: where paraphrases come from.
        imagination: 'world_model' (the loop), or 'simulator': the same rollouts run in
            the reference simulator instead, judged the same way (an upper-bound control
            of what a perfect world model would give; it uses simulator data).

    The first observation's image size and the world model are its
    :class:`~ctrl_world_ros.evaluation.scene_settings.ImaginedSceneSettings` fields.
    """

    rollouts: int = 8
    max_steps: int = 225
    paraphrase_fraction: float = 0.5
    arm_fraction: float = 0.5
    arm_offset_rad: float = 0.25
    prelude_steps: int = 30
    paraphrases: ParaphraseConfig = field(default_factory=ParaphraseConfig)
    imagination: str = 'world_model'

    def rollout_settings(self) -> dict:
        """Return the :class:`RolloutSettings` fields, by name."""
        return {item.name: getattr(self, item.name) for item in fields(RolloutSettings)}


@dataclass(frozen=True)
class ImproveConfig(RolloutSettings):
    """What the loop imagines and how.

    Attributes:
        policy: the policy spec (``policies/registry.py``), e.g. 'bc:runs/bc'.
        tasks: simulator task names (their scenes give the initial observations).
        initial: instead of tasks, episode files whose first frame starts the rollouts
            (MCAP episodes or DROID-format annotation JSON); each file is one scene.
        instruction: the instruction of the ``initial`` scenes ('' : each file's own).
        seeds: scenes per task (seed first_seed + i; not used with ``initial``).
        first_seed: simulator seed of the first scene.

    The rollouts run as its :class:`RolloutSettings` fields say.
    """

    policy: str
    tasks: Tuple[str, ...] = ()
    initial: Tuple[str, ...] = ()
    instruction: str = ''
    seeds: int = 10
    first_seed: int = 0

    def __post_init__(self) -> None:
        """Validate every field (the policy spec is built once here)."""
        if self.imagination not in IMAGINATIONS:
            raise ValueError(f'imagination must be one of {IMAGINATIONS}, got '
                             f'{self.imagination!r}')
        if self.imagination == 'simulator' and self.initial:
            raise ValueError("imagination 'simulator' needs simulator tasks, not episode files")
        object.__setattr__(self, 'tasks', tuple(self.tasks))
        object.__setattr__(self, 'initial', tuple(str(path) for path in self.initial))
        if bool(self.tasks) == bool(self.initial):
            raise ValueError('give simulator tasks or initial episode files (one of them)')
        for path in self.initial:
            if not Path(path).is_file() or Path(path).suffix.lower() not in ('.mcap', '.json'):
                raise ValueError(f'initial observation {path!r}: not an .mcap episode or a '
                                 'DROID annotation .json file')
        if not isinstance(self.instruction, str):
            raise ValueError(f'instruction must be a string, got {self.instruction!r}')
        for task in self.tasks:
            check_task_name(task)
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f'tasks repeat: {list(self.tasks)}')
        make_policy(self.policy, 0).close()
        for name in ('seeds', 'rollouts', 'max_steps', 'prelude_steps', 'image_height',
                     'image_width'):
            check_int(name, getattr(self, name), 1, 'an integer')
        check_int('first_seed', self.first_seed, 0, 'an integer')
        for name in ('paraphrase_fraction', 'arm_fraction'):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f'{name} must be in [0, 1], got {value!r}')
        if not 0.0 <= self.arm_offset_rad <= 1.0:
            raise ValueError(f'arm_offset_rad must be in [0, 1] rad, got '
                             f'{self.arm_offset_rad!r}')
        if not isinstance(self.paraphrases, ParaphraseConfig):
            raise ValueError(f'paraphrases must be a ParaphraseConfig, got '
                             f'{self.paraphrases!r}')

    def evaluation_config(self) -> PolicyEvalConfig:
        """Return the episode settings the imagined rollouts share with policy evaluation."""
        return PolicyEvalConfig(policies=(self.policy,), tasks=self.tasks or ('pick_place',),
                                seeds=self.seeds,
                                first_seed=self.first_seed, max_steps=self.max_steps,
                                **self.scene_settings())

    def to_dict(self) -> dict:
        """Return a JSON-ready dict of the fields."""
        data = asdict(self)
        data['tasks'] = list(self.tasks)
        data['initial'] = list(self.initial)
        # Its own fields first, as before the rollout settings were shared.
        return own_fields_first(data, RolloutSettings)


@dataclass(frozen=True)
class Rollout:
    """One imagined rollout: a scene and its perturbation number."""

    task: str
    seed: int
    index: int

    @property
    def key(self) -> str:
        """Return the rollout's identity in ``rollouts.jsonl``."""
        return f'{self.task}|{self.seed}|{self.index}'

    @property
    def from_file(self) -> bool:
        """Return whether the scene is a user's episode file (``seed`` its number)."""
        return self.task == INITIAL_SCENE

    def episode_path(self, out: Path, kind: str = 'imagined') -> Path:
        """Return the rollout's MCAP file in ``out`` (``evaluate label`` finds it there).

        ``kind``: 'imagined' (world-model rollouts) or 'sim' (simulator rollouts).
        """
        return out / 'episodes' / self.task / f'seed_{self.seed:06d}' / \
            f'rollout_{self.index:03d}.{kind}.mcap'


def plan_rollouts(config: ImproveConfig) -> List[Rollout]:
    """Return every rollout of ``config``: task (or file), then seed, then perturbation."""
    if config.initial:
        return [Rollout(INITIAL_SCENE, number, index) for number in range(len(config.initial))
                for index in range(config.rollouts)]
    return [Rollout(task, config.first_seed + number, index) for task in config.tasks
            for number in range(config.seeds) for index in range(config.rollouts)]


def _no_judge(first_images, final_images, calibration, instruction) -> Judgement:
    """Stand in for a judge: leave the rollout for a person to label."""
    return Judgement(success=False, instruction_followed=False, reason=NOT_JUDGED)


def _check_config_file(out: Path, config: ImproveConfig) -> None:
    """Write the run's settings, or check a resumed run was started with the same ones."""
    def merge(stored: dict, wanted: Mapping) -> dict:
        return dict(wanted, seeds=max(stored['seeds'], config.seeds),
                    rollouts=max(stored['rollouts'], config.rollouts))

    wanted = config.to_dict()
    write_settings(out / CONFIG_FILE, wanted, 'an improvement run',
                   keys=[key for key in wanted if key not in ('seeds', 'rollouts', 'device')],
                   merge=merge)


class ImprovementLoop(WorldModelRun):
    """Runs the rollouts of a config into an output folder (resumable).

    Args:
        config: what to imagine.
        out: the run's folder (created).
        judge: the image judge of imagined rollouts (see ``evaluation.policy_eval.Judge``),
            or None: every rollout is recorded unjudged (not kept until a person labels
            it a success).
        log: where per-rollout failures are reported.

    """

    def __init__(self, config: ImproveConfig, out: PathLike, judge: Optional[Judge],
                 log: Callable[[str], None] = lambda text: print(text, file=sys.stderr)
                 ) -> None:
        """Prepare the folder and the paraphrase sources; the world model loads lazily."""
        super().__init__(config, out, judge, log, _check_config_file)
        self._paraphraser = Paraphraser(config.paraphrases)
        self._episode_config = config.evaluation_config()
        self._imagination = self._episode_config.imagination()
        self._env: Optional[DroidSimEnv] = None
        self._scene: Optional[Tuple[Tuple[str, int], InitialObservation, dict]] = None
        self._arm = RobotDescription()
        for number in range(len(config.initial)):  # a bad file fails now, not mid-run
            self._file_start(number)

    @property
    def out(self) -> Path:
        """Return the run's folder."""
        return self._out

    def pending(self) -> List[Rollout]:
        """Return the rollouts without a record yet."""
        done = {record['key'] for record in read_records(self._out / ROLLOUTS_FILE)}
        return [rollout for rollout in plan_rollouts(self._config) if rollout.key not in done]

    def _start(self, task: str, seed: int) -> Tuple[InitialObservation, dict]:
        """Return a scene's first observation and camera calibration (by view).

        A simulator scene is one reset (its exterior cameras are calibrated); a user's
        episode file has no calibration.
        """
        if self._scene is None or self._scene[0] != (task, seed):
            if task == INITIAL_SCENE:
                start, calibration = self._file_start(seed), {}
            else:
                if self._env is None:
                    self._env = DroidSimEnv(DroidSimConfig(
                        image_height=self._config.image_height,
                        image_width=self._config.image_width))
                start = scene_start(self._env.reset(task=task, seed=seed), task, seed,
                                    self._env.rig_calibration())
                calibration = self._env.calibration()
            self._scene = ((task, seed), start, calibration)
        return self._scene[1], self._scene[2]

    def _file_start(self, number: int) -> InitialObservation:
        """Return the first frame of the user's episode file ``number``."""
        path = Path(self._config.initial[number]).expanduser()
        try:
            if path.suffix.lower() == '.json':
                start = from_droid_episode(path)
            else:
                start = observation_from_episode(path, resolve_topics('droid', {}),
                                                 self._imagination.robot_description())
        except (OSError, BagError, SetupError) as error:
            raise ValueError(f'cannot read the initial observation {path}: {error}') from None
        if self._config.instruction:
            start = replace(start, instruction=self._config.instruction)
        if not start.instruction:
            raise ValueError(f'{path}: the episode has no instruction; give one '
                             '(--instruction)')
        return start

    def perturbations(self, task: str, seed: int) -> List[Perturbation]:
        """Return the perturbations of a scene's rollouts (the same on every call)."""
        start, _ = self._start(task, seed)
        config = self._config
        return plan_perturbations(
            seed, config.rollouts, start.instruction, self._paraphraser(start.instruction),
            start.joint_position, self._arm.position_lower, self._arm.position_upper,
            config.paraphrase_fraction, config.arm_fraction, config.arm_offset_rad)

    def _planned(self, rollout: Rollout) -> Optional[dict]:
        """Return a rollout's perturbation as a dict, or None if it cannot be planned."""
        try:
            return self.perturbations(rollout.task, rollout.seed)[rollout.index].to_dict()
        except Exception:  # noqa: B902 - only for the error log
            return None

    def run_rollout(self, rollout: Rollout) -> dict:
        """Imagine and judge one rollout; return its record."""
        start, calibration = self._start(rollout.task, rollout.seed)
        perturbation = self.perturbations(rollout.task, rollout.seed)[rollout.index]
        prelude = None
        if perturbation.arm_target is not None:
            prelude = Prelude(JointInterpolationPolicy(
                perturbation.arm_target, steps=self._config.prelude_steps),
                self._config.prelude_steps)
        in_simulator = self._config.imagination == 'simulator'
        path = rollout.episode_path(self._out, 'sim' if in_simulator else 'imagined')
        path.parent.mkdir(parents=True, exist_ok=True)
        trial = Trial(self._config.policy, rollout.task, rollout.seed)
        extra = {'episode_kind': 'improvement_rollout', 'rollout': str(rollout.index),
                 'imagination': self._config.imagination}
        truth = None
        if in_simulator:
            result, truth = run_sim_episode(
                self._env, trial, self._episode_config, path,
                instruction=perturbation.instruction, prelude=prelude, extra=extra)
            verdict = (self._judge or _no_judge)(
                result.first_images, result.final_images, calibration, start.instruction)
            model_name = 'simulator'
        else:
            engine, loaded = self._world_model()
            result, verdict = run_imagined_episode(
                engine, loaded, self._imagination, trial, self._episode_config, start,
                calibration, path, self._judge or _no_judge,
                instruction=perturbation.instruction, prelude=prelude, extra=extra)
            model_name = loaded.name
        record = {'key': rollout.key, 'task': rollout.task, 'seed': rollout.seed,
                  'index': rollout.index, 'policy': self._config.policy,
                  'scene': start.source, 'judged': self._judge is not None,
                  'instruction': start.instruction, 'perturbation': perturbation.to_dict(),
                  'success': bool(verdict.success),
                  'instruction_followed': bool(verdict.instruction_followed),
                  'reason': verdict.reason, 'steps': result.steps,
                  'policy_start_step': int(result.extra['policy_start_step']),
                  'wall_s': round(result.wall_s, 3), 'model': model_name,
                  'imagination': self._config.imagination,
                  'file': str(path.relative_to(self._out))}
        if truth is not None:
            record['truth'] = truth  # the simulator's verdict, for the judge's agreement
        return record

    def run(self, progress: bool = True) -> Tuple[int, int]:
        """Run every pending rollout; return (rollouts run, rollouts failed)."""
        return run_batch(self.pending(), self.run_rollout, lambda rollout: rollout.key,
                         self._out / ROLLOUTS_FILE, self._out / ERRORS_FILE,
                         lambda rollout: {'task': rollout.task, 'seed': rollout.seed,
                                          'index': rollout.index,
                                          'perturbation': self._planned(rollout)},
                         'rollout', 'improve: imagine', self._log, progress)

    def close(self) -> None:
        """Release the simulator."""
        if self._env is not None:
            self._env.close()
            self._env = None
