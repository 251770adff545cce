"""``ctrl-world evaluate``: measure world models.

``ctrl-world evaluate quality --episodes PATH... --out DIR`` runs the paper's open-loop
protocol (``ctrl_world_ros.evaluation.quality``): auto-regressive 1-s chunks driven by the
recorded poses from each episode's first frame, scored per view with PSNR / SSIM on whole
frames and on the moving region, against copy-last-frame and the VAE reconstruction;
the model under test is compared with every other method clip by clip (moving PSNR, 95 %
bootstrap interval). Writes ``quality.json``, ``quality.md``, ``strip.png`` and
``horizon.png`` (moving PSNR per 1-s chunk) into DIR. ``--block-persistence`` (simulator
episodes) also counts how many of the blocks of the recording each model keeps in place.

``ctrl-world evaluate policies --policy SPEC... --out DIR`` ranks policies in imagination
against the simulator; ``ctrl-world evaluate label PATH...`` labels imagined episodes by
hand (``ctrl_world_ros.cli.policy_evaluation``).
"""

import argparse
import json
from pathlib import Path

from ctrl_world_ros.cli.arguments import add_command_group, add_quiet
from ctrl_world_ros.cli.policy_evaluation import add_commands as add_policy_commands
from ctrl_world_ros.data.episode_frames import find_episodes
from ctrl_world_ros.evaluation.comparison import paired_comparison
from ctrl_world_ros.evaluation.persistence import persistence_table
from ctrl_world_ros.evaluation.quality import (
    copy_last, imagine, imagine_composite, load_clips, new_frames_per_chunk, score,
    vae_reconstruction)
