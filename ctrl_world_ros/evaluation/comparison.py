"""Paired comparison of world models over the same evaluation clips.

Every method of a quality run predicts the same clips, so a difference between two methods
is measured clip by clip: for each clip, the reference's metric minus the other's, averaged
over the views both predict (a single-view model is compared on its one view). The report
gives the mean difference, a 95 % percentile-bootstrap interval over clips (resampled with
replacement, seeded) and how many clips the reference wins. An interval that contains 0
means the clips do not tell the two apart.
"""

from typing import Dict, List, Optional, Sequence

import numpy as np

BOOTSTRAP_RESAMPLES = 10000


def clip_differences(per_clip: Dict, reference: str, other: str,
                     metric: str = 'psnr_moving') -> List[float]:
    """Return per clip: reference minus other, mean over the views both have a value for.

    Clips where no view has both values are left out.
    """
    views = per_clip[reference]
    differences = []
    for index in range(len(next(iter(views.values()))[metric])):
        pairs = [(views[view][metric][index], per_clip[other][view][metric][index])
                 for view in views]
        pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
        if pairs:
            differences.append(float(np.mean([a - b for a, b in pairs])))
    return differences


def bootstrap_interval(values: Sequence[float], resamples: int = BOOTSTRAP_RESAMPLES,
                       seed: int = 0) -> List[float]:
    """Return the 95 % percentile-bootstrap interval [low, high] of the mean of ``values``."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        raise ValueError('no values to resample')
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, values.size, size=(resamples, values.size))
    means = values[picks].mean(axis=1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def paired_comparison(per_clip: Dict, reference: str, metric: str = 'psnr_moving',
                      others: Optional[Sequence[str]] = None, seed: int = 0) -> Dict:
    """Return the reference against every other method of ``per_clip`` (see module doc).

    Returns:
        ``{"reference": .., "metric": .., "vs": {method: {"difference": mean dB,
        "ci95": [low, high], "wins": clips the reference scores higher, "clips": n}}}``.

    """
    if reference not in per_clip:
        raise ValueError(f'reference {reference!r} is not one of {sorted(per_clip)}')
    result = {}
    for other in others if others is not None else per_clip:
        if other == reference:
            continue
        differences = clip_differences(per_clip, reference, other, metric)
        if not differences:
            continue
        result[other] = {'difference': float(np.mean(differences)),
                         'ci95': bootstrap_interval(differences, seed=seed),
                         'wins': int(sum(value > 0 for value in differences)),
                         'clips': len(differences)}
    return {'reference': reference, 'metric': metric, 'vs': result}
