"""Benchmark: batched forward kinematics (flange pose) latency.

Prints one JSON object: batch, device, dtype, threads, median and best seconds per call.
Example: ``python bench/fk_latency.py --batch 1000 --threads 1``.
"""

import argparse
import json
import statistics
import time

import numpy as np
import torch

from ctrl_world_ros.robot.description import RobotDescription
from ctrl_world_ros.robot.kinematics import ForwardKinematics


def main() -> None:
    """Time ``ForwardKinematics.flange_pose`` on random joint batches."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--batch', type=int, default=1000)
    parser.add_argument('--repeats', type=int, default=20)
    parser.add_argument('--device', default='cpu')
    parser.add_argument('--dtype', choices=('float32', 'float64'), default='float64')
    parser.add_argument('--threads', type=int, default=None,
                        help='torch intra-op threads (default: torch decides)')
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    description = RobotDescription()
    fk = ForwardKinematics(description, device=args.device, dtype=getattr(torch, args.dtype))
    rng = np.random.default_rng(0)
    q = torch.from_numpy(rng.uniform(description.position_lower, description.position_upper,
                                     size=(args.batch, 7)))
    fk.flange_pose(q)
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        fk.flange_pose(q)
        if args.device.startswith('cuda'):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    print(json.dumps({'batch': args.batch, 'device': args.device, 'dtype': args.dtype,
                      'threads': torch.get_num_threads(),
                      'median_s': statistics.median(times), 'best_s': min(times)}))


if __name__ == '__main__':
    main()
