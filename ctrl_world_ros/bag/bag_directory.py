"""Present an episode file as a rosbag2 bag directory (``metadata.yaml`` + the file).

Tools that open bag directories only (``rosbags.highlevel.AnyReader`` and
``rosbags.rosbag2.Reader`` 0.11 need ``metadata.yaml``) can then read an episode; ``ros2
bag`` and Foxglove open the ``.mcap`` file directly.
"""

import os
from pathlib import Path
import shutil
from typing import Union

from ctrl_world_ros.bag.episode_reader import EpisodeReader
from ctrl_world_ros.bag.rosbag2_metadata import bag_metadata, metadata_yaml_document, TopicSummary

LINK_MODES = ('symlink', 'hardlink', 'copy')


def write_bag_directory(episode_path: Union[str, Path], out_dir: Union[str, Path],
                        link: str = 'symlink') -> Path:
    """Create ``out_dir`` with a rosbag2 ``metadata.yaml`` and the episode file in it.

    Args:
        episode_path: a closed MCAP file (episode or any ros2-profile file).
        out_dir: the bag directory to create (may exist; an old metadata.yaml is replaced).
        link: how the file gets into the directory: 'symlink', 'hardlink' or 'copy'.

    Returns:
        the bag directory.

    """
    if link not in LINK_MODES:
        raise ValueError(f'link must be one of {LINK_MODES}, got {link!r}')
    episode_path, out_dir = Path(episode_path).resolve(), Path(out_dir)
    with EpisodeReader(episode_path, require_episode=False) as reader:
        topics = [TopicSummary(name=info.name, msg_type=info.msg_type,
                               offered_qos_profiles=info.offered_qos_profiles,
                               type_description_hash=info.type_hash,
                               message_count=info.message_count)
                  for info in reader.topics().values()]
        start = reader.start_time_ns if reader.message_count else 0
        duration = reader.end_time_ns - start if reader.message_count else 0
        custom = reader.metadata.to_record() if reader.metadata is not None else {}
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / episode_path.name
    if target.exists() or target.is_symlink():
        target.unlink()
    if link == 'symlink':
        target.symlink_to(episode_path)
    elif link == 'hardlink':
        os.link(episode_path, target)
    else:
        shutil.copy2(episode_path, target)
    metadata = bag_metadata(episode_path.name, topics, start, duration, custom)
    (out_dir / 'metadata.yaml').write_text(metadata_yaml_document(metadata), encoding='utf-8')
    return out_dir
