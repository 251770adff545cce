"""Benchmark: wall seconds per imagined 1-s chunk (all views, decode included).

Random weights (speed does not depend on them). Prints one JSON object with config,
preset, steps, device, dtype, batch, seconds_per_chunk, realtime_factor (imagined seconds
per wall second, every episode of the batch counted) and the UNet forwards per chunk.

A compositing config (``default``) is timed as the imagination engine runs it: one whole
``ImaginationEngine.step`` per chunk (adapter, FK, arm masks, background memory, the
Euler steps) on the arm moving from the shipped simulator start frame with its
calibration; ``--steps`` sets its Euler steps (default 1). Its summary adds the minor
page faults per chunk (memory the kernel had to map and zero anew: about 10 000 a chunk
with ``--glibc-default-allocator``, a few hundred with the engine's default).

Examples::

    python bench/chunk_latency.py --config default --threads 1
    python bench/chunk_latency.py --config default --threads 1 --glibc-default-allocator
    python bench/chunk_latency.py --config default --threads 1 --composite-autocast bfloat16
    python bench/chunk_latency.py --config latent_default --preset fast
    python bench/chunk_latency.py --config svd --preset official --device cuda
"""

import argparse
import contextlib
import json
import platform
import resource
import statistics
import time
from typing import Optional

import numpy as np
import torch

from ctrl_world_ros.model.composite.config import composite_config_names
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.config import get_config
from ctrl_world_ros.model.sampler import get_sampler_preset, with_overrides
from ctrl_world_ros.model.shipped import SIM_START
from ctrl_world_ros.model.world_model import CtrlWorldModel
from ctrl_world_ros.robot.adapters import load_adapter
from ctrl_world_ros.robot.description import DROID_RESET_POSE
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.rollout.engine import ImaginationConfig, ImaginationEngine
from ctrl_world_ros.rollout.initial_observation import from_episode_bag
from ctrl_world_ros.rollout.predictor import predict_future_latents

CONTROL_HZ = 15.0
STEPS_PER_FRAME = 3


def _poses(frames: int, batch: int) -> torch.Tensor:
    """DROID-like poses [B, F, 7]: FK of small random motions around the reset pose."""
    rng = np.random.default_rng(0)
    joints = DROID_RESET_POSE + rng.normal(0.0, 0.05, size=(batch, frames, 7))
    flange = ForwardKinematics().flange_pose_numpy(joints)
    gripper = rng.uniform(0.0, 1.0, size=(batch, frames, 1))
    return torch.from_numpy(np.concatenate([flange, gripper], axis=-1)).float()


def _synchronise(device: torch.device) -> None:
    if device.type == 'cuda':
        torch.cuda.synchronize(device)


def composite_chunks(name: str, steps: int, repeats: int, keep_freed_memory: bool,
                     autocast: Optional[str] = None) -> dict:
    """Time whole engine steps of a compositing model; return the summary fields.

    ``autocast`` ('bfloat16'): run each step under CPU autocast to that dtype (the
    network's convolutions in it; not how the engine runs by default).
    """
    torch.manual_seed(0)
    model = CompositeWorldModel.from_config(name).eval()
    engine = ImaginationEngine(model, load_adapter('tracking'), ForwardKinematics(),
                               ImaginationConfig(composite_steps=steps,
                                                 keep_freed_memory=keep_freed_memory))
    engine.reset(from_episode_bag(SIM_START))
    velocity = np.tile([0.3, 0.2, 0.0, -0.2, 0.0, 0.3, 0.1], (15, 1))
    closing = np.linspace(0.0, 1.0, 15)
    precision = (torch.autocast('cpu', dtype=getattr(torch, autocast)) if autocast
                 else contextlib.nullcontext())
    with precision:
        engine.step(velocity, closing)  # warm-up
    times = []
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for index in range(repeats):
        start = time.perf_counter()
        with precision:
            engine.step(velocity * (-1) ** index, closing[::(-1) ** index])
        times.append(time.perf_counter() - start)
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / repeats
    seconds = statistics.median(times)
    return {'config': name, 'family': 'composite', 'steps': steps, 'device': 'cpu',
            'device_name': platform.processor() or platform.machine(),
            'threads': torch.get_num_threads(), 'dtype': 'float32', 'batch': 1,
            'network_forwards_per_chunk': steps,
            'imagined_seconds_per_chunk': 1.0, 'seconds_per_chunk': seconds,
            'seconds_per_chunk_min': min(times), 'realtime_factor': 1.0 / seconds,
            'keep_freed_memory': keep_freed_memory, 'minor_page_faults_per_chunk': faults,
            'autocast': autocast}


