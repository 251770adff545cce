"""``ctrl-world adapter``: evaluate and fit joint-velocity -> joint-position adapters.

``ctrl-world adapter eval --episodes FILE... [--adapter NAME[:PATH]]...`` prints one
JSON object with the FK check and each adapter's chunk errors; with
``--cross-validate`` it runs leave-one-episode-out cross-validation instead (the
fitted kinds named without a file are refit on each fold's other episodes, and so is
the impedance part of ``blend:PATH``, which is also scored at every blend weight with
the weight chosen fold by fold on the other folds; ``--refit NAME=PATH`` also refits
the recipe of an impedance file; ``--out DIR`` also writes one JSON file per fold and
the summary); ``--closed-loop`` rolls each adapter over whole episodes instead, chunk
after chunk from the first joints, its own predictions fed back as the next chunk's
start and history, as the imagination engine runs it. ``ctrl-world adapter fit
--kind {impedance,tracking,mlp} --episodes FILE... --out PATH`` fits one and saves it.
"""

import argparse
import json
from pathlib import Path
from typing import Dict, Tuple

from ctrl_world_ros.cli.arguments import add_command_group, add_quiet
from ctrl_world_ros.data.droid_annotation import load_droid_episodes
from ctrl_world_ros.robot.adapters.base import JointVelocityAdapter
from ctrl_world_ros.robot.adapters.crossval import (blend_fitter, cross_validate,
                                                    history_fitter, recipe_fitter,
                                                    refit_fitters, RefitBudget)
from ctrl_world_ros.robot.adapters.evaluation import evaluate_adapters, evaluate_closed_loop
from ctrl_world_ros.robot.adapters.impedance import (HISTORY_STEPS, ImpedanceAdapter,
                                                     ImpedanceConfig)
from ctrl_world_ros.robot.adapters.impedance_fit import fit_impedance, ImpedanceFitConfig
from ctrl_world_ros.robot.adapters.mlp import MLPConfig, MLPTrainConfig, train_mlp
from ctrl_world_ros.robot.adapters.official import OfficialAdapter
from ctrl_world_ros.robot.adapters.registry import (load_adapter, parse_spec,
                                                    shipped_adapter_names)
