"""Episodes as training data: multi-view frames at the model rate, poses and actions.

Every source yields :class:`EpisodeFrames`, the one structure the latent cache and the
evaluations consume:

* MCAP episodes (recorded by the nodes or written by ``ctrl-world sim generate``): images
  of the three camera topics, the flange pose and the gripper from ``/joint_states``, the
  commanded ``/droid/action``;
* the DROID layout of the Ctrl-World extraction (``annotation/<split>/<id>.json`` + per-view
  5 fps mp4, as in ``shared/droid``): frames from the videos, poses from the 15 Hz state;
* the LeRobot v2.1 layout (a root with ``meta/info.json``; an episode is its
  ``data/chunk-XXX/episode_XXXXXX.parquet``) with openpi's or the droid_1.0.1 release's
  DROID keys: see :mod:`ctrl_world_ros.data.lerobot`.

Frames are taken every ``steps_per_frame`` control steps (3: 5 Hz, the model's rate) and
resized to the model's view size with area interpolation (what the imagination engine
does to its initial observation).
"""

from dataclasses import dataclass
import json
from pathlib import Path
from typing import Iterable, List, Optional, Sequence, Union

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.data.droid_annotation import load_droid_episode
from ctrl_world_ros.data.rig_from_episode import read_rig_calibration
from ctrl_world_ros.robot.actions import CONTROL_HZ, NS_PER_S
from ctrl_world_ros.robot.camera import RigCalibration
from ctrl_world_ros.robot.description import finger_to_gripper

PathLike = Union[str, Path]
STEPS_PER_FRAME = 3
"""Control steps (15 Hz) per model frame (5 Hz)."""


@dataclass(frozen=True)
class EpisodeFrames:
    """One episode at the model frame rate (F frames of V views).

    Attributes:
        images: [F, V, H, W, 3] uint8 RGB.
        poses: [F, 7] flange xyz (m) + euler 'xyz' (rad) + gripper (0 open .. 1 closed).
        steps: [F] control step of each frame (15 Hz steps from the episode start).
        actions: [S, 8] commanded DROID actions per control step (7 normalised joint
            velocities + gripper position); S may be 0 when none were recorded.
        instruction: the language instruction ('' if none).
        source: where it came from (a path).
        split: 'train', 'val' or '' when the source does not say.
        joints: [F, 7] arm joint positions (rad) of the frames, or None when unknown.
        calibration: the rig calibration at the source's image size, or None.

    """

    images: np.ndarray
    poses: np.ndarray
    steps: np.ndarray
    actions: np.ndarray
    instruction: str
    source: str
    split: str
    joints: Optional[np.ndarray] = None
    calibration: Optional[RigCalibration] = None

    def __post_init__(self) -> None:
        """Check that the arrays agree in length and shape."""
        frames = self.images.shape[0]
        if self.images.ndim != 5 or self.images.shape[-1] != 3:
            raise ValueError(f'{self.source}: images must be [F, V, H, W, 3], got '
                             f'{self.images.shape}')
        if self.poses.shape != (frames, 7) or self.steps.shape != (frames,):
            raise ValueError(f'{self.source}: {frames} frames but poses {self.poses.shape} '
                             f'and steps {self.steps.shape}')
        if self.actions.ndim != 2 or self.actions.shape[1] != 8:
            raise ValueError(f'{self.source}: actions must be [S, 8], got '
                             f'{self.actions.shape}')
        if self.joints is not None and np.shape(self.joints) != (frames, 7):
            raise ValueError(f'{self.source}: {frames} frames but joints '
                             f'{np.shape(self.joints)}')

    @property
    def num_frames(self) -> int:
        """Return F."""
        return int(self.images.shape[0])


def resize_views(views: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize [..., h, w, 3] uint8 views to [..., height, width, 3] (area interpolation)."""
    views = np.asarray(views)
    if views.shape[-3:-1] == (height, width):
        return views
    flat = views.reshape((-1,) + views.shape[-3:])
    resized = np.stack([cv2.resize(view, (width, height), interpolation=cv2.INTER_AREA)
                        for view in flat])
    return resized.reshape(views.shape[:-3] + (height, width, 3))


def _nearest(times: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Index of the entry of sorted ``times`` closest to each of ``wanted``."""
    right = np.clip(np.searchsorted(times, wanted), 1, len(times) - 1)
    left = right - 1
    return np.where(np.abs(times[left] - wanted) <= np.abs(times[right] - wanted), left, right)


def read_mcap_episode(path: PathLike, height: int, width: int,
                      steps_per_frame: int = STEPS_PER_FRAME,
                      image_topics: Sequence[str] = T.IMAGE_TOPICS) -> EpisodeFrames:
    """Read a recorded MCAP episode as :class:`EpisodeFrames` (views resized to HxW).

    Frame i is the image published at control step ``i * steps_per_frame``; poses are
    the recorded flange pose and the gripper from the finger joint at the same stamps.
    """
    with EpisodeReader(path) as reader:
        series = [reader.images(topic) for topic in image_topics]
        counts = {len(s.frames) for s in series}
        if len(counts) != 1 or not min(counts):
            raise ValueError(f'{path}: image topics hold {sorted(counts)} frames; need the '
                             'same non-zero count on every view')
        joints = reader.joint_states(T.JOINT_STATES, num_joints=8)
        pose_items = list(reader.messages(T.CARTESIAN_POSE))
        poses = [item.message.pose for item in pose_items]
        pose_times = np.asarray([item.log_time_ns for item in pose_items], np.int64)
        actions = np.asarray([np.asarray(item.message.data, np.float64)
                              for item in reader.messages(T.ACTION)
                              if len(item.message.data) == 8]).reshape(-1, 8)
        metadata = reader.metadata
        calibration = read_rig_calibration(reader)
    if not poses or not len(joints.positions):
        raise ValueError(f'{path}: no {T.CARTESIAN_POSE} or {T.JOINT_STATES} messages')
    image_times = series[0].log_times_ns
    chosen = np.arange(0, len(image_times), steps_per_frame)
    times = image_times[chosen]
    pose_index = _nearest(pose_times, times)
    joint_index = _nearest(joints.log_times_ns, times)
    xyz = np.array([[p.position.x, p.position.y, p.position.z] for p in poses])
    quat = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                     for p in poses])
    euler = Rotation.from_quat(quat).as_euler('xyz')
    gripper = np.clip(finger_to_gripper(joints.positions[joint_index, 7]), 0.0, 1.0)
    frame_poses = np.concatenate([xyz[pose_index], euler[pose_index], gripper[:, None]], 1)
    images = np.stack([s.frames[chosen] for s in series], axis=1)
    step_ns = NS_PER_S / CONTROL_HZ
    steps = np.round((times - image_times[0]) / step_ns).astype(np.int64)
    extra = metadata.extra if metadata is not None else {}
    return EpisodeFrames(images=resize_views(images, height, width), poses=frame_poses,
                         steps=steps, actions=actions,
                         instruction=metadata.instruction if metadata is not None else '',
                         source=str(path), split=str(extra.get('split', '')),
                         joints=joints.positions[joint_index, :7].astype(np.float64),
                         calibration=calibration)


