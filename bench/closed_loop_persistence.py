"""Benchmark: whether the blocks survive a closed-loop rollout (world model vs simulator).

Reads recorded episodes (the MCAPs that ``ctrl-world improve run`` or ``ctrl-world evaluate
policies`` write, imagined or simulated) and, per second of each episode, counts the
blocks of its first frame (per view, the colour blobs of
:mod:`ctrl_world_ros.evaluation.persistence`) that are still seen anywhere in that view.
A block a policy picks up moves, so presence, not place, is counted; a gripper covering
it on the wrist view lowers both groups alike. Prints and writes (``--out``) one JSON
object: per group, per second, the share of first-frame blocks still present.

Example::

    python bench/closed_loop_persistence.py \
        --group world_model=reports/improve_expert_wm6k_fidelity/episodes \
        --group simulator=reports/improve_expert_sim/episodes --out reports/persistence.json
"""

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ctrl_world_ros.data.episode_frames import find_episodes, read_episode
from ctrl_world_ros.evaluation.persistence import block_centroids

FRAMES_PER_SECOND = 5  # frames of an episode as read_episode samples it (15 Hz steps / 3)


def presence_curve(images: np.ndarray, seconds: int) -> np.ndarray:
    """Return per second (1..seconds) the share of frame 0's blocks still seen [seconds].

    Args:
        images: [T, V, H, W, 3] uint8 frames at 5 Hz.
        seconds: length of the curve; seconds past the episode's end are NaN.

    """
    first = [block_centroids(images[0, view]) for view in range(images.shape[1])]
    curve = np.full(seconds, np.nan)
    for second in range(1, seconds + 1):
        t = second * FRAMES_PER_SECOND
        if t >= images.shape[0]:
            break
        seen = present = 0
        for view, blocks in enumerate(first):
            now = block_centroids(images[t, view])
            for color, place in blocks.items():
                if place is not None:
                    seen += 1
                    present += now[color] is not None
        curve[second - 1] = present / seen if seen else np.nan
    return curve


def main() -> None:
    """Score every group of episodes and print the JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--group', action='append', required=True, metavar='NAME=PATH',
                        help='a named folder (searched for .mcap files at any depth) or episode '
                             'file; repeatable')
    parser.add_argument('--seconds', type=int, default=12, help='length of the curves')
    parser.add_argument('--height', type=int, default=64, help='frame height read')
    parser.add_argument('--width', type=int, default=96, help='frame width read')
    parser.add_argument('--out', default=None, metavar='FILE', help='also write the JSON here')
    args = parser.parse_args()
    if args.seconds < 1:
        parser.error(f'--seconds must be >= 1, got {args.seconds}')
    groups = {}
    for item in args.group:
        name, sep, path = item.partition('=')
        if not sep or not name or not path:
            parser.error(f'--group must be NAME=PATH, got {item!r}')
        folder = Path(path)
        nested = sorted(folder.rglob('*.mcap')) if folder.is_dir() else []
        groups[name] = nested or find_episodes([path])  # loop outputs nest per task / seed
    summary = {}
    for name, paths in groups.items():
        curves = np.stack([presence_curve(read_episode(path, args.height, args.width).images,
                                          args.seconds)
                           for path in tqdm(paths, desc=name, unit='episode')])
        counts = np.sum(~np.isnan(curves), axis=0)
        means = [round(float(np.mean(column[~np.isnan(column)])), 3) if count else None
                 for column, count in zip(curves.T, counts)]
        summary[name] = {'episodes': len(paths), 'present': means,
                         'episodes_per_second': [int(count) for count in counts]}
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + '\n')


if __name__ == '__main__':
    main()