from ctrl_world_ros.robot.adapters.tracking import (fit_tracking_heads,
                                                    fit_tracking_with_holdout,
                                                    TrackingAdapter, TrackingFitConfig)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``adapter`` command group to the ``ctrl-world`` subparsers."""
    parser, commands = add_command_group(
        subparsers, 'adapter', 'evaluate or fit joint-velocity -> joint-position adapters',
        __doc__)

    evaluate = commands.add_parser(
        'eval', help='score adapters on DROID episodes (prints one JSON object)',
        description='Score adapters over 15-step chunks (every 5th start step) of DROID '
                    'annotation files; print one JSON object on stdout.')
    evaluate.add_argument('--episodes', nargs='+', required=True, metavar='FILE',
                          help='DROID annotation JSON files (droid_subset layout)')
    evaluate.add_argument('--adapter', action='append', default=None, metavar='NAME[:PATH]',
                          help='an adapter spec: naive, impedance[:PATH], tracking[:PATH], '
                               'mlp[:PATH], official:PATH, blend:PATH (PATH the official '
                               'weights); repeat for several (default: naive and every '
                               'adapter shipped in the package)')
    evaluate.add_argument('--cross-validate', action='store_true',
                          help='leave-one-episode-out: refit impedance, tracking and mlp '
                               '(named without a file) and the impedance part of blend:PATH '
                               'on the other episodes of each fold, score every adapter on '
                               'the held-out one; prints folds, the mean over folds, the '
                               'pooled error and the nested choice of the blend weight')
    evaluate.add_argument('--refit', action='append', default=[], metavar='NAME=PATH',
                          help='with --cross-validate: also refit, as NAME on each fold, the '
                               'structure and fit settings recorded in the impedance file '
                               'PATH (e.g. one written by adapter fit --kind impedance '
                               '--pose-bias); repeat for several')
    evaluate.add_argument('--nested', action='store_true',
                          help='with --cross-validate and blend:PATH: each fold chooses the '
                               'blend weight by an inner leave-one-episode-out on its own '
                               'training episodes (N (N - 1) / 2 more impedance refits)')
    evaluate.add_argument('--history-steps', type=int, default=0, metavar='P',
                          help='give every adapter up to P steps of what came before each '
                               'chunk (commands and joints; adapters that cannot use it '
                               'ignore it; default 0: none)')
    evaluate.add_argument('--history-select', default=None, metavar='NAME',
                          help='with --cross-validate: also score, as NAME, the impedance '
                               'refit of each fold with the history settings chosen on the '
                               'training episodes of the fold (needs --history-steps >= '
                               f'{HISTORY_STEPS}, or --closed-loop)')
    evaluate.add_argument('--closed-loop', action='store_true',
                          help='roll each adapter over each whole episode as the imagination '
                               'engine does: back-to-back 15-step chunks from the first '
                               'joints, each starting at the last predicted joints and given '
                               "the adapter's own previous commands and predictions as its "
                               'history; scores the joint error over the episode (per chunk) '
                               'and at its end (no --history-steps, no --nested)')
    evaluate.add_argument('--out', default=None, metavar='DIR',
                          help='with --cross-validate: also write fold_KK.json per fold and '
                               'summary.json to DIR')
    evaluate.add_argument('--max-iterations', type=int, default=None,
                          help='with --cross-validate: L-BFGS iterations of each impedance '
                               'and tracking refit (default: their fit defaults)')
    evaluate.add_argument('--epochs', type=int, default=None,
                          help='with --cross-validate: epochs of each mlp refit (default: '
                               'its training default)')
    evaluate.set_defaults(handler=run_eval)

    fit = commands.add_parser(
        'fit', help='fit a tracking model or train an MLP adapter and save it',
        description='Fit an adapter on DROID annotation files and save it; prints a '
                    'one-line JSON summary (training and held-out joint error, rad).')
    fit.add_argument('--kind', choices=('impedance', 'tracking', 'mlp'), required=True,
                     help='what to fit')
    fit.add_argument('--episodes', nargs='+', required=True, metavar='FILE',
                     help='DROID annotation JSON files to fit on')
    fit.add_argument('--out', required=True, metavar='PATH',
                     help='output file (.json for impedance and tracking, .safetensors '
                          'for mlp)')
    fit.add_argument('--seed', type=int, default=0, help='training seed (mlp)')
    fit.add_argument('--epochs', type=int, default=MLPTrainConfig.epochs,
                     help='training epochs (mlp)')
    fit.add_argument('--hidden', type=int, default=MLPConfig.hidden,
                     help='hidden width (mlp)')
    fit.add_argument('--batch-size', type=int, default=MLPTrainConfig.batch_size,
                     help='chunks per step (mlp)')
    fit.add_argument('--learning-rate', type=float, default=MLPTrainConfig.learning_rate,
                     help='peak learning rate (mlp)')
    fit.add_argument('--weight-decay', type=float, default=MLPTrainConfig.weight_decay,
                     help='AdamW weight decay (mlp)')
    fit.add_argument('--no-mirror', action='store_true',
                     help='do not add mirrored chunks (mlp)')
    fit.add_argument('--no-residual', action='store_true',
                     help='predict deltas from q0, not residuals of a tracking model (mlp)')
    fit.add_argument('--tracking', default=None, metavar='SPEC',
                     help='tracking base model of a residual mlp, e.g. tracking or '
                          'tracking:PATH (default: fit one on the same episodes); its '
                          'structure is refit on the episode heads for the held-out run')
    fit.add_argument('--max-iterations', type=int, default=None,
                     help='L-BFGS iterations per impedance or tracking fit (default: '
                          f'{ImpedanceFitConfig.max_iterations} and '
                          f'{TrackingFitConfig.max_iterations})')
    fit.add_argument('--pose-bias', action='store_true',
                     help='impedance: torque offsets affine in the joint positions (a '
                          'linearised gravity-model error about the ready pose)')
    fit.add_argument('--pose-bias-weight', type=float,
                     default=ImpedanceFitConfig.pose_bias_weight,
                     help='impedance: ridge weight of the pose-dependent torque gains')
    fit.add_argument('--shrink-weight', type=float, default=ImpedanceFitConfig.shrink_weight,
                     help='impedance: weight pulling each per-joint parameter toward its '
                          'mean over the joints')
    fit.add_argument('--selection', choices=('episodes', 'tail'),
                     default=TrackingFitConfig.selection,
                     help='how tracking structures are compared: leave-one-episode-out '
                          'or episode tails')
    fit.add_argument('--holdout-fraction', type=float,
                     default=TrackingFitConfig.holdout_fraction,
                     help='tail of each episode held out to select and score')
    add_quiet(fit)
    fit.set_defaults(handler=run_fit)
    return parser


def _named_adapters(specs) -> Dict[str, JointVelocityAdapter]:
    """Load each spec; keyed by adapter name, or by the whole spec on a repeated name."""
    names = [parse_spec(spec)[0] for spec in specs]
    adapters = {}
    for spec, name in zip(specs, names):
        key = name if names.count(name) == 1 else spec
        adapters[key] = load_adapter(spec)
    return adapters


def run_eval(args: argparse.Namespace) -> int:
    """Handle ``adapter eval``: print the JSON report; return the exit code."""
    specs = args.adapter or ['naive', *shipped_adapter_names()]
    if not args.cross_validate:
        if args.out is not None:
            raise ValueError('--out needs --cross-validate (eval prints its report)')
        if args.refit:
            raise ValueError('--refit needs --cross-validate')
        if args.nested:
            raise ValueError('--nested needs --cross-validate')
        if args.history_select is not None:
            raise ValueError('--history-select needs --cross-validate')
        adapters = _named_adapters(specs)
        episodes = load_droid_episodes(args.episodes)
        if args.closed_loop:
            if args.history_steps:
                raise ValueError('--closed-loop gives each adapter its own predictions as '
                                 'history: no --history-steps')
            print(json.dumps(evaluate_closed_loop(episodes, adapters)))
            return 0
        print(json.dumps(evaluate_adapters(episodes, adapters,
                                           history_steps=args.history_steps)))
        return 0
    return _run_cross_validation(args, specs)


def _run_cross_validation(args: argparse.Namespace, specs) -> int:
    """Handle ``adapter eval --cross-validate`` (see the module doc)."""
    names = [parse_spec(spec)[0] for spec in specs]
    if len(set(names)) != len(names):
        raise ValueError(f'--cross-validate needs distinct adapter names, got {specs}')
    refit = [name for spec, name in zip(specs, names)
             if parse_spec(spec)[1] is None and name in RefitBudget.REFIT_NAMES]
    blends = {name: parse_spec(spec)[1] for spec, name in zip(specs, names) if name == 'blend'}
    fixed = {name: load_adapter(spec) for spec, name in zip(specs, names)
             if name not in refit and name not in blends}
    budget = RefitBudget(max_iterations=args.max_iterations, epochs=args.epochs)
    episodes = load_droid_episodes(args.episodes)
    out = Path(args.out) if args.out is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)

    def write_fold(fold: dict) -> None:
        if out is not None:
            path = out / f'fold_{fold["fold"]:02d}.json'
            path.write_text(json.dumps(fold, indent=1) + '\n', encoding='utf-8')

    fitters = refit_fitters(refit, budget)
    for name, path in blends.items():
        if path is None:
            load_adapter(name)  # raises: the blend needs the official weights
        fitters[name] = blend_fitter(OfficialAdapter.from_path(path),
                                     refit_fitters(['impedance'], budget)['impedance'])
    for name, recipe in _recipes(args.refit).items():
        if name in fitters or name in fixed:
            raise ValueError(f'--refit name {name!r} is already an adapter of this run')
        fitters[name] = recipe_fitter(recipe, budget)
    if args.nested and not blends:
        raise ValueError('--nested chooses the weight of a blend: add --adapter blend:PATH')
    if args.history_select is not None:
        name = args.history_select
        if name in fitters or name in fixed:
            raise ValueError(f'--history-select name {name!r} is already an adapter of this run')
        if args.history_steps < HISTORY_STEPS and not args.closed_loop:
            raise ValueError(f'--history-select needs --history-steps >= {HISTORY_STEPS}, got '
                             f'{args.history_steps}')
        fitters[name] = history_fitter(refit_fitters(['impedance'], budget)['impedance'])
    report = cross_validate(episodes, fixed, fitters, on_fold=write_fold,
                            nested=list(blends) if args.nested else (),
                            history_steps=args.history_steps, closed_loop=args.closed_loop)
    if out is not None:
        (out / 'summary.json').write_text(json.dumps(report, indent=1) + '\n',
                                          encoding='utf-8')
    print(json.dumps(report))
    return 0


def _recipes(specs) -> Dict[str, ImpedanceAdapter]:
    """Parse ``--refit NAME=PATH`` specs into impedance recipes by name."""
    recipes: Dict[str, ImpedanceAdapter] = {}
    for spec in specs:
        name, sep, path = spec.partition('=')
        name = name.strip()
        if not sep or not name or not path:
            raise ValueError(f'--refit expects NAME=PATH, got {spec!r}')
        if name in recipes:
            raise ValueError(f'--refit name {name!r} given twice')
        recipes[name] = ImpedanceAdapter.load(path)
    return recipes


def _fit_config(args: argparse.Namespace) -> TrackingFitConfig:
    iterations = args.max_iterations or TrackingFitConfig.max_iterations
    return TrackingFitConfig(selection=args.selection, holdout_fraction=args.holdout_fraction,
                             max_iterations=iterations)


def _base_models(args: argparse.Namespace,
                 episodes: list) -> Tuple[TrackingAdapter, TrackingAdapter]:
    """Return the residual MLP's tracking model and its refit on the episode heads."""
    if args.tracking is None:
        return fit_tracking_with_holdout(episodes, _fit_config(args))
    tracking = load_adapter(args.tracking)
    if not isinstance(tracking, TrackingAdapter):
        raise ValueError(f'--tracking must name a tracking adapter, got {args.tracking!r}')
    return tracking, fit_tracking_heads(episodes, tracking.config, _fit_config(args))


