"""DROID pose statistics used to normalise the world model's 7-D pose conditioning.

A pose is ``[x, y, z, roll, pitch, yaw, gripper]``: the flange position in the robot base
frame (m), scipy euler ``'xyz'`` angles (rad) and the gripper position (0 open .. 1 closed).

The numbers are the per-dimension 1st and 99th percentiles over the DROID training set, as
shipped in ``shared/droid/stats/droid_stat.json`` (keys ``state_01`` / ``state_99``); the
Ctrl-World reference code ships the same values in ``dataset_meta_info/droid/stat.json``.
"""

from typing import Tuple

import torch

#: 1st percentile of each pose dimension (xyz m, euler xyz rad, gripper).
DROID_POSE_P01: Tuple[float, ...] = (
    0.2676655471324921,
    -0.441715806722641,
    -0.042784303426742554,
    -3.1373724937438965,
    -1.214390754699707,
    -2.11581574678421,
    0.0,
)

#: 99th percentile of each pose dimension (xyz m, euler xyz rad, gripper).
DROID_POSE_P99: Tuple[float, ...] = (
    0.781050771474838,
    0.4366717040538788,
    0.7843997478485107,
    3.137465238571167,
    0.9039141565561147,
    1.9915846586227417,
    0.9911894202232361,
)

#: Added to the denominator so a degenerate range cannot divide by zero (as the reference).
NORMALISATION_EPS = 1e-8


def normalise_pose(poses: torch.Tensor, low: Tuple[float, ...] = DROID_POSE_P01,
                   high: Tuple[float, ...] = DROID_POSE_P99) -> torch.Tensor:
    """Map raw poses [..., D] to [-1, 1]: ``2 * (x - low) / (high - low) - 1``, clipped.

    ``low`` and ``high`` hold D numbers each (the DROID percentiles by default); the result
    has the shape and dtype of ``poses``.
    """
    if poses.shape[-1] != len(low) or len(low) != len(high):
        raise ValueError(
            f'poses have last dim {poses.shape[-1]}, the statistics have {len(low)} / '
            f'{len(high)} entries')
    lo = torch.tensor(low, dtype=poses.dtype, device=poses.device)
    hi = torch.tensor(high, dtype=poses.dtype, device=poses.device)
    scaled = 2.0 * (poses - lo) / (hi - lo + NORMALISATION_EPS) - 1.0
    return scaled.clamp(-1.0, 1.0)