def read_video(path: PathLike) -> np.ndarray:
    """Return every frame of a video file as [N, H, W, 3] uint8 RGB."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise FileNotFoundError(f'cannot open video {path}')
    frames = []
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        capture.release()
    if not frames:
        raise ValueError(f'{path}: no frames')
    return np.stack(frames)


def read_droid_episode(annotation: PathLike, height: int, width: int,
                       steps_per_frame: int = STEPS_PER_FRAME) -> EpisodeFrames:
    """Read a DROID-layout episode (annotation JSON + 5 fps per-view mp4s)."""
    annotation = Path(annotation)
    episode = load_droid_episode(annotation)
    data = json.loads(annotation.read_text(encoding='utf-8'))
    if 'videos' not in data:
        raise ValueError(f'{annotation}: no field "videos"; not a DROID-format annotation')
    root = annotation.parents[2]
    videos = [read_video(root / video['video_path']) for video in data['videos']]
    steps = np.arange(0, episode.num_steps, steps_per_frame)
    count = min([len(v) for v in videos] + [len(steps)])
    images = np.stack([v[:count] for v in videos], axis=1)
    steps = steps[:count]
    poses = np.concatenate([episode.cartesian_position[steps],
                            np.clip(episode.gripper_position[steps], 0.0, 1.0)[:, None]], 1)
    actions = np.concatenate([episode.joint_velocity, episode.gripper_action[:, None]], 1)
    return EpisodeFrames(images=resize_views(images, height, width), poses=poses,
                         steps=steps.astype(np.int64), actions=actions,
                         instruction=episode.instruction, source=str(annotation),
                         split=annotation.parent.name,
                         joints=np.asarray(episode.joint_position[steps], np.float64))


def read_episode(path: PathLike, height: int, width: int,
                 steps_per_frame: int = STEPS_PER_FRAME) -> EpisodeFrames:
    """Read an ``.mcap`` episode, a DROID annotation ``.json`` or a LeRobot ``.parquet``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no episode file at {path}')
    if path.suffix == '.mcap':
        return read_mcap_episode(path, height, width, steps_per_frame)
    if path.suffix == '.json':
        return read_droid_episode(path, height, width, steps_per_frame)
    if path.suffix == '.parquet':
        # Imported here: the LeRobot module builds on EpisodeFrames from this one.
        from ctrl_world_ros.data.lerobot import read_lerobot_episode
        return read_lerobot_episode(path, height, width, steps_per_frame)
    raise ValueError(f'{path}: not an episode (.mcap, DROID annotation .json or LeRobot '
                     'episode .parquet)')


def find_episodes(paths: Iterable[PathLike]) -> List[Path]:
    """Expand files and folders into episode files, sorted per argument.

    A folder contributes its ``*.mcap`` files, or (a LeRobot root, with
    ``meta/info.json``) the parquet files of its committed episodes, or (a DROID root or
    annotation folder) its ``annotation/**/*.json`` / ``**/*.json`` files. Raises when
    nothing is found.
    """
    found: List[Path] = []
    for item in paths:
        item = Path(item)
        if item.is_file():
            found.append(item)
        elif (item / 'meta' / 'info.json').is_file():
            from ctrl_world_ros.data.lerobot import lerobot_episode_files
            found.extend(lerobot_episode_files(item))
        elif item.is_dir():
            mcaps = sorted(item.glob('*.mcap'))
            annotations = sorted((item / 'annotation').glob('**/*.json')) if (
                item / 'annotation').is_dir() else sorted(item.glob('**/*.json'))
            annotations = [a for a in annotations if a.name not in ('dataset.json',)]
            found.extend(mcaps or annotations)
        else:
            raise FileNotFoundError(f'no episode file or folder at {item}')
    if not found:
        raise FileNotFoundError(f'no episodes in {", ".join(map(str, paths))}')
    return found
