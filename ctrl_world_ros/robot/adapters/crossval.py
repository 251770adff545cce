"""Leave-one-episode-out cross-validation of adapters (``adapter eval --cross-validate``).

Fold k holds out episode k: the fitted adapters are refit on the other episodes and
every adapter is scored on the held-out episode's 15-step chunks (every 5th start, as
:func:`ctrl_world_ros.robot.adapters.evaluation.score_adapter`). Fixed adapters (the
official weights, naive, or a fitted kind given with a file) are scored as they are.
The summary gives, per adapter, the mean over folds of the per-fold errors (each fold
weighs the same, so the figure predicts the error on one unseen episode) and the
pooled error over all held-out chunks. Adapters that model the gripper
(``predict_gripper``) also get the gripper's per-chunk MAE, beside the baseline
``command`` (the commanded position taken as the measured one). A ``blend``
(:class:`BlendAdapter`) is also scored at every weight of :data:`WEIGHT_GRID`, and the
summary gives the nested weight selection (each fold's weight chosen on the others).
With ``history_steps`` > 0 every adapter is also given up to that many steps of what
came before each chunk in its episode (the same chunks; adapters that do not use a
history score as without it); :func:`history_fitter` refits an impedance adapter and
chooses its history settings on the fold's training episodes. With ``closed_loop``
every adapter is instead rolled over the held-out episode chunk after chunk, its own
predictions fed back as the next chunk's q0 and history
(:func:`~ctrl_world_ros.robot.adapters.evaluation.score_closed_loop`); a fold's
``chunks`` are then its back-to-back chunks.
"""

from dataclasses import asdict, dataclass, fields, replace
from typing import (Callable, ClassVar, Dict, List, Mapping, MutableMapping, Optional,
                    Sequence, Tuple)

import numpy as np

from ctrl_world_ros.robot.adapters.base import JointVelocityAdapter
from ctrl_world_ros.robot.adapters.blend import (BlendAdapter, BlendConfig,
                                                 nested_weight_selection, WEIGHT_GRID)
from ctrl_world_ros.robot.adapters.chunks import extract_chunks
from ctrl_world_ros.robot.adapters.evaluation import (closed_loop_chunks, CLOSED_LOOP_METRICS,
                                                      score_adapter, score_closed_loop)
from ctrl_world_ros.robot.adapters.gripper import gripper_chunks
from ctrl_world_ros.robot.adapters.impedance import (HISTORY_CANDIDATES, HistoryConfig,
                                                     ImpedanceAdapter, ImpedanceConfig)
from ctrl_world_ros.robot.adapters.impedance_fit import (fit_impedance, ImpedanceFitConfig,
                                                         select_history)
from ctrl_world_ros.robot.adapters.mlp import MLPConfig, MLPTrainConfig, train_mlp
from ctrl_world_ros.robot.adapters.registry import load_adapter, shipped_adapter_names
from ctrl_world_ros.robot.adapters.tracking import (fit_tracking_structure, TrackingConfig,
                                                    TrackingFitConfig)
from ctrl_world_ros.robot.episode import RecordedEpisode
from ctrl_world_ros.robot.kinematics import ForwardKinematics

Fitter = Callable[[Sequence[RecordedEpisode], MutableMapping[str, object]], JointVelocityAdapter]
"""Fits an adapter on a fold's training episodes; the mapping is a per-fold cache that
fitters may share (a residual MLP reuses the fold's tracking fit)."""

FoldCallback = Callable[[dict], None]
"""Called with each fold's report as soon as it is complete."""


