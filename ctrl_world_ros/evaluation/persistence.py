"""Block persistence of predicted video: whether the simulator's blocks stay in the picture.

PSNR rewards a blurred scene over a sharp one in the wrong place; a policy loop needs the
objects themselves. At the last frame of every chunk, each block colour segmented in the
ground truth of a view (the largest blob of that colour, the image judge's colour
thresholds) counts as kept when the prediction has a blob of that colour within
``radius_fraction`` of the view's width of it. ``recall`` is kept / seen over all clips,
views and chunks, ``per_chunk`` the same per chunk; ``precision`` is the share of the
predicted blocks that the ground truth has there too (low: blocks that appear from
nowhere). Meant for simulator episodes (its block colours); on other scenes any object
of those colours counts.
"""

from dataclasses import dataclass
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from ctrl_world_ros.policies.segmentation import (
    color_mask, find_blobs, SegmentationConfig, to_hsv)
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS, NOVEL_BLOCK_COLORS

PERSISTENCE_COLORS = BLOCK_COLORS + NOVEL_BLOCK_COLORS


@dataclass(frozen=True)
class PersistenceConfig:
    """How blocks are found and matched.

    Attributes:
        colors: block colours to look for (keys of the simulator's COLORS).
        radius_fraction: largest distance of a kept block from its true place, as a
            fraction of the view's width.
        segmentation: the colour thresholds.

    """

    colors: Tuple[str, ...] = PERSISTENCE_COLORS
    radius_fraction: float = 0.08
    segmentation: SegmentationConfig = SegmentationConfig()

    def __post_init__(self) -> None:
        """Validate the settings."""
        if not self.colors:
            raise ValueError('colors must name at least one colour')
        if not 0.0 < self.radius_fraction <= 1.0:
            raise ValueError(f'radius_fraction must be in (0, 1], got {self.radius_fraction!r}')


def block_centroids(image: np.ndarray, config: PersistenceConfig = PersistenceConfig()
                    ) -> Dict[str, Optional[Tuple[float, float]]]:
    """Return the (u, v) pixel centroid of each colour's largest blob in ``image`` [H, W, 3].

    A colour without a blob of the segmentation's minimum area maps to None.
    """
    hsv = to_hsv(image)
    min_area = config.segmentation.min_area(*image.shape[:2])
    centroids = {}
    for color in config.colors:
        blobs = find_blobs(color_mask(hsv, color, config.segmentation), min_area)
        centroids[color] = blobs[0].centroid if blobs else None
    return centroids


def _near(a: Tuple[float, float], b: Tuple[float, float], radius: float) -> bool:
    return float(np.hypot(a[0] - b[0], a[1] - b[1])) <= radius


def block_persistence(predicted: np.ndarray, truth: Sequence[np.ndarray], segment_frames: int,
                      config: PersistenceConfig = PersistenceConfig()) -> Dict:
    """Score one method's predictions (see module doc).

    Args:
        predicted: [N, T, V, H, W, 3] uint8 predicted frames.
        truth: per clip [T, V', H, W, 3] uint8 recorded frames (V' >= V: a single-view
            model is scored on its views).
        segment_frames: frames per chunk; the last frame of each is scored.
        config: colours and matching radius.

    Returns:
        ``{"recall": .., "precision": .., "per_chunk": [recall per chunk], "seen": n}``;
        a rate is None when there was nothing to count.

    """
    frames, views, width = predicted.shape[1], predicted.shape[2], predicted.shape[4]
    if segment_frames < 1 or frames % segment_frames:
        raise ValueError(f'{frames} frames do not split into chunks of {segment_frames}')
    radius = config.radius_fraction * width
    chunks = frames // segment_frames
    seen, kept, guessed, right = np.zeros(chunks), np.zeros(chunks), 0, 0
    for clip_prediction, clip_truth in zip(predicted, truth):
        for chunk in range(chunks):
            t = (chunk + 1) * segment_frames - 1
            for view in range(views):
                real = block_centroids(clip_truth[t, view], config)
                guess = block_centroids(clip_prediction[t, view], config)
                for color in config.colors:
                    hit = (real[color] is not None and guess[color] is not None
                           and _near(real[color], guess[color], radius))
                    seen[chunk] += real[color] is not None
                    kept[chunk] += hit
                    guessed += guess[color] is not None
                    right += hit
    return {'recall': _rate(kept.sum(), seen.sum()), 'precision': _rate(right, guessed),
            'per_chunk': [_rate(k, s) for k, s in zip(kept, seen)], 'seen': int(seen.sum())}


def persistence_table(predictions: Mapping[str, np.ndarray], truth: Sequence[np.ndarray],
                      segment_frames: int, config: PersistenceConfig = PersistenceConfig(),
                      skip: Sequence[str] = ()) -> Dict[str, Dict]:
    """Return :func:`block_persistence` of every method of ``predictions`` not in ``skip``."""
    return {name: block_persistence(predicted, truth, segment_frames, config)
            for name, predicted in predictions.items() if name not in skip}


def _rate(numerator: float, denominator: float) -> Optional[float]:
    return float(numerator / denominator) if denominator else None
