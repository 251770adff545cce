"""Benchmark: open-loop prediction quality and speed of one model across sampler settings.

The quality protocol of ``ctrl-world evaluate quality`` (auto-regressive 1-s chunks driven
by the recorded poses, stride history) repeated for a grid of Euler / Heun step counts and
classifier-free-guidance ramps, to pick the preset a trained model should run with.
Prints and writes (``--out``) one JSON object: per setting the mean and per-view metrics,
seconds per chunk (whole batch, decode included), denoiser evaluations and whether CFG
doubles the batch.

Examples::

    python bench/sampler_sweep.py --episodes data/sim_select --steps 3 4 6 8 --guidance 1 2
    python bench/sampler_sweep.py --episodes data/sim_select --model RUN/diffusion/final
"""

import argparse
import itertools
import json
from pathlib import Path
import time

from ctrl_world_ros.data.episode_frames import find_episodes
from ctrl_world_ros.evaluation.quality import (
    copy_last, imagine, load_clips, new_frames_per_chunk, score)
from ctrl_world_ros.model.sampler import get_sampler_preset, with_overrides
from ctrl_world_ros.rollout.history import HistoryConfig
from ctrl_world_ros.ros.world_model_setup import default_history_indices, load_world_model


def main() -> None:
    """Score every sampler setting of the grid and print the JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--episodes', nargs='+', required=True, metavar='PATH')
    parser.add_argument('--model', default='default',
                        help='checkpoint folder or config name (default: the shipped model)')
    parser.add_argument('--preset', default='fast', help='the preset the grid varies')
    parser.add_argument('--methods', nargs='+', default=['euler'], choices=('euler', 'heun'))
    parser.add_argument('--steps', nargs='+', type=int, default=[8])
    parser.add_argument('--guidance', nargs='+', type=float, default=[2.0],
                        help='max CFG weights of the ramp (1: guidance off)')
    parser.add_argument('--chunks', type=int, default=10)
    parser.add_argument('--max-clips', type=int, default=None)
    parser.add_argument('--batch-size', type=int, default=4)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', default=None, metavar='FILE', help='also write the JSON here')
    args = parser.parse_args()

    loaded = load_world_model(args.model)
    model = loaded.model.eval()
    config = model.config
    frames = args.chunks * new_frames_per_chunk(model)
    clips, _ = load_clips(find_episodes(args.episodes), config.view_height, config.view_width,
                          frames)
    clips = clips[:args.max_clips] if args.max_clips else clips
    if not clips:
        raise SystemExit(f'no episode has the {frames + 1} frames of {args.chunks} chunks')
    history = HistoryConfig(mode='stride', indices=default_history_indices(config.num_history))
    base = get_sampler_preset(args.preset)
    results = {'copy_last': score({'copy_last': copy_last(clips, frames)},
                                  clips)['methods']['copy_last']}
    for method, steps, guidance in itertools.product(args.methods, args.steps, args.guidance):
        sampler = with_overrides(base, method=method, steps=steps, min_guidance=1.0,
                                 max_guidance=guidance)
        started = time.perf_counter()
        predicted = imagine(model, clips, args.chunks, history, sampler, seed=args.seed,
                            batch_size=args.batch_size, progress=False)
        elapsed = time.perf_counter() - started
        table = score({'model': predicted}, clips)['methods']['model']
        name = f'{method}{steps}_cfg{guidance:g}'
        chunk_calls = -(-len(clips) // args.batch_size) * args.chunks
        results[name] = dict(table, seconds_per_chunk=round(elapsed / chunk_calls, 3),
                             evaluations=sampler.evaluations, guided=sampler.guided)
        print(json.dumps({name: {k: round(v, 3) for k, v in table['mean'].items()}}),
              flush=True)
    summary = {'model': loaded.source, 'preset': args.preset, 'clips': len(clips),
               'chunks': args.chunks, 'batch_size': args.batch_size, 'seed': args.seed,
               'settings': results}
    text = json.dumps(summary, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + '\n')
    print(text)


if __name__ == '__main__':
    main()