def cross_validate(episodes: Sequence[RecordedEpisode],
                   fixed: Mapping[str, JointVelocityAdapter],
                   fitters: Mapping[str, Fitter],
                   on_fold: Optional[FoldCallback] = None,
                   fk: Optional[ForwardKinematics] = None,
                   nested: Sequence[str] = (), history_steps: int = 0,
                   closed_loop: bool = False) -> Dict[str, object]:
    """Run leave-one-episode-out cross-validation (module doc).

    Args:
        episodes: DROID episodes, one fold each.
        fixed: adapters scored as they are, by name.
        fitters: adapters refit on each fold's training episodes, by name.
        on_fold: called with each fold's report when it is complete.
        fk: forward kinematics for the flange errors.
        nested: names of blend fitters whose weight each fold chooses by an inner
            leave-one-episode-out on its own training episodes (each inner fold
            refits on the episodes but the held-out and the inner one, N (N - 1) / 2
            refits in all, each shared by the two folds that need it); the fold's
            score at that weight is ``nested`` in its scores.
        history_steps: give every adapter up to this many steps of what came before
            each held-out chunk (0: none, the adapters see q0 and the commands only).
        closed_loop: score each adapter rolled closed loop over the held-out episode
            (module doc; then ``history_steps`` must be 0 and ``nested`` empty, and
            the blends get no ``weight_errors``); the scores are
            :class:`~ctrl_world_ros.robot.adapters.evaluation.ClosedLoopScore` fields
            and the summary's ``mean`` and ``pooled`` cover its scalar metrics.

    Returns:
        ``{'folds': [fold report, ...], 'mean': {name: {'joint_mae_rad',
        'ee_position_mae_m'}}, 'pooled': {...}, 'gripper_mean': {name: MAE},
        'best': name, 'episodes': N, 'chunks': M}``; a fold report is ``{'fold',
        'held_out': {'episode_id', 'path'}, 'train_episodes', 'chunks', 'adapters':
        {name: {'joint_mae_rad', 'ee_position_mae_m', 'refit'[, 'history']}},
        'gripper_mae':
        {'command': MAE, name: MAE, ...}}``; a blend's scores add ``weight_errors``
        (the joint MAE at each weight of :data:`WEIGHT_GRID`) and the summary
        ``blend_weights`` (:func:`summarise`); an adapter with history settings
        (``history_config``) adds them as ``history``. JSON-ready.

    Raises:
        ValueError: fewer than two episodes (three with ``nested``), no adapter, a
            name in both mappings, a ``nested`` name that is not a fitter, or an
            episode too short for one 15-step chunk.

    """
    if len(episodes) < 2:
        raise ValueError(f'leave-one-episode-out needs >= 2 episodes, got {len(episodes)}')
    if not fixed and not fitters:
        raise ValueError('no adapter to cross-validate')
    both = sorted(set(fixed) & set(fitters))
    if both:
        raise ValueError(f'adapter names both fixed and refit: {both}')
    unknown = [name for name in nested if name not in fitters]
    if unknown:
        raise ValueError(f'nested weight selection needs blend fitters, got {unknown}')
    if closed_loop and (history_steps or nested):
        raise ValueError('a closed-loop check feeds each adapter its own predictions as '
                         'history: it takes no history_steps and no nested selection')
    if nested and len(episodes) < 3:
        raise ValueError(f'a nested selection needs >= 3 episodes, got {len(episodes)}')
    fk = fk or ForwardKinematics()
    chunk_sets = [extract_chunks([episode]) for episode in episodes]
    short = [str(e.path) for e, c in zip(episodes, chunk_sets) if len(c) == 0]
    if short:
        raise ValueError(f'episodes too short for a 15-step chunk: {short}')
    folds: List[dict] = []
    inner_fits: Dict[Tuple[str, frozenset], JointVelocityAdapter] = {}

    def inner_errors(name: str, outer: int) -> List[float]:
        """Mean inner-fold errors of blend ``name`` at each weight, outer fold ``outer``."""
        rows = []
        for inner in range(len(episodes)):
            if inner == outer:
                continue
            key = (name, frozenset((outer, inner)))
            if key not in inner_fits:
                inner_fits[key] = fitters[name](
                    [e for k, e in enumerate(episodes) if k not in key[1]], {})
            blend = inner_fits[key]
            if not isinstance(blend, BlendAdapter):
                raise ValueError(f'nested weight selection needs a blend, {name!r} is '
                                 f'{type(blend).__name__}')
            rows.append(blend.weight_errors(chunk_sets[inner]))
        return [float(x) for x in np.mean(rows, axis=0)]

    for index, (held, chunks) in enumerate(zip(episodes, chunk_sets)):
        train = [e for k, e in enumerate(episodes) if k != index]
        scores: Dict[str, dict] = {}
        g0, commands, measured = gripper_chunks([held])
        gripper = {'command': float(np.mean(np.abs(np.clip(commands, 0.0, 1.0) - measured)))}
        adapters = [(name, adapter, False) for name, adapter in fixed.items()]
        cache: Dict[str, object] = {}
        adapters += [(name, fit(train, cache), True) for name, fit in fitters.items()]
        for name, adapter, refit in adapters:
            score = (score_closed_loop(adapter, held, fk) if closed_loop else
                     score_adapter(adapter, chunks, fk, [held], history_steps))
            scores[name] = {**asdict(score), 'refit': refit}
            if isinstance(getattr(adapter, 'history_config', None), HistoryConfig):
                scores[name]['history'] = asdict(adapter.history_config)
            if isinstance(adapter, BlendAdapter) and not closed_loop:
                scores[name]['weight_errors'] = list(adapter.weight_errors(chunks))
            if name in nested:
                inner = inner_errors(name, index)
                best = int(np.argmin(inner))
                scores[name]['nested'] = {
                    'weight': WEIGHT_GRID[best], 'inner_weight_errors': inner,
                    'joint_mae_rad': scores[name]['weight_errors'][best]}
            if hasattr(adapter, 'predict_gripper'):
                predicted = adapter.predict_gripper(g0, commands)
                gripper[name] = float(np.mean(np.abs(predicted - measured)))
        fold = {
            'fold': index,
            'held_out': {'episode_id': str(held.episode_id), 'path': str(held.path)},
            'train_episodes': [str(e.episode_id) for e in train],
            'chunks': closed_loop_chunks(held) if closed_loop else len(chunks),
            'adapters': scores,
            'gripper_mae': gripper,
        }
        folds.append(fold)
        if on_fold is not None:
            on_fold(fold)
    report = summarise(folds)
    if closed_loop:
        report['closed_loop'] = True
    return report