def main() -> None:
    """Time chunk predictions and print the JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--config', default='default', help='model config name')
    parser.add_argument('--preset', default='fast', help='sampler preset name')
    parser.add_argument('--steps', type=int, default=None, help='override the preset steps')
    parser.add_argument('--device', default='cpu')
    parser.add_argument('--dtype', choices=('float32', 'bfloat16', 'float16'), default=None,
                        help='CUDA: autocast dtype (default: the preset); CPU: weights dtype '
                             '(default float32)')
    parser.add_argument('--batch', type=int, default=1, help='episodes per chunk')
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--threads', type=int, default=None, help='torch CPU threads')
    parser.add_argument('--glibc-default-allocator', action='store_true',
                        help='compositing configs: leave the allocator as glibc sets it (the '
                             'engine keeps freed memory by default; for comparison)')
    parser.add_argument('--composite-autocast', choices=('bfloat16',), default=None,
                        help='compositing configs: run each chunk under CPU autocast to this '
                             'dtype (a CPU with native bfloat16; not the engine default)')
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.config in composite_config_names():
        print(json.dumps(composite_chunks(args.config, args.steps or 1, args.repeats,
                                          not args.glibc_default_allocator,
                                          args.composite_autocast)))
        return
    device = torch.device(args.device)
    config = get_config(args.config)
    sampler = get_sampler_preset(args.preset)
    if args.steps:
        sampler = with_overrides(sampler, steps=args.steps)
    if device.type == 'cuda':
        dtype = args.dtype or sampler.dtype
        sampler = with_overrides(sampler, dtype=dtype)
        weights_dtype = torch.float32
    else:
        dtype = args.dtype or 'float32'
        weights_dtype = getattr(torch, dtype)

    with torch.device(device):
        model = CtrlWorldModel.from_config(config)
    model = model.to(device=device, dtype=weights_dtype).eval()
    batch = args.batch
    latent = (config.latent_channels, config.stacked_latent_height, config.latent_width)
    generator = torch.Generator(device='cpu').manual_seed(0)
    history = torch.randn(batch, config.num_history, *latent, generator=generator)
    condition = torch.randn(batch, *latent, generator=generator)
    poses = _poses(config.num_frames, batch)
    history, condition = history.to(device), condition.to(device)

    def chunk() -> None:
        latents = predict_future_latents(model, sampler, history, condition, poses, generator)
        with torch.no_grad():
            model.decode_views(latents.to(weights_dtype))
        _synchronise(device)

    chunk()  # warm-up
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        chunk()
        times.append(time.perf_counter() - start)
    new_frames = config.num_future - int(config.future_includes_current)
    imagined_s = new_frames * STEPS_PER_FRAME / CONTROL_HZ
    seconds = statistics.median(times)
    print(json.dumps({
        'config': args.config, 'preset': args.preset, 'steps': sampler.steps,
        'method': sampler.method, 'guidance': [sampler.min_guidance, sampler.max_guidance],
        'cfg_mode': sampler.cfg_mode, 'device': args.device,
        'device_name': (torch.cuda.get_device_name(device) if device.type == 'cuda'
                        else platform.processor() or platform.machine()),
        'threads': torch.get_num_threads(), 'dtype': dtype, 'batch': batch,
        'unet_forwards_per_chunk': sampler.forward_passes,
        'imagined_seconds_per_chunk': imagined_s,
        'seconds_per_chunk': seconds, 'seconds_per_chunk_min': min(times),
        'realtime_factor': batch * imagined_s / seconds,
    }))


if __name__ == '__main__':
    main()
