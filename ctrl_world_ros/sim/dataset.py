"""The synthetic DROID dataset: scripted simulator episodes written as MCAP episodes.

``generate_dataset(config, out)`` writes ``episode_000000.mcap``, ... into ``out``: the
same episode format as the world-model node records (topics of
:mod:`ctrl_world_ros.bag.topics`, sim time from 0 at 15 Hz), so every reader of recorded
episodes reads the dataset too. Episode ``i`` is fully determined by ``(config.seed, i)``:
its task, behaviour (:mod:`ctrl_world_ros.sim.behaviours`), simulator seed and split.

Layout of ``out``::

    dataset.json        the DatasetConfig (a resumed run must use the same one)
    index.jsonl         one JSON line per finished episode (appended as they finish)
    episode_000000.mcap ...

An episode is written to ``episode_NNNNNN.mcap.partial`` and renamed when complete, so an
interrupted run leaves no half episode under a final name; running again resumes.
"""

from dataclasses import asdict, dataclass, field
import json
import multiprocessing
import os
from pathlib import Path
import traceback
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from ctrl_world_ros.bag import message_dicts as msg
from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.bag.episode_writer import EpisodeWriter
from ctrl_world_ros.robot.actions import step_time_ns as control_step_time_ns
from ctrl_world_ros.robot.description import DROID_CONTROL_HZ, gripper_to_finger
from ctrl_world_ros.robot.validation import check_int
from ctrl_world_ros.sim.behaviours import (
    Behaviour, BehaviourConfig, BEHAVIOURS, DEFAULT_MIX, make_behaviour)
from ctrl_world_ros.sim.cameras import VIEWS
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv, Observation
from ctrl_world_ros.sim.tasks import BASE_TASK_NAMES, check_task_name

DATASET_FORMAT = 'ctrl_world_sim_dataset/1'
CONFIG_FILE = 'dataset.json'
INDEX_FILE = 'index.jsonl'
SIM_METADATA_NAME = 'ctrl_world_sim'
"""MCAP metadata record with the simulator facts of an episode (task, cameras, checks)."""

IMAGE_TOPICS = dict(zip(VIEWS, T.IMAGE_TOPICS))
CAMERA_INFO_TOPICS = dict(zip(VIEWS, T.CAMERA_INFO_TOPICS))


def episode_file_name(index: int) -> str:
    """Return the file name of dataset episode ``index``."""
    return f'episode_{index:06d}.mcap'


def step_time_ns(step: int) -> int:
    """Return the sim time of control step ``step`` (15 Hz from 0), ns."""
    return control_step_time_ns(0, step)


@dataclass(frozen=True)
class DatasetConfig:
    """What a synthetic dataset holds.

    Attributes:
        episodes: number of episodes.
        seed: dataset seed; episode i is drawn from ``numpy.random.default_rng((seed, i))``.
        tasks: tasks drawn uniformly per episode.
        mix: fraction of episodes per behaviour, in the order of ``BEHAVIOURS``.
        max_steps: control steps per episode at most (150 = 10 s).
        hold_steps: steps recorded after a scripted behaviour finished.
        image_height: rendered view height, pixels.
        image_width: rendered view width, pixels.
        validation_fraction: fraction of episodes marked split 'val'.
        robot_model: 'fr3' or 'panda'.
        behaviour: noise and timing of the behaviours.

    """

    episodes: int
    seed: int = 0
    tasks: Tuple[str, ...] = BASE_TASK_NAMES
    mix: Tuple[float, ...] = DEFAULT_MIX
    max_steps: int = 150
    hold_steps: int = 8
    image_height: int = 96
    image_width: int = 160
    validation_fraction: float = 0.05
    robot_model: str = 'fr3'
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)

    def __post_init__(self) -> None:
        """Validate every field."""
        for name, minimum in (('episodes', 1), ('seed', 0), ('max_steps', 2),
                              ('hold_steps', 0), ('image_height', 8), ('image_width', 8)):
            check_int(name, getattr(self, name), minimum)
        object.__setattr__(self, 'tasks', tuple(check_task_name(t) for t in self.tasks))
        if not self.tasks:
            raise ValueError('tasks must name at least one task')
        mix = tuple(float(m) for m in self.mix)
        if len(mix) != len(BEHAVIOURS) or min(mix) < 0 or not sum(mix) > 0:
            raise ValueError(f'mix must be {len(BEHAVIOURS)} non-negative weights for '
                             f'{BEHAVIOURS}, got {self.mix!r}')
        object.__setattr__(self, 'mix', mix)
        if not 0.0 <= self.validation_fraction < 1.0:
            raise ValueError(f'validation_fraction must be in [0, 1), got '
                             f'{self.validation_fraction!r}')
        if isinstance(self.behaviour, dict):
            object.__setattr__(self, 'behaviour', BehaviourConfig(
                **{k: tuple(v) if isinstance(v, list) else v
                   for k, v in self.behaviour.items()}))

    def to_dict(self) -> Dict:
        """Return the config as JSON-ready data (with the format tag)."""
        data = asdict(self)
        data['format'] = DATASET_FORMAT
        return data

    @classmethod
    def from_dict(cls, data: Dict) -> 'DatasetConfig':
        """Build a config from :meth:`to_dict` output."""
        data = dict(data)
        if data.pop('format', DATASET_FORMAT) != DATASET_FORMAT:
            raise ValueError(f'not a {DATASET_FORMAT} dataset config')
        for key in ('tasks', 'mix'):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)


