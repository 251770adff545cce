"""Fine-tuning a BC policy on exported rollouts (a LeRobot dataset), resumably.

:func:`lerobot_demonstrations` reads a LeRobot v2.0 / v2.1 dataset with DROID keys (the
``openpi_droid`` convention that :func:`~ctrl_world_ros.improvement.results.export_rollouts`
writes, or ``droid_1.0.1``) into the in-memory episodes that
:func:`~ctrl_world_ros.training.demonstrations.load_demonstrations` takes. :func:`finetune_policy`
fine-tunes a saved :class:`~ctrl_world_ros.policies.bc.BCPolicy` on them (optionally
mixed with replayed MCAP demonstrations, e.g. the policy's original training data) and
saves the result; a folder that already holds a policy fine-tuned from the same inputs
(the same base weights, dataset files, replay files and training settings: one SHA-256
fingerprint) is kept as it is.
"""

import hashlib
import json
from pathlib import Path
import shutil
import sys
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np

from ctrl_world_ros.data.episode_frames import find_episodes, resize_views
from ctrl_world_ros.data.lerobot import LOCK_NAME, read_lerobot
from ctrl_world_ros.data.lerobot_features import KEY_CONVENTIONS, LeRobotFormatError
from ctrl_world_ros.policies.bc import (
    CONFIG_FILE, load_bc, METADATA_FILE, save_bc, VIEWS, WEIGHTS_FILE, with_vocabulary)
from ctrl_world_ros.training.bc import BCTrainConfig, train_bc
from ctrl_world_ros.training.demonstrations import load_demonstrations

PathLike = Union[str, Path]
FINETUNE_KEY = 'finetune'
"""Key of the fine-tuning record in the saved policy's training metadata."""

DROID_FPS = 15
"""Control rate of DROID episodes (one dataset row per control step), Hz."""

_HASH_BLOCK = 1 << 20


def lerobot_demonstrations(root: PathLike, image_size: Optional[Tuple[int, int]] = None
                           ) -> List[Dict[str, object]]:
    """Return the episodes of a DROID-keyed LeRobot dataset as in-memory demonstrations.

    Args:
        root: the dataset's root folder (``meta/info.json``).
        image_size: (height, width) to resize the views to (cv2 area interpolation), so a
            large dataset fits in memory at the policy's input size; None keeps the
            stored size.

    Returns:
        One dict per episode (T rows): ``images`` (view -> [T, H, W, 3] uint8 for
        'exterior_1', 'exterior_2', 'wrist'), ``joints`` [T, 7] rad, ``gripper`` [T]
        (0 open .. 1 closed), ``actions`` [T, 8] (DROID-normalised joint velocities +
        gripper), ``instruction`` (the episode's task text) and ``source`` (its parquet
        file).

    Raises:
        FileNotFoundError: ``root`` is not a LeRobot dataset.
        LeRobotFormatError: its features match no DROID key convention, or its fps is
            not DROID's 15 Hz.

    """
    dataset = read_lerobot(root)
    convention = dataset.convention
    if convention is None:
        expected = {c.name: list(c.required_keys) for c in KEY_CONVENTIONS.values()}
        raise LeRobotFormatError(f'{dataset.root}: features {sorted(dataset.features)} match '
                                 f'no DROID key convention; need one of {expected}')
    if dataset.fps != DROID_FPS:
        raise LeRobotFormatError(f'{dataset.root}: fps {dataset.fps}; DROID demonstrations '
                                 f'are {DROID_FPS} Hz control steps')
    episodes = []
    for index in range(len(dataset)):
        data = dataset.episode(index)
        length = dataset.episode_length(index)
        images = {}
        for view, key in zip(VIEWS, convention.view_keys):
            frames = np.asarray(data[key])
            images[view] = frames if image_size is None else resize_views(frames, *image_size)
        actions = np.concatenate([np.asarray(data[key], np.float64).reshape(length, -1)
                                  for key in convention.action_keys], axis=1)
        episodes.append({
            'images': images,
            'joints': np.asarray(data[convention.key('joint_position')],
                                 np.float64).reshape(length, -1),
            'gripper': np.asarray(data[convention.key('gripper_position')],
                                  np.float64).reshape(-1),
            'actions': actions, 'instruction': str(data['task']),
            'source': str(dataset.data_file(index))})
    return episodes


def _hash_files(digest: 'hashlib._Hash', files: Iterable[Path], root: Optional[Path]) -> None:
    """Feed each file's name (relative to ``root`` if given) and content to ``digest``."""
    for path in files:
        name = str(path.relative_to(root)) if root is not None else str(path.resolve())
        digest.update(name.encode('utf-8') + b'\0')
        with path.open('rb') as handle:
            for block in iter(lambda: handle.read(_HASH_BLOCK), b''):
                digest.update(block)
        digest.update(b'\0')


