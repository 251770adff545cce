"""Demonstrations for behaviour cloning: recorded and in-memory episodes -> a :class:`BCDataset`.

:func:`load_demonstrations` reads MCAP episodes (files or folders, as
:func:`~ctrl_world_ros.data.episode_frames.find_episodes` expands them; e.g. a dataset of
``ctrl-world sim generate``) and in-memory episodes (dicts, e.g. imagined trajectories)
into a :class:`BCDataset`: every step's views resized once to the policy's input size,
with ``blob_features`` the views' colour-blob features (computed from the recorded
frames before the resize), its joints and gripper, and its target, the next ``chunk``
recorded actions. A target that runs past the episode's end is padded with zero
velocities and the last gripper position; a mask marks the padded actions, which do not
count in the loss.

Step i of an MCAP episode is the i-th ``/droid/action`` with the latest images and joint
state logged at or before it (the observation the action was chosen from).
"""

from dataclasses import dataclass
import json
from pathlib import Path
import sys
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
from tqdm import tqdm

from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.data.episode_frames import find_episodes, resize_views
from ctrl_world_ros.policies.base import CameraCalibration
from ctrl_world_ros.policies.bc import BCConfig, build_vocabulary
from ctrl_world_ros.policies.blob_features import blob_feature_series, feature_count
from ctrl_world_ros.robot.actions import normalize_joint_velocity
from ctrl_world_ros.robot.description import ARM_DOF, finger_to_gripper
from ctrl_world_ros.robot.validation import check_int
from ctrl_world_ros.sim.dataset import SIM_METADATA_NAME

PathLike = Union[str, Path]
VIEW_TOPICS = {'exterior_1': T.EXTERIOR_1_IMAGE, 'exterior_2': T.EXTERIOR_2_IMAGE,
               'wrist': T.WRIST_IMAGE}
"""Image topic of each view in a recorded episode."""
CAMERA_INFO_TOPICS = {'exterior_1': T.EXTERIOR_1_CAMERA_INFO,
                      'exterior_2': T.EXTERIOR_2_CAMERA_INFO}
"""Camera-info topic of each exterior view (calibrated blob features)."""


def _check_names(name: str, value) -> Tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Iterable):
        raise ValueError(f'{name} must be a sequence of names, got {value!r}')
    value = tuple(value)
    if not all(isinstance(item, str) and item for item in value):
        raise ValueError(f'{name} must hold non-empty strings, got {value!r}')
    return value


@dataclass(frozen=True)
class DemoFilter:
    """Which recorded episodes count as demonstrations.

    Attributes:
        tasks: task names to keep (episode metadata ``task``); () keeps every task.
        behaviours: behaviours to keep (metadata ``behaviour``: expert, missed_grasp,
            wrong_object, drop, explore); () keeps every episode, with or without one.
        success_only: keep only successful episodes (the simulator's verdict in the
            ``ctrl_world_sim`` record, else the episode outcome).
        max_episodes: keep the first N accepted episodes (0 = all).

    """

    tasks: Tuple[str, ...] = ()
    behaviours: Tuple[str, ...] = ('expert',)
    success_only: bool = True
    max_episodes: int = 0

    def __post_init__(self) -> None:
        """Validate the fields (names are stored as tuples)."""
        object.__setattr__(self, 'tasks', _check_names('tasks', self.tasks))
        object.__setattr__(self, 'behaviours', _check_names('behaviours', self.behaviours))
        if not isinstance(self.success_only, bool):
            raise ValueError(f'success_only must be a bool, got {self.success_only!r}')
        check_int('max_episodes', self.max_episodes, 0)

    def accepts(self, reader: EpisodeReader) -> bool:
        """Return whether the episode of ``reader`` passes the filter (metadata only)."""
        metadata = reader.metadata
        extra = dict(metadata.extra) if metadata is not None else {}
        if self.tasks and extra.get('task') not in self.tasks:
            return False
        if self.behaviours and extra.get('behaviour') not in self.behaviours:
            return False
        if self.success_only:
            record = reader.metadata_records.get(SIM_METADATA_NAME, {})
            if 'success' in record:
                return record['success'] == 'true'
            return metadata is not None and metadata.outcome == 'success'
        return True