@dataclass(frozen=True)
class EpisodePlan:
    """Everything drawn for one dataset episode before it runs.

    Attributes:
        index: episode index in the dataset.
        task: task name.
        behaviour: behaviour name (see ``BEHAVIOURS``).
        sim_seed: seed of the simulator reset (object layout, cameras, instruction).
        split: 'train' or 'val'.

    """

    index: int
    task: str
    behaviour: str
    sim_seed: int
    split: str


def plan_episode(config: DatasetConfig, index: int) -> EpisodePlan:
    """Return the plan of episode ``index`` (a pure function of config.seed and index)."""
    rng = np.random.default_rng((config.seed, index))
    task = config.tasks[int(rng.integers(len(config.tasks)))]
    weights = np.asarray(config.mix) / sum(config.mix)
    behaviour = BEHAVIOURS[int(rng.choice(len(BEHAVIOURS), p=weights))]
    sim_seed = int(rng.integers(2 ** 31))
    split = 'val' if rng.random() < config.validation_fraction else 'train'
    return EpisodePlan(index=index, task=task, behaviour=behaviour, sim_seed=sim_seed,
                       split=split)


class SimObservationWriter:
    """Writes one simulator observation (all output topics) at one sim time."""

    def __init__(self, writer: EpisodeWriter, env: DroidSimEnv) -> None:
        self._writer = writer
        self._env = env
        description = env.description
        self._names = list(description.joint_names) + [description.gripper_joint_name]
        self._base = description.base_link
        self._infos = {view: env.camera_info(view) for view in env.config.views}
        self._last_finger: Optional[float] = None

    def write(self, observation: Observation, time_ns: int) -> None:
        """Write every output topic of ``observation`` at sim time ``time_ns``."""
        for view, rgb in observation.images.items():
            frame = f'{view}_camera_optical_frame'
            self._writer.write(IMAGE_TOPICS[view], msg.image(rgb, time_ns, frame), time_ns)
            self._writer.write(CAMERA_INFO_TOPICS[view],
                               msg.camera_info(self._infos[view], time_ns, frame), time_ns)
        finger = float(gripper_to_finger(observation.gripper_position))
        finger_rate = 0.0 if self._last_finger is None else (
            (finger - self._last_finger) * DROID_CONTROL_HZ)
        self._last_finger = finger
        self._writer.write(T.JOINT_STATES, msg.joint_state(
            self._names, list(observation.joint_position) + [finger],
            list(observation.joint_velocity) + [finger_rate], time_ns), time_ns)
        self._writer.write(T.CARTESIAN_POSE, msg.pose(observation.flange_pose, time_ns,
                                                      self._base), time_ns)
        self._writer.write(T.CLOCK, msg.clock(time_ns), time_ns)