def _dataset_files(root: Path) -> List[Path]:
    return sorted(path for path in root.rglob('*') if path.is_file()
                  and path.name != LOCK_NAME and not any(
                      part.startswith('.') for part in path.relative_to(root).parts))


def finetune_fingerprint(base_folder: PathLike, dataset_root: PathLike,
                         train_config: BCTrainConfig,
                         replay: Optional[Sequence[PathLike]] = None) -> str:
    """Return the SHA-256 (hex) of a fine-tuning's inputs.

    Hashed: the base policy's ``config.json`` and weights, every file of the dataset
    (names relative to its root, contents), every replayed episode file (resolved path,
    contents) and the training settings.
    """
    base, root = Path(base_folder), Path(dataset_root)
    digest = hashlib.sha256(b'ctrl_world_ros.finetune.v1\0')
    _hash_files(digest, [base / CONFIG_FILE, base / WEIGHTS_FILE], base)
    _hash_files(digest, _dataset_files(root), root)
    if replay:
        _hash_files(digest, find_episodes(replay), None)
    digest.update(json.dumps(train_config.to_dict(), sort_keys=True).encode('utf-8'))
    return digest.hexdigest()


def finetuned_fingerprint(folder: PathLike) -> Optional[str]:
    """Return the fingerprint of the policy fine-tuned into ``folder`` (None: there is none)."""
    path = Path(folder) / METADATA_FILE
    if not (path.is_file() and (Path(folder) / WEIGHTS_FILE).is_file()):
        return None
    try:
        training = json.loads(path.read_text(encoding='utf-8')).get('training', {})
    except json.JSONDecodeError:
        return None
    record = training.get(FINETUNE_KEY) if isinstance(training, dict) else None
    return record.get('fingerprint') if isinstance(record, dict) else None


def finetune_policy(base_folder: PathLike, dataset_root: PathLike, out_folder: PathLike,
                    train_config: BCTrainConfig = BCTrainConfig(),
                    replay: Optional[Sequence[PathLike]] = None, progress: bool = True,
                    log: Callable[[str], None] = lambda text: print(text, file=sys.stderr)
                    ) -> Path:
    """Fine-tune the BC policy of ``base_folder`` on a LeRobot dataset; return ``out_folder``.

    The dataset's episodes (at the policy's input size) and, if given, the ``replay``
    demonstrations (MCAP files or folders, filtered by ``train_config.demo_filter``) are
    loaded together and :func:`~ctrl_world_ros.training.bc.train_bc` fine-tunes the base
    policy on them (same architecture; the words of the dataset's instructions that the
    base does not know are added to its vocabulary, starting as ``<unk>``: see
    :func:`~ctrl_world_ros.policies.bc.with_vocabulary`). The policy is written to
    ``out_folder`` via a ``.partial`` folder beside it, its metadata recording the inputs
    under ``training.finetune`` (fingerprint, base, dataset, replay, episode counts). When
    ``out_folder`` already holds a policy fine-tuned from the same inputs, nothing is
    trained. The torch thread count is the caller's.

    Raises:
        ValueError: ``out_folder`` is the base folder, or exists and is not a fine-tuned
            policy (it is never overwritten then).
        FileNotFoundError: no base policy or no dataset.

    """
    base, root, out = Path(base_folder), Path(dataset_root), Path(out_folder)
    if out.resolve() == base.resolve():
        raise ValueError(f'the fine-tuned policy would overwrite its base {base}')
    policy = load_bc(base)
    replay = [str(path) for path in (replay or ())]
    fingerprint = finetune_fingerprint(base, root, train_config, replay)
    found = finetuned_fingerprint(out)
    if found == fingerprint:
        log(f'{out}: already fine-tuned from the same inputs; kept')
        return out
    if out.exists() and found is None and any(out.iterdir()):
        raise ValueError(f'{out} exists and holds no fine-tuned policy; it is not overwritten '
                         '(remove it or choose another folder)')
    config = policy.config
    episodes = lerobot_demonstrations(root, (config.image_height, config.image_width))
    policy = with_vocabulary(policy, [episode['instruction'] for episode in episodes])
    config = policy.config
    dataset = load_demonstrations(replay, config, train_config.demo_filter, episodes=episodes)
    tuned, _ = train_bc(dataset, train_config=train_config, init=policy, progress=progress)
    record = {'fingerprint': fingerprint, 'base': str(base.resolve()),
              'dataset': str(root.resolve()), 'replay': replay,
              'dataset_episodes': len(episodes),
              'replay_episodes': dataset.num_episodes - len(episodes)}
    staging = out.with_name(out.name + '.partial')
    if staging.exists():
        shutil.rmtree(staging)
    save_bc(tuned, staging, metadata={FINETUNE_KEY: record})
    if out.exists():
        shutil.rmtree(out)
    staging.replace(out)
    log(f'{out}: fine-tuned on {len(episodes)} episode(s) of {root}'
        + (f' and {record["replay_episodes"]} replayed' if replay else ''))
    return out