from ctrl_world_ros.evaluation.report import frame_strip, horizon_plot, markdown_table
from ctrl_world_ros.model.composite.model import CompositeWorldModel
from ctrl_world_ros.model.sampler import get_sampler_preset, SAMPLER_PRESETS
from ctrl_world_ros.rollout.engine import ImaginationConfig
from ctrl_world_ros.rollout.history import HISTORY_MODES, HistoryConfig
from ctrl_world_ros.ros.world_model_setup import default_history_indices, load_world_model


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``evaluate`` command group to the ``ctrl-world`` subparsers."""
    parser, commands = add_command_group(
        subparsers, 'evaluate',
        'measure world models (prediction quality, policy ranking)', __doc__)
    quality = commands.add_parser(
        'quality', help='open-loop prediction quality (PSNR / SSIM, moving region)',
        description='Score world models on held-out episodes; writes quality.json, '
                    'quality.md, strip.png and horizon.png.')
    quality.add_argument('--episodes', nargs='+', required=True, metavar='PATH',
                         help='episode files or folders (MCAP or DROID layout)')
    quality.add_argument('--out', required=True, metavar='DIR', help='report folder')
    quality.add_argument('--model', default='default',
                         help='the model under test: checkpoint folder or config name '
                              '(default: the shipped default model)')
    quality.add_argument('--name', default=None,
                         help='label of the model under test in the reports (default: its '
                              'config name, e.g. default)')
    quality.add_argument('--ablation', action='append', default=[], metavar='NAME=MODEL',
                         help='a further model to score the same way (repeatable)')
    quality.add_argument('--history-modes', nargs='+', default=list(HISTORY_MODES),
                         choices=HISTORY_MODES, help='history selection modes to score')
    quality.add_argument('--chunks', type=int, default=10, help='1-s chunks per clip')
    quality.add_argument('--split', default=None,
                         help="only episodes of this split, e.g. 'val' (default: all)")
    quality.add_argument('--max-clips', type=int, default=None, help='use at most N clips')
    quality.add_argument('--sampler', default='fast', choices=sorted(SAMPLER_PRESETS),
                         help='sampler preset of latent models')
    quality.add_argument('--composite-steps', type=int, default=ImaginationConfig.composite_steps,
                         help='Euler steps per chunk of compositing models (default: the '
                         "engine's, %(default)s)")
    quality.add_argument('--uncalibrated', action='store_true',
                         help='also score each compositing model without the calibration '
                              '(no arm masks: the ablation of the masks)')
    quality.add_argument('--references-only', action='store_true',
                         help='score only copy_last and the VAE reconstruction of --model '
                              "(an autoencoder's ceiling; no rollouts)")
    quality.add_argument('--block-persistence', action='store_true',
                         help="also score how many of the simulator's blocks each model "
                              'keeps in place (ctrl_world_ros.evaluation.persistence)')
    quality.add_argument('--batch-size', type=int, default=4, help='clips per forward')
    quality.add_argument('--seed', type=int, default=0, help='sampling seed')
    add_quiet(quality, 'no progress bars')
    quality.set_defaults(handler=run_quality)
    add_policy_commands(commands)
    return parser


def _named_models(args: argparse.Namespace):
    """Return [(name, spec)]: the model under test first (name 'model' unless --name)."""
    models = [(args.name or 'model', args.model)]
    for item in args.ablation:
        name, sep, spec = item.partition('=')
        if not sep or not name or not spec:
            raise ValueError(f'--ablation must be NAME=MODEL, got {item!r}')
        models.append((name, spec))
    names = [name for name, _ in models]
    for name in names:
        if name in ('copy_last', 'vae_reconstruction') or ':' in name:
            raise ValueError(f"model name {name!r} is taken by a baseline or holds ':'")
        if names.count(name) > 1:
            raise ValueError(f'two models are named {name!r}: names must be unique')
    return models


def run_quality(args: argparse.Namespace) -> int:
    """Run the quality evaluation; print the mean metrics as JSON."""
    if args.chunks < 1:
        raise ValueError(f'--chunks must be >= 1, got {args.chunks}')
    if args.references_only and args.ablation:
        raise ValueError('--references-only scores no world model: drop --ablation')
    loaded = [(name, load_world_model(spec)) for name, spec in _named_models(args)]
    reference = loaded[0][1].model
    config = reference.config
    frames = args.chunks * new_frames_per_chunk(reference)
    clips, skipped = load_clips(find_episodes(args.episodes), config.view_height,
                                config.view_width, frames, split=args.split)
    if args.max_clips is not None:
        clips = clips[:args.max_clips]
    if not clips:
        raise ValueError(f'no episode has the {frames + 1} frames of {args.chunks} chunks '
                         f'({len(skipped)} too short)')
    sampler = get_sampler_preset(args.sampler)
    predictions = {'copy_last': copy_last(clips, frames)}
    if not isinstance(reference, CompositeWorldModel):
        predictions['vae_reconstruction'] = vae_reconstruction(reference, clips, frames)
    under_test = None
    for name, item in [] if args.references_only else loaded:
        model = item.model.eval()
        if model.config.view_height != config.view_height or (
                model.config.view_width != config.view_width):
            raise ValueError(f'{name}: views of {model.config.view_height}x'
                             f'{model.config.view_width}, the model under test has '
                             f'{config.view_height}x{config.view_width}')
        if isinstance(model, CompositeWorldModel):
            own = item.name if name == 'model' and not args.name else name
            under_test = under_test or own
            predictions[own] = imagine_composite(model, clips, args.chunks,
                                                 steps=args.composite_steps, seed=args.seed,
                                                 progress=not args.quiet)
            if args.uncalibrated:
                predictions[f'{own}:uncalibrated'] = imagine_composite(
                    model, clips, args.chunks, steps=args.composite_steps, seed=args.seed,
                    calibrated=False, progress=not args.quiet)
            continue
        for mode in args.history_modes:
            history = HistoryConfig(mode=mode,
                                    indices=default_history_indices(model.config.num_history))
            own = item.name if name == 'model' and not args.name else name
            label = f'{own}:{mode}'
            under_test = under_test or label
            predictions[label] = imagine(model, clips, args.chunks, history, sampler,
                                         seed=args.seed, batch_size=args.batch_size,
                                         progress=not args.quiet)
    results = score(predictions, clips, segment_frames=new_frames_per_chunk(reference))
    if under_test is not None:
        results['comparison'] = paired_comparison(results['per_clip'], under_test,
                                                  seed=args.seed)
    if args.block_persistence:
        results['block_persistence'] = persistence_table(
            predictions, [clip.images[1:frames + 1] for clip in clips],
            new_frames_per_chunk(reference))
    results.update(chunks=args.chunks, frames=frames, skipped_short=len(skipped),
                   sampler=args.sampler, seed=args.seed,
                   models={name: item.source for name, item in loaded},
                   sources=[clip.source for clip in clips])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'quality.json').write_text(json.dumps(results, indent=2) + '\n')
    (out / 'quality.md').write_text(markdown_table(results, 'Prediction quality'))
    frame_strip(out / 'strip.png', clips[0], predictions)
    horizon_plot(results, out / 'horizon.png')
    print(json.dumps({name: table['mean'] for name, table in results['methods'].items()},
                     indent=2))
    return 0