def _camera_record(env: DroidSimEnv) -> Dict[str, str]:
    """Return the camera extrinsics (optical frame in base, [4, 4]) of the episode start."""
    return {f'camera_pose.{view}': json.dumps(np.round(env.camera_pose(view), 6).tolist())
            for view in env.config.views}


def record_episode(env: DroidSimEnv, config: DatasetConfig, plan: EpisodePlan,
                   path: Path) -> Dict:
    """Run one planned episode in ``env`` and write it to ``path``; return its summary.

    The summary is what ``index.jsonl`` stores: index, file, task, behaviour, sim_seed,
    split, steps, success, instruction_followed, instruction.
    """
    observation = env.reset(task=plan.task, seed=plan.sim_seed)
    rng = np.random.default_rng((config.seed, plan.index, 1))
    behaviour: Behaviour = make_behaviour(plan.behaviour, env, rng, config.behaviour)
    metadata = EpisodeMetadata(
        model_name='simulator', seed=plan.sim_seed, instruction=observation.instruction,
        initial_observation=f'sim:{plan.task}:{plan.sim_seed}',
        extra={'source': 'ctrl_world_ros.sim.dataset', 'dataset_seed': str(config.seed),
               'dataset_index': str(plan.index), 'task': plan.task,
               'behaviour': behaviour.name, 'split': plan.split})
    with EpisodeWriter(path, metadata, overwrite=True) as writer:
        writer.register_default_topics()
        observations = SimObservationWriter(writer, env)
        writer.write(T.INSTRUCTION, msg.string(observation.instruction), 0)
        observations.write(observation, 0)
        held = 0
        steps = 0
        while steps < config.max_steps:
            action = behaviour.act()
            writer.write(T.ACTION, msg.float_array(action), step_time_ns(steps))
            observation = env.step(action)
            steps += 1
            observations.write(observation, step_time_ns(steps))
            if steps % DROID_CONTROL_HZ == 0:
                writer.flush_chunk()
            if behaviour.finished:
                held += 1
                if held > config.hold_steps:
                    break
        evaluation = env.evaluate()
        record = _camera_record(env)
        record.update(task=plan.task, behaviour=behaviour.name, steps=str(steps),
                      success=str(evaluation.success).lower(),
                      instruction_followed=str(evaluation.instruction_followed).lower(),
                      moved_distractors=','.join(evaluation.moved_distractors))
        writer.add_metadata_record(SIM_METADATA_NAME, record)
        writer.close(outcome='success' if evaluation.success else 'failure',
                     labeller='simulator')
    return {'index': plan.index, 'file': path.name.replace('.partial', ''),
            'task': plan.task, 'behaviour': behaviour.name, 'sim_seed': plan.sim_seed,
            'split': plan.split, 'steps': steps, 'success': bool(evaluation.success),
            'instruction_followed': bool(evaluation.instruction_followed),
            'instruction': observation.instruction}


def sim_config(config: DatasetConfig) -> DroidSimConfig:
    """Return the simulator configuration of a dataset."""
    return DroidSimConfig(robot_model=config.robot_model, image_height=config.image_height,
                          image_width=config.image_width)


def write_episode(env: DroidSimEnv, config: DatasetConfig, out: Path, index: int) -> Dict:
    """Record episode ``index`` under its final name in ``out`` (via a partial file)."""
    final = out / episode_file_name(index)
    partial = final.with_name(final.name + '.partial')
    summary = record_episode(env, config, plan_episode(config, index), partial)
    os.replace(partial, final)
    return summary


def read_index(out: Path) -> Dict[int, Dict]:
    """Return index -> summary of the finished episodes listed in ``out/index.jsonl``.

    Only entries whose episode file exists count (a line may outlive a deleted file).
    """
    path = Path(out) / INDEX_FILE
    done: Dict[int, Dict] = {}
    if not path.exists():
        return done
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a crash: that episode is redone
        if (Path(out) / entry.get('file', '')).is_file():
            done[int(entry['index'])] = entry
    return done