def summarise(folds: Sequence[dict]) -> Dict[str, object]:
    """Return the cross-validation report of fold reports (see :func:`cross_validate`).

    Adapters scored at every blend weight on every fold (``weight_errors``) get
    ``blend_weights``: ``{'grid': WEIGHT_GRID, 'nested': {name:
    nested_weight_selection(...)}}`` (with two folds or more: each fold's weight
    chosen on the other folds' held-out errors, whose refits saw that fold's episode),
    and with a fully nested selection on every fold (``nested`` scores) ``'inner':
    {name: {'joint_mae_rad': mean over folds at the inner-chosen weight, 'folds':
    [{'weight', 'joint_mae_rad'}, ...]}}``.
    """
    names = list(folds[0]['adapters'])
    weights = np.array([fold['chunks'] for fold in folds], dtype=np.float64)
    mean, pooled = {}, {}
    for name in names:
        mean[name], pooled[name] = {}, {}
        for metric in [m for m in CLOSED_LOOP_METRICS
                       if all(m in fold['adapters'][name] for fold in folds)]:
            values = np.array([fold['adapters'][name][metric] for fold in folds])
            mean[name][metric] = float(values.mean())
            pooled[name][metric] = float((values * weights).sum() / weights.sum())
    best = min(names, key=lambda n: mean[n]['joint_mae_rad'])
    gripper = {name: float(np.mean([fold['gripper_mae'][name] for fold in folds]))
               for name in folds[0]['gripper_mae']}
    report = {
        'folds': list(folds),
        'mean': mean,
        'pooled': pooled,
        'gripper_mean': gripper,
        'best': best,
        'episodes': len(folds),
        'chunks': int(weights.sum()),
    }
    blended = [name for name in names
               if all('weight_errors' in fold['adapters'][name] for fold in folds)]
    if blended and len(folds) >= 2:
        report['blend_weights'] = {'grid': list(WEIGHT_GRID), 'nested': {
            name: nested_weight_selection([fold['adapters'][name]['weight_errors']
                                           for fold in folds]) for name in blended}}
        inner = [name for name in blended
                 if all('nested' in fold['adapters'][name] for fold in folds)]
        if inner:
            report['blend_weights']['inner'] = {name: {
                'joint_mae_rad': float(np.mean([fold['adapters'][name]['nested'][
                    'joint_mae_rad'] for fold in folds])),
                'folds': [{key: fold['adapters'][name]['nested'][key]
                           for key in ('weight', 'joint_mae_rad')} for fold in folds],
            } for name in inner}
    return report


@dataclass(frozen=True)
class RefitBudget:
    """Budgets of the per-fold refits of :func:`refit_fitters` (None: the fit default).

    Attributes:
        max_iterations: L-BFGS iterations of each impedance and tracking fit.
        epochs: epochs of each MLP training.
        seed: MLP training seed.

    """

    REFIT_NAMES: ClassVar[Tuple[str, ...]] = ('impedance', 'tracking', 'mlp')
    """Adapter kinds that can be refit per fold."""

    max_iterations: Optional[int] = None
    epochs: Optional[int] = None
    seed: int = 0

    def __post_init__(self) -> None:
        """Validate the budgets."""
        for name in ('max_iterations', 'epochs'):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f'{name} must be None or an int >= 1, got {value!r}')
        if not isinstance(self.seed, int):
            raise ValueError(f'seed must be an int, got {self.seed!r}')


def _shipped_structure(name: str, default):
    """Return the structure of the shipped ``name`` adapter (``default`` if not shipped)."""
    if name not in shipped_adapter_names():
        return default
    return load_adapter(name).config


def recorded_fit_config(adapter: ImpedanceAdapter) -> ImpedanceFitConfig:
    """Return the fit settings an impedance adapter's metadata records (defaults if absent).

    Settings this version does not know are ignored.
    """
    recorded = adapter.metadata.get('fit', {})
    known = {f.name for f in fields(ImpedanceFitConfig)}
    return ImpedanceFitConfig(**{k: v for k, v in recorded.items() if k in known})


def _shipped_impedance_fit() -> ImpedanceFitConfig:
    """Return the fit settings the shipped impedance file records (defaults if absent)."""
    if 'impedance' not in shipped_adapter_names():
        return ImpedanceFitConfig()
    return recorded_fit_config(load_adapter('impedance'))


