"""Reader of the DROID annotation JSON written by the Ctrl-World extraction code.

One file holds one episode: 15 Hz robot state and action arrays plus 5 fps video
metadata (the per-view mp4 files sit in ``videos/<split>/<id>/{0,1,2}.mp4``).
"""

from dataclasses import dataclass
import json
from pathlib import Path
from typing import Sequence, Union

import numpy as np

from ctrl_world_ros.robot.episode import RecordedEpisode

ARM_DOF = 7

PathLike = Union[str, Path]


class DroidFormatError(ValueError):
    """A DROID annotation file is missing a field or has a field of the wrong shape."""


@dataclass(frozen=True)
class DroidEpisode(RecordedEpisode):
    """One DROID episode at 15 Hz (T control steps).

    Attributes:
        instruction: language instruction ('' when the episode has none).
        success: the episode's success label.

    The path (the annotation file), DROID episode id and the 15 Hz arrays are those
    of :class:`~ctrl_world_ros.robot.episode.RecordedEpisode`.
    """

    instruction: str
    success: bool


def _field(data: dict, key: str, width: int, path: Path) -> np.ndarray:
    if key not in data:
        raise DroidFormatError(
            f'{path}: no field {key!r} (is this a droid_subset-style 15 Hz annotation? '
            'droid_new_setup clips carry only 5 fps states)')
    array = np.asarray(data[key], dtype=np.float64)
    if width == 1 and array.ndim == 2 and array.shape[1] == 1:
        array = array[:, 0]
    expected_ndim = 1 if width == 1 else 2
    if array.ndim != expected_ndim or (width > 1 and array.shape[1] != width):
        raise DroidFormatError(
            f'{path}: field {key!r} has shape {array.shape}, expected [T, {width}]')
    if not np.all(np.isfinite(array)):
        raise DroidFormatError(f'{path}: field {key!r} holds NaN or Inf')
    return array


def load_droid_episode(path: PathLike) -> DroidEpisode:
    """Read one DROID annotation JSON file (droid_subset layout).

    Raises:
        FileNotFoundError: the file does not exist.
        DroidFormatError: a field is missing, malformed, or its length disagrees.

    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no DROID annotation file at {path}')
    with path.open('r', encoding='utf-8') as stream:
        try:
            data = json.load(stream)
        except json.JSONDecodeError as error:
            raise DroidFormatError(f'{path}: not valid JSON ({error})') from error
    fields = {
        'joint_position': _field(data, 'observation.state.joint_position', ARM_DOF, path),
        'cartesian_position': _field(data, 'observation.state.cartesian_position', 6, path),
        'gripper_position': _field(data, 'observation.state.gripper_position', 1, path),
        'joint_velocity': _field(data, 'action.joint_velocity', ARM_DOF, path),
        'gripper_action': _field(data, 'action.gripper_position', 1, path),
    }
    lengths = {name: len(array) for name, array in fields.items()}
    if len(set(lengths.values())) != 1:
        raise DroidFormatError(f'{path}: 15 Hz fields differ in length: {lengths}')
    texts = data.get('texts') or ['']
    return DroidEpisode(
        path=path,
        episode_id=int(data.get('episode_id', -1)),
        instruction=str(texts[0]),
        success=bool(data.get('success', False)),
        **fields,
    )


def load_droid_episodes(paths: Sequence[PathLike]) -> list:
    """Read several annotation files; see :func:`load_droid_episode`."""
    return [load_droid_episode(path) for path in paths]