@dataclass(frozen=True, eq=False)
class BCDataset:
    """Demonstration steps at the policy's input size, with their chunk targets.

    Attributes:
        images: [S, V, H, W, 3] uint8 RGB views of every step, in ``views`` order.
        joints: [S, 7] float32 joint positions, rad.
        gripper: [S] float32 gripper positions, 0 open .. 1 closed.
        targets: [S, chunk, 8] float32: the actions of steps i .. i + chunk - 1 (velocities
            DROID-normalised), padded past the episode end.
        mask: [S, chunk] bool: True where the target is a recorded action.
        episode: [S] int64 episode index of each step.
        instructions: the instruction of each episode.
        sources: where each episode came from (a file path or an in-memory label).
        views: view names of ``images``.
        blobs: [S, F] float32 blob features of every step (see
            :mod:`~ctrl_world_ros.policies.blob_features`), or None.
        blob_colors: the colours of ``blobs`` (() without).
        blob_count: blob slots per view and colour of ``blobs`` (0 without).
        blob_calibrated: ``blobs`` has the calibrated layout (6 values per blob).

    """

    images: np.ndarray
    joints: np.ndarray
    gripper: np.ndarray
    targets: np.ndarray
    mask: np.ndarray
    episode: np.ndarray
    instructions: Tuple[str, ...]
    sources: Tuple[str, ...]
    views: Tuple[str, ...]
    blobs: Optional[np.ndarray] = None
    blob_colors: Tuple[str, ...] = ()
    blob_count: int = 0
    blob_calibrated: bool = False

    def __post_init__(self) -> None:
        """Check that the arrays agree in length and layout."""
        steps = len(self.images)
        if self.blobs is not None:
            width = feature_count(self.views, self.blob_colors, self.blob_count,
                                  self.blob_calibrated)
            if self.blobs.shape != (steps, width) or self.blobs.dtype != np.float32 \
                    or not width:
                raise ValueError(f'blobs must be float32 [{steps}, {width}] for '
                                 f'{len(self.blob_colors)} colours x {self.blob_count} '
                                 f'blobs, got {self.blobs.dtype} {self.blobs.shape}')
        if self.images.ndim != 5 or self.images.shape[1] != len(self.views) \
                or self.images.dtype != np.uint8:
            raise ValueError(f'images must be uint8 [S, {len(self.views)}, H, W, 3], got '
                             f'{self.images.dtype} {self.images.shape}')
        for name, shape in (('joints', (steps, ARM_DOF)), ('gripper', (steps,)),
                            ('targets', (steps, self.chunk, ARM_DOF + 1)),
                            ('mask', (steps, self.chunk)), ('episode', (steps,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f'{name} must have shape {shape}, got '
                                 f'{getattr(self, name).shape}')
        if len(self.instructions) != len(self.sources):
            raise ValueError('instructions and sources must have one entry per episode')
        if steps and (self.episode.min() < 0 or self.episode.max() >= len(self.sources)):
            raise ValueError('episode indexes out of range')

    def __len__(self) -> int:
        """Return the number of steps."""
        return len(self.images)

    @property
    def num_episodes(self) -> int:
        """Return the number of episodes."""
        return len(self.sources)

    @property
    def chunk(self) -> int:
        """Return the actions per target."""
        return self.targets.shape[1]

    @property
    def image_size(self) -> Tuple[int, int]:
        """Return (height, width) of the stored views."""
        return self.images.shape[2], self.images.shape[3]

    def vocabulary(self) -> Tuple[str, ...]:
        """Return the words of the episodes' instructions (sorted)."""
        return build_vocabulary(self.instructions)

    def check_config(self, config: BCConfig) -> None:
        """Raise ValueError unless the dataset was built for ``config``'s inputs."""
        wanted = (tuple(config.views), (config.image_height, config.image_width),
                  config.chunk)
        found = (self.views, self.image_size, self.chunk)
        if wanted != found:
            raise ValueError(f'the dataset holds views {found[0]} at {found[1]} with chunk '
                             f'{found[2]}; the policy needs {wanted[0]} at {wanted[1]} with '
                             f'chunk {wanted[2]}: load the demonstrations with its config')
        if config.blob_features:
            wanted_blobs = (tuple(config.blob_colors), config.blob_count,
                            config.blob_calibrated)
            found_blobs = (tuple(self.blob_colors), self.blob_count, self.blob_calibrated)
            if self.blobs is None or wanted_blobs != found_blobs:
                raise ValueError(f'the policy needs blob features of colours '
                                 f'{wanted_blobs[0]} x {wanted_blobs[1]} blobs (calibrated: '
                                 f'{wanted_blobs[2]}); the dataset '
                                 f'holds {"none" if self.blobs is None else found_blobs}: '
                                 f'load the demonstrations with its config')


def chunk_targets(actions: np.ndarray, chunk: int) -> Tuple[np.ndarray, np.ndarray]:
    """Return the chunk targets [N, chunk, 8] and mask [N, chunk] of actions [N, 8].

    Target i holds actions i .. i + chunk - 1; past the end: zero velocities and the last
    gripper position, masked out.
    """
    actions = np.asarray(actions, np.float64)
    count = len(actions)
    index = np.arange(count)[:, None] + np.arange(chunk)[None]
    mask = index < count
    targets = actions[np.minimum(index, count - 1)].copy()
    targets[~mask, :ARM_DOF] = 0.0
    targets[~mask, ARM_DOF] = actions[-1, ARM_DOF]
    return targets.astype(np.float32), mask


def _episode_arrays(episode: Mapping[str, Any], config: BCConfig, label: str
                    ) -> Dict[str, Any]:
    """Validate an in-memory episode and return its resized views and targets."""
    for key in ('images', 'joints', 'gripper', 'actions'):
        if key not in episode:
            raise ValueError(f'{label}: an episode needs images, joints, gripper, actions '
                             f'and instruction; it lacks {key!r}')
    actions = np.asarray(episode['actions'], np.float64)
    joints = np.asarray(episode['joints'], np.float64)
    gripper = np.asarray(episode['gripper'], np.float64).reshape(-1)
    if actions.ndim != 2 or actions.shape[1] != ARM_DOF + 1 or not len(actions):
        raise ValueError(f'{label}: actions must be [N >= 1, 8], got {actions.shape}')
    if not np.all(np.isfinite(actions)):
        raise ValueError(f'{label}: actions hold NaN or Inf')
    count = len(actions)
    if joints.ndim != 2 or joints.shape[1] != ARM_DOF or len(joints) < count:
        raise ValueError(f'{label}: joints must be [T >= {count}, 7], got {joints.shape}')
    if len(gripper) < count:
        raise ValueError(f'{label}: gripper needs >= {count} entries, got {len(gripper)}')
    images = episode['images']
    missing = [view for view in config.views if view not in images]
    if missing:
        raise ValueError(f'{label}: no images of views {missing} (has {sorted(images)})')
    views = []
    for view in config.views:
        frames = np.asarray(images[view])
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 \
                or len(frames) < count:
            raise ValueError(f'{label}: images[{view!r}] must be uint8 [T >= {count}, H, W, '
                             f'3], got {frames.dtype} {frames.shape}')
        views.append(resize_views(frames[:count], config.image_height, config.image_width))
    blobs = None
    if config.blob_features:
        calibrations = None
        if config.blob_calibrated:
            calibrations = {view: value if isinstance(value, CameraCalibration)
                            else CameraCalibration.from_dict(value)
                            for view, value in dict(episode.get('calibration') or {}).items()}
        blobs = blob_feature_series({view: np.asarray(images[view])[:count]
                                     for view in config.views}, config.views,
                                    config.blob_colors, config.blob_count,
                                    calibrations=calibrations)
    targets, mask = chunk_targets(normalize_joint_velocity(actions), config.chunk)
    return {'images': np.stack(views, axis=1), 'blobs': blobs,
            'joints': joints[:count].astype(np.float32),
            'gripper': np.clip(gripper[:count], 0.0, 1.0).astype(np.float32),
            'targets': targets, 'mask': mask,
            'instruction': str(episode.get('instruction', ''))}


def _latest_at_or_before(times: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    return np.searchsorted(times, wanted, side='right') - 1


def _recorded_calibration(reader: EpisodeReader, topics: Mapping[str, Any]
                          ) -> Dict[str, CameraCalibration]:
    """Return the exterior views' calibrations of a recorded episode (those it has).

    Intrinsics: the first ``camera_info`` of the view; pose: ``camera_pose.<view>`` of
    the simulator's metadata record (the exterior cameras do not move in an episode).
    """
    record = reader.metadata_records.get(SIM_METADATA_NAME, {})
    result = {}
    for view, topic in CAMERA_INFO_TOPICS.items():
        key = f'camera_pose.{view}'
        if key not in record or topic not in topics:
            continue
        info = next(iter(reader.messages(topic)), None)
        if info is None:
            continue
        k = np.asarray(info.message.k, np.float64)
        result[view] = CameraCalibration(
            width=int(info.message.width), height=int(info.message.height), fx=k[0],
            fy=k[4], cx=k[2], cy=k[5], pose=np.asarray(json.loads(record[key]), np.float64))
    return result


def read_demonstration(path: PathLike, config: BCConfig,
                       demo_filter: Optional[DemoFilter] = None) -> Optional[Dict[str, Any]]:
    """Return an MCAP episode as an in-memory episode dict (None if ``demo_filter`` rejects it).

    The dict has ``images`` (view -> [N, H, W, 3] uint8 at the recorded size), ``joints``
    [N, 7], ``gripper`` [N], ``actions`` [N, 8], ``instruction`` and ``calibration``
    (exterior view -> CameraCalibration, those recorded): step i is action i with the
    latest observation logged at or before it.

    Raises:
        ValueError: the episode has no actions, or none after its first observation.

    """
    with EpisodeReader(path) as reader:
        if demo_filter is not None and not demo_filter.accepts(reader):
            return None
        topics = reader.topics()
        needed = [T.ACTION, T.JOINT_STATES] + [VIEW_TOPICS[view] for view in config.views]
        missing = [topic for topic in needed if topic not in topics]
        if missing:
            raise ValueError(f'{path}: a demonstration needs the topics {needed}; it lacks '
                             f'{missing}')
        series = {view: reader.images(VIEW_TOPICS[view]) for view in config.views}
        joints = reader.joint_states(T.JOINT_STATES, num_joints=ARM_DOF + 1)
        items = [(item.log_time_ns, np.asarray(item.message.data, np.float64))
                 for item in reader.messages(T.ACTION) if len(item.message.data) == ARM_DOF + 1]
        calibration = _recorded_calibration(reader, topics)
        metadata = reader.metadata
        instruction = metadata.instruction if metadata is not None else ''
        if not instruction and T.INSTRUCTION in topics:
            texts = [str(item.message.data) for item in reader.messages(T.INSTRUCTION)]
            instruction = texts[-1] if texts else ''
    if not items:
        raise ValueError(f'{path}: no 8-value {T.ACTION} messages')
    times = np.asarray([stamp for stamp, _ in items], np.int64)
    picks = {view: _latest_at_or_before(s.log_times_ns, times) for view, s in series.items()}
    joint_picks = _latest_at_or_before(joints.log_times_ns, times)
    valid = np.all([p >= 0 for p in picks.values()], axis=0) & (joint_picks >= 0)
    if not valid.any():
        raise ValueError(f'{path}: every action precedes the first observation')
    first = int(np.argmax(valid))  # actions before the first observation are dropped
    keep = slice(first, None)
    return {'images': {view: series[view].frames[picks[view][keep]] for view in series},
            'joints': joints.positions[joint_picks[keep], :ARM_DOF],
            'gripper': finger_to_gripper(joints.positions[joint_picks[keep], ARM_DOF]),
            'actions': np.stack([action for _, action in items])[keep],
            'instruction': instruction, 'calibration': calibration}


def load_demonstrations(paths: Iterable[PathLike], config: BCConfig,
                        demo_filter: DemoFilter = DemoFilter(),
                        episodes: Sequence[Mapping[str, Any]] = (),
                        progress: bool = False) -> BCDataset:
    """Read demonstrations into a :class:`BCDataset` at ``config``'s input size and chunk.

    Args:
        paths: MCAP episode files or folders of them (``find_episodes`` style); may be
            empty when ``episodes`` are given.
        config: the policy configuration (views, image size, chunk).
        demo_filter: which recorded episodes to keep (in-memory episodes are all kept).
        episodes: in-memory episodes, each a dict with ``images`` (view -> [T, H, W, 3]
            uint8), ``joints`` [T, 7] rad, ``gripper`` [T] (0 open .. 1 closed),
            ``actions`` [N, 8] (N <= T; step i = observation i then action i),
            ``instruction`` and optionally ``source`` (a label) and ``calibration``
            (view -> CameraCalibration or its dict; for calibrated blob features).
        progress: show a tqdm bar over the files.

    Raises:
        ValueError: a non-MCAP file, a malformed episode, or no episode accepted.
        FileNotFoundError: a path that does not exist, or a folder without episodes.

    """
    paths = list(paths)
    files = find_episodes(paths) if paths else []
    others = [str(f) for f in files if f.suffix != '.mcap']
    if others:
        raise ValueError(f'demonstrations must be MCAP episodes; not: {others[:3]}')
    parts: List[Dict[str, Any]] = []
    sources: List[str] = []
    for path in tqdm(files, desc='bc demonstrations', unit='episode', file=sys.stderr,
                     disable=not progress):
        if demo_filter.max_episodes and len(parts) >= demo_filter.max_episodes:
            break
        episode = read_demonstration(path, config, demo_filter)
        if episode is not None:
            parts.append(_episode_arrays(episode, config, str(path)))
            sources.append(str(path))
    for number, episode in enumerate(episodes):
        label = str(episode.get('source', f'episode {number}'))
        parts.append(_episode_arrays(episode, config, label))
        sources.append(label)
    if not parts:
        raise ValueError(f'no demonstration accepted ({demo_filter}) in '
                         f'{len(files)} file(s) and {len(episodes)} in-memory episode(s)')
    return BCDataset(
        images=np.concatenate([p['images'] for p in parts]),
        joints=np.concatenate([p['joints'] for p in parts]),
        gripper=np.concatenate([p['gripper'] for p in parts]),
        targets=np.concatenate([p['targets'] for p in parts]),
        mask=np.concatenate([p['mask'] for p in parts]),
        episode=np.concatenate([np.full(len(p['joints']), i, np.int64)
                                for i, p in enumerate(parts)]),
        instructions=tuple(p['instruction'] for p in parts), sources=tuple(sources),
        views=tuple(config.views),
        blobs=np.concatenate([p['blobs'] for p in parts]) if config.blob_features else None,
        blob_colors=tuple(config.blob_colors) if config.blob_features else (),
        blob_count=config.blob_count if config.blob_features else 0,
        blob_calibrated=config.blob_features and config.blob_calibrated)
