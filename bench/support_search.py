r"""Benchmark: the held-object layer's support search on real simulator frames.

Where the gripper lets go, the layer drops the object onto the surface the two fixed
views agree on (:func:`ctrl_world_ros.model.composite.support.support_height`). This
scores that search where the truth is known: for every simulator episode's first frame
(scaled to the model's view size, with its rig calibration) it searches above the bowl's
centre (true surface: the bowl's floor, 1 cm), above every block on the table (true
surface: the block's top), above the towel's centre (its top) and above the table 6 cm
beside each block, clear of the other objects (the table: a neighbour must not be taken
for a support) up to ``--highest`` m, or with ``--clearance C`` from where the scripted
expert lets an object go (its bottom C above the surface, or above the bowl's rim by
1 cm + C; a negative C: the object's bottom estimated below it), and compares with the
simulator's object state (used for scoring only). ``--object-width`` sets the width of
the object let go (the layer's estimate at the grasp, which runs up to 6 cm for a 4 cm
block) and ``--off-centre D`` searches D m from each block's middle, in a direction drawn
per block (a policy does not let go exactly above it). Prints one JSON line per surface
and a last one with the summary: how many were found within ``--tolerance`` m, the mean
absolute error, by kind (bowl, block, towel, table).

Example::

    python bench/support_search.py --tasks pick_place stack --seeds 4 --first-seed 500
    python bench/support_search.py --tasks pick_place stack --seeds 40 --first-seed 540 \
        --clearance 0.012
    python bench/support_search.py --tasks pick_place stack place_on_towel \
        pick_place_unseen --seeds 40 --first-seed 540 --clearance 0   # docs/results.md
    python bench/support_search.py --tasks pick_place stack place_on_towel \
        pick_place_unseen --seeds 40 --first-seed 600 --clearance 0.012 \
        --object-width 0.06 --off-centre 0.005   # as in imagination (session 18)
"""

import argparse
import json
from typing import Optional

import cv2
import numpy as np

from ctrl_world_ros.model.composite.config import get_composite_config
from ctrl_world_ros.model.composite.support import support_height
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.vocabulary import SceneSpec

BOWL_FLOOR = 0.01
"""Height of the simulator bowl's floor above the table, m (``sim/scene.py``)."""

BOWL_RIM = SceneSpec().bowl_height
"""Height of the simulator bowl's rim above the table, m."""

PARKED_BELOW = -0.1
"""Objects a task does not use are parked under the table (z below this, m)."""


TOWEL_TOP = 0.004
"""Height of the simulator towel's top above the table, m (``sim/scene.py``)."""

BESIDE = 0.06
"""How far from a block (m) the table beside it is searched: the footprint's middle
(half the object's width across) then lies clear of the block."""

CLEAR = 0.05
"""How far (m) the table point beside a block must be from every other object's centre."""

OBJECT_WIDTH = 0.045
"""Default width of the object let go, m (the search's footprint is half of it across)."""


def _table_beside(xy: np.ndarray, others: np.ndarray) -> Optional[np.ndarray]:
    """Return a table point [2] :data:`BESIDE` from ``xy`` clear of ``others`` [N, 2]."""
    for angle in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
        point = xy + BESIDE * np.array([np.cos(angle), np.sin(angle)])
        if not len(others) or np.linalg.norm(others - point, axis=1).min() >= CLEAR:
            return point
    return None


def surfaces(env: DroidSimEnv, width: float = OBJECT_WIDTH):
    """Yield (name, kind, xy [2], true surface height m, object width m) of the scene.

    Kinds: ``bowl`` (its floor), ``block`` (its top), ``towel`` (its top), ``table`` (the
    table beside a block: a block near the footprint must not be taken for a support).
    """
    objects = {name: np.asarray(pose, np.float64)
               for name, pose in env.state().objects.items() if pose[2] >= PARKED_BELOW}
    centres = {name: pose[:2] for name, pose in objects.items() if name != 'towel'}
    for name, pose in objects.items():
        if name == 'towel':
            yield name, 'towel', pose[:2], TOWEL_TOP, width
        elif name == 'bowl':
            yield name, 'bowl', pose[:2], BOWL_FLOOR, width
        else:
            yield name, 'block', pose[:2], 2.0 * pose[2], width
            point = _table_beside(pose[:2], np.array(list(centres.values())))
            if point is not None:
                yield f'table beside {name}', 'table', point, 0.0, width


def main() -> None:
    """Score the support search and print JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', nargs='+', default=['pick_place', 'stack'])
    parser.add_argument('--seeds', type=int, default=4)
    parser.add_argument('--first-seed', type=int, default=500)
    parser.add_argument('--highest', type=float, default=0.07,
                        help='highest surface searched, m (the layer: the bottom of the object '
                             'let go)')
    parser.add_argument('--clearance', type=float, default=None,
                        help='search from this far (m) above where the expert puts an '
                             'object (instead of --highest)')
    parser.add_argument('--tolerance', type=float, default=0.01, help='m')
    parser.add_argument('--config', default='default', help='model config (its view size)')
    parser.add_argument('--object-width', type=float, default=OBJECT_WIDTH,
                        help='width of the object let go, m')
    parser.add_argument('--off-centre', type=float, default=0.0,
                        help='search this far (m) from the middle of each block, in a direction '
                             'drawn per block (seeded)')
    args = parser.parse_args()
    directions = np.random.default_rng(0)
    config = get_composite_config(args.config)
    width, height = config.view_width, config.view_height
    env = DroidSimEnv(DroidSimConfig())
    rows = []
    for task in args.tasks:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            observation = env.reset(task, seed)
            rig = env.rig_calibration().resized(width, height)
            views = np.stack([cv2.resize(np.asarray(observation.images[name]), (width, height),
                                         interpolation=cv2.INTER_AREA)
                              for name in env.config.views])
            valid = np.ones(views.shape[:3], bool)
            for name, kind, xy, truth, size in surfaces(env, args.object_width):
                angle = directions.uniform(0.0, 2.0 * np.pi)
                if kind == 'block':
                    xy = xy + args.off_centre * np.array([np.cos(angle), np.sin(angle)])
                highest = args.highest
                if args.clearance is not None:
                    put_on = BOWL_RIM + 0.01 if kind == 'bowl' else truth
                    highest = max(put_on + args.clearance, 0.0)
                found = support_height(views, valid, rig.cameras, rig.on_flange, xy,
                                       highest, size)
                row = {'task': task, 'seed': seed, 'object': name, 'kind': kind,
                       'true_m': round(float(truth), 4), 'found_m': round(float(found), 4),
                       'error_m': round(float(found - truth), 4)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary = {'surfaces': len(rows), 'tolerance_m': args.tolerance}
    for kind in ('bowl', 'block', 'towel', 'table', 'all'):
        chosen = [row for row in rows if kind in ('all', row['kind'])]
        errors = np.abs([row['error_m'] for row in chosen])
        summary[kind] = {'count': len(chosen),
                         'within_tolerance': int(np.sum(errors <= args.tolerance + 1e-9)),
                         'mean_abs_error_m': round(float(errors.mean()), 4) if len(chosen)
                         else None}
    print(json.dumps(summary))


if __name__ == '__main__':
    main()