def run_fit(args: argparse.Namespace) -> int:
    """Handle ``adapter fit``: fit, save, print a one-line JSON summary."""
    episodes = load_droid_episodes(args.episodes)
    if args.kind == 'impedance':
        iterations = args.max_iterations or ImpedanceFitConfig.max_iterations
        fit = ImpedanceFitConfig(max_iterations=iterations, shrink_weight=args.shrink_weight,
                                 pose_bias_weight=args.pose_bias_weight)
        adapter = fit_impedance(episodes, ImpedanceConfig(pose_bias=args.pose_bias), fit)
    elif args.kind == 'tracking':
        adapter = fit_tracking_with_holdout(episodes, _fit_config(args))[0]
    else:
        tracking = heldout_tracking = None
        if not args.no_residual:
            tracking, heldout_tracking = _base_models(args, episodes)
        config = MLPConfig(hidden=args.hidden, residual=not args.no_residual)
        train = MLPTrainConfig(epochs=args.epochs, batch_size=args.batch_size,
                               learning_rate=args.learning_rate,
                               weight_decay=args.weight_decay, seed=args.seed,
                               mirror=not args.no_mirror,
                               holdout_fraction=args.holdout_fraction,
                               progress=not args.quiet)
        adapter = train_mlp(episodes, config, train, tracking, heldout_tracking)
    path = adapter.save(args.out)
    summary = {
        'kind': args.kind,
        'out': str(path),
        'episodes': len(episodes),
        'train_joint_mae_rad': adapter.metadata.get('train_joint_mae_rad'),
        'heldout_joint_mae_rad': adapter.metadata.get('heldout_joint_mae_rad'),
    }
    print(json.dumps(summary))
    return 0
