"""Reports of the quality evaluation: a markdown table and a PNG strip of frames."""

from pathlib import Path
from typing import Dict, Sequence

import cv2
import numpy as np

from ctrl_world_ros.evaluation.quality import Clip, METRICS, VIEW_NAMES

_HEADERS = {'psnr': 'PSNR', 'ssim': 'SSIM', 'psnr_moving': 'PSNR moving',
            'ssim_moving': 'SSIM moving'}


def _cell(value) -> str:
    return '-' if value is None else f'{value:.3f}' if abs(value) < 2 else f'{value:.2f}'


def markdown_table(results: Dict, title: str) -> str:
    """Return a markdown table (mean over views, then moving PSNR per view) of ``results``."""
    lines = [f'### {title}', '',
             f'{results["clips"]} clips of {results.get("chunks", "?")} chunks '
             f'({results.get("frames", "?")} predicted frames at 5 Hz per clip).', '',
             '| method | ' + ' | '.join(_HEADERS[m] for m in METRICS) + ' | '
             + ' | '.join(f'PSNR moving {v}' for v in VIEW_NAMES) + ' |',
             '|---' * (1 + len(METRICS) + len(VIEW_NAMES)) + '|']
    for name, table in results['methods'].items():
        cells = [_cell(table['mean'][m]) for m in METRICS]
        cells += [_cell(table[v]['psnr_moving']) for v in VIEW_NAMES]
        lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    lines += ['', 'Unavailable: ' + '; '.join(
        f'{name.upper()} ({why})' for name, why in results['unavailable'].items()) + '.']
    return '\n'.join(lines) + '\n'


def frame_strip(path: Path, clip: Clip, predictions: Dict[str, np.ndarray],
                clip_index: int = 0, every: int = 5, view: int = 0,
                names: Sequence[str] = ()) -> Path:
    """Write a PNG: one row per method (ground truth first), every ``every``-th frame."""
    frames = next(iter(predictions.values())).shape[1]
    picks = list(range(every - 1, frames, every))
    rows = [('ground truth', clip.images[1:frames + 1, view])]
    rows += [(name, predictions[name][clip_index, :, view]) for name in (names or predictions)]
    height, width = clip.images.shape[2:4]
    label_width = 150
    strip = []
    for name, images in rows:
        label = np.full((height, label_width, 3), 255, np.uint8)
        cv2.putText(label, name[:20], (4, height // 2 + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
        strip.append(np.concatenate([label] + [images[i] for i in picks], axis=1))
    image = np.concatenate(strip, axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return path