def recipe_fitter(recipe: ImpedanceAdapter, budget: RefitBudget = RefitBudget()) -> Fitter:
    """Return a fitter that refits the structure and fit settings of an impedance file.

    Cross-validates a recipe other than the shipped one (``adapter eval
    --cross-validate --refit NAME=PATH``): each fold fits ``recipe.config`` with
    :func:`recorded_fit_config` on its training episodes; the file's parameters are
    not used.
    """
    structure = recipe.config
    fit = replace(recorded_fit_config(recipe), **(
        {'max_iterations': budget.max_iterations} if budget.max_iterations else {}))

    def impedance(train: Sequence[RecordedEpisode], cache: MutableMapping[str, object]):
        return fit_impedance(train, structure, fit)

    return impedance


def blend_fitter(official: JointVelocityAdapter, fitted: Fitter,
                 config: BlendConfig = BlendConfig()) -> Fitter:
    """Return a fitter that blends each fold's ``fitted`` refit with ``official``.

    ``fitted`` is typically ``refit_fitters(['impedance'])['impedance']``, which shares
    its fold's fit through the fold cache (an ``impedance`` refit in the same run is
    fit once per fold).
    """
    def blend(train: Sequence[RecordedEpisode], cache: MutableMapping[str, object]):
        return BlendAdapter(fitted(train, cache), official, config)

    return blend


def history_fitter(fitted: Fitter,
                   candidates: Sequence[HistoryConfig] = HISTORY_CANDIDATES) -> Fitter:
    """Return a fitter that chooses the history settings of each fold's ``fitted`` refit.

    ``fitted`` is typically ``refit_fitters(['impedance'])['impedance']`` (its fold fit
    shared through the fold cache); the settings are chosen by
    :func:`~ctrl_world_ros.robot.adapters.impedance_fit.select_history` on the fold's
    training episodes only.
    """
    def history(train: Sequence[RecordedEpisode], cache: MutableMapping[str, object]):
        adapter = fitted(train, cache)
        if not isinstance(adapter, ImpedanceAdapter):
            raise ValueError(f'history settings need an impedance adapter, got '
                             f'{type(adapter).__name__}')
        return select_history(adapter, train, candidates)

    return history


def refit_fitters(names: Sequence[str], budget: RefitBudget = RefitBudget()
                  ) -> Dict[str, Fitter]:
    """Fitters that refit each named kind with the recipe of its shipped file.

    ``impedance`` and ``tracking`` refit the shipped structure (no structure
    selection inside the fold; ``impedance`` with the fit settings its file records,
    regularisation weights included; the fit is cached in the fold cache as
    ``impedance``); ``mlp`` trains a residual network on the fold's
    tracking refit (shared through the fold cache).

    Raises:
        ValueError: a name that cannot be refit.

    """
    unknown = [n for n in names if n not in RefitBudget.REFIT_NAMES]
    if unknown:
        raise ValueError(f'cannot refit {unknown}; refit kinds: {RefitBudget.REFIT_NAMES}')
    fitters: Dict[str, Fitter] = {}
    if 'impedance' in names:
        impedance_structure = _shipped_structure('impedance', ImpedanceConfig())
        impedance_fit = replace(_shipped_impedance_fit(), **(
            {'max_iterations': budget.max_iterations} if budget.max_iterations else {}))

        def impedance(train: Sequence[RecordedEpisode], cache: MutableMapping[str, object]):
            if 'impedance' not in cache:  # shared with a blend of the same fold
                cache['impedance'] = fit_impedance(train, impedance_structure, impedance_fit)
            return cache['impedance']

        fitters['impedance'] = impedance
    if 'tracking' in names or 'mlp' in names:
        tracking_structure = _shipped_structure('tracking', TrackingConfig())
        tracking_fit = TrackingFitConfig(
            max_iterations=budget.max_iterations or TrackingFitConfig.max_iterations)

        def tracking(train: Sequence[RecordedEpisode], cache: MutableMapping[str, object]):
            if 'tracking' not in cache:
                cache['tracking'] = fit_tracking_structure(train, tracking_structure,
                                                           tracking_fit)
            return cache['tracking']

        if 'tracking' in names:
            fitters['tracking'] = tracking
    if 'mlp' in names:
        train_config = MLPTrainConfig(epochs=budget.epochs or MLPTrainConfig.epochs,
                                      seed=budget.seed, holdout_fraction=0.0, progress=False)

        def mlp(train: Sequence[RecordedEpisode], cache: MutableMapping[str, object]):
            return train_mlp(train, MLPConfig(), train_config, tracking(train, cache))

        fitters['mlp'] = mlp
    return {name: fitters[name] for name in names}