def _prepare_folder(config: DatasetConfig, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / CONFIG_FILE
    if config_path.exists():
        existing = DatasetConfig.from_dict(json.loads(config_path.read_text()))
        if replace_episodes(existing, config.episodes) != config:
            raise ValueError(f'{out} holds a dataset generated with other settings '
                             f'({config_path}); use another folder or the same settings')
    config_path.write_text(json.dumps(config.to_dict(), indent=2) + '\n')
    for stale in out.glob('*.mcap.partial'):
        stale.unlink()


def replace_episodes(config: DatasetConfig, episodes: int) -> DatasetConfig:
    """Return ``config`` with another episode count (growing a dataset keeps its episodes)."""
    data = config.to_dict()
    data['episodes'] = episodes
    return DatasetConfig.from_dict(data)


def generate_dataset(config: DatasetConfig, out, workers: int = 1,
                     progress: bool = True) -> List[Dict]:
    """Generate (or resume) the dataset in ``out``; return every episode's summary.

    Args:
        config: what to generate.
        out: the dataset folder (created if needed).
        workers: simulator processes (each renders on its own).
        progress: show a tqdm progress bar.

    """
    check_int('workers', workers, 1)
    out = Path(out)
    _prepare_folder(config, out)
    done = read_index(out)
    todo = [i for i in range(config.episodes) if i not in done]
    bar = tqdm(total=config.episodes, initial=config.episodes - len(todo), unit='episode',
               desc='sim generate', disable=not progress)
    with open(out / INDEX_FILE, 'a') as index_file:
        for summary in _run(config, out, todo, workers):
            index_file.write(json.dumps(summary, sort_keys=True) + '\n')
            index_file.flush()
            done[summary['index']] = summary
            bar.update(1)
    bar.close()
    return [done[i] for i in sorted(done) if i < config.episodes]


def _shard_worker(config_data: Dict, out: str, indexes: Sequence[int], results) -> None:
    """Process body: write the episodes ``indexes``, putting each summary on ``results``."""
    config = DatasetConfig.from_dict(config_data)
    try:
        env = DroidSimEnv(sim_config(config))
    except Exception as error:  # noqa: B902 - reported to the parent, which raises
        results.put(('error', None, f'{type(error).__name__}: {error}'))
        return
    with env:
        for index in indexes:
            try:
                results.put(('done', index, write_episode(env, config, Path(out), index)))
            except Exception:  # noqa: B902 - reported to the parent, which raises
                results.put(('error', index, traceback.format_exc()))
                return


def _run(config: DatasetConfig, out: Path, todo: Sequence[int],
         workers: int) -> Iterator[Dict]:
    if not todo:
        return
    if workers == 1:
        with DroidSimEnv(sim_config(config)) as env:
            for index in todo:
                yield write_episode(env, config, out, index)
        return
    context = multiprocessing.get_context('spawn')
    results = context.Queue()
    shards = [list(todo[w::workers]) for w in range(workers)]
    processes = [context.Process(target=_shard_worker, daemon=True,
                                 args=(config.to_dict(), str(out), shard, results))
                 for shard in shards if shard]
    for process in processes:
        process.start()
    try:
        for _ in range(len(todo)):
            kind, index, payload = results.get()
            if kind == 'error':
                where = 'starting a worker' if index is None else f'episode {index}'
                raise RuntimeError(f'sim generate failed in {where}:\n{payload}')
            yield payload
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()
            process.join()


def summarize(summaries: Sequence[Dict]) -> Dict:
    """Return counts per task, behaviour and outcome, and the total of 1-s chunks."""
    report: Dict = {'episodes': len(summaries), 'steps': 0, 'by_task': {},
                    'by_behaviour': {}, 'splits': {}}
    for entry in summaries:
        report['steps'] += entry['steps']
        for key, name in (('by_task', entry['task']), ('by_behaviour', entry['behaviour'])):
            counts = report[key].setdefault(name, {'episodes': 0, 'success': 0})
            counts['episodes'] += 1
            counts['success'] += int(entry['success'])
        report['splits'][entry['split']] = report['splits'].get(entry['split'], 0) + 1
    report['chunks_1s'] = int(report['steps'] // DROID_CONTROL_HZ)
    return report
