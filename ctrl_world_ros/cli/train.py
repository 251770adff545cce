"""``ctrl-world train``: train a world model from a recipe, resumably.

``ctrl-world train --recipe default --data DIR... --out RUN`` runs every stage (the
compositing default: frame cache, then the network; the latent recipes: frame cache,
VAE, latent cache, diffusion training) and resumes an interrupted run in the same ``RUN``
folder; a finished run is extended with a larger ``--steps``. ``--init CHECKPOINT``
fine-tunes a checkpoint (e.g. the imported official model with ``--recipe
svd_finetune``) on the user's DROID-format or MCAP episodes. Under ``torchrun
--nproc-per-node N`` the latent diffusion stage runs data-parallel.
"""

import argparse
from dataclasses import replace
import json
from pathlib import Path

from ctrl_world_ros.cli.arguments import add_command, add_quiet
from ctrl_world_ros.training.composite_pipeline import run_composite
from ctrl_world_ros.training.pipeline import run_recipe
from ctrl_world_ros.training.recipes import CompositeRecipe, get_recipe, RECIPES


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``train`` command to the ``ctrl-world`` subparsers."""
    parser = add_command(subparsers, 'train', 'train or fine-tune a world model (resumable)',
                         __doc__)
    parser.add_argument('--recipe', default='default', choices=sorted(RECIPES),
                        help='training recipe (default: default, the shipped model)')
    parser.add_argument('--data', nargs='+', required=True, metavar='PATH',
                        help='episode files or folders: MCAP episodes (e.g. a '
                             '`ctrl-world sim generate` folder) or a DROID-layout root')
    parser.add_argument('--out', required=True, metavar='DIR',
                        help='run folder (an existing one is resumed)')
    parser.add_argument('--init', default=None, metavar='CHECKPOINT',
                        help='start from this checkpoint folder (fine-tuning; its VAE is kept)')
    parser.add_argument('--vae-from', default=None, metavar='CHECKPOINT',
                        help='reuse the VAE of this checkpoint folder (the ablation recipes: '
                             'RUN/vae of a default run)')
    parser.add_argument('--device', default='cpu', help="torch device, e.g. 'cuda'")
    parser.add_argument('--steps', type=int, default=None,
                        help='diffusion steps (default: from the recipe)')
    parser.add_argument('--workers', type=int, default=1,
                        help='processes reading episodes into the frame cache')
    add_quiet(parser, 'no progress bars')
    parser.set_defaults(handler=run_train)
    return parser


def run_train(args: argparse.Namespace) -> int:
    """Run the recipe; print the final checkpoint folder as JSON."""
    init = Path(args.init) if args.init else None
    vae_from = Path(args.vae_from) if args.vae_from else None
    for path in (init, vae_from):
        if path is not None and not path.is_dir():
            raise FileNotFoundError(f'no checkpoint folder at {path}')
    recipe = get_recipe(args.recipe)
    if isinstance(recipe, CompositeRecipe):
        if vae_from is not None:
            raise ValueError(f'recipe {recipe.name!r} trains a compositing model: it has no '
                             'VAE, so --vae-from does not apply')
        train = recipe.train if args.steps is None else replace(recipe.train, steps=args.steps)
        final = run_composite(recipe.model_config, train, args.data, args.out, init=init,
                              workers=args.workers, progress=not args.quiet,
                              device=args.device, metadata={'recipe': recipe.name})
    else:
        final = run_recipe(recipe, args.data, args.out, device=args.device, init=init,
                           steps=args.steps, workers=args.workers, progress=not args.quiet,
                           vae_from=vae_from)
    print(json.dumps({'checkpoint': str(final)}))
    return 0
