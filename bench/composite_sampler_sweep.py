"""Benchmark: choose the compositing model's sampler (Euler steps, last noise level, mixture).

Rolls a compositing checkpoint out open-loop (``evaluation.quality.imagine_composite``) on
selection episodes (not the evaluation set) for every combination of ``--steps``,
``--sigma-min`` and ``--mixture`` and prints one JSON line each: moving-region PSNR and
whole-frame PSNR (mean over views and clips), block persistence (recall of the recorded
blocks kept in place, ``evaluation.persistence``) and seconds per chunk. The choice goes
into the shipped ``config.json`` (``sigma_min``, ``hard_mixture``) and the engine's
``composite_steps``. PSNR rewards a blur between two candidates; persistence does not.

Example::

    python bench/composite_sampler_sweep.py --model RUN/diffusion/final --episodes DATA --split val
"""

import argparse
from dataclasses import replace
import itertools
import json
import time

import torch

from ctrl_world_ros.data.episode_frames import find_episodes
from ctrl_world_ros.evaluation.persistence import block_persistence
from ctrl_world_ros.evaluation.quality import imagine_composite, load_clips, score
from ctrl_world_ros.model.loading import load_world_model


def main() -> None:
    """Score every sampler setting and print the JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--model', required=True, help='compositing checkpoint folder')
    parser.add_argument('--episodes', nargs='+', required=True, help='selection episodes')
    parser.add_argument('--split', default=None, help="only this split, e.g. 'val'")
    parser.add_argument('--clips', type=int, default=8)
    parser.add_argument('--chunks', type=int, default=5)
    parser.add_argument('--steps', type=int, nargs='+', default=[1, 2, 3])
    parser.add_argument('--sigma-min', type=float, nargs='+', default=[0.02, 0.5])
    parser.add_argument('--mixture', nargs='+', choices=('hard', 'soft'),
                        default=['hard', 'soft'])
    parser.add_argument('--threads', type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = load_world_model(args.model).model
    cfg = model.config
    frames = args.chunks * cfg.num_future
    clips, _ = load_clips(find_episodes(args.episodes), cfg.view_height, cfg.view_width,
                          frames, split=args.split)
    clips = clips[:args.clips]
    truth = [clip.images[1:frames + 1] for clip in clips]
    settings = itertools.product(args.steps, args.sigma_min, args.mixture)
    for steps, sigma_min, mixture in settings:
        if steps == 1 and sigma_min != args.sigma_min[0]:
            continue  # one step never reaches sigma_min
        model.config = replace(cfg, sigma_min=sigma_min, hard_mixture=mixture == 'hard')
        began = time.perf_counter()
        predicted = imagine_composite(model, clips, args.chunks, steps=steps, progress=False)
        seconds = (time.perf_counter() - began) / (len(clips) * args.chunks)
        mean = score({'model': predicted}, clips)['methods']['model']['mean']
        kept = block_persistence(predicted, truth, cfg.num_future)
        print(json.dumps({'steps': steps, 'sigma_min': sigma_min, 'mixture': mixture,
                          'clips': len(clips), 'chunks': args.chunks,
                          'psnr_moving': mean['psnr_moving'], 'psnr': mean['psnr'],
                          'block_recall': kept['recall'],
                          'block_precision': kept['precision'],
                          'seconds_per_chunk': seconds}), flush=True)


if __name__ == '__main__':
    main()
