"""Reports of the quality evaluation: markdown tables, a PNG strip of frames, a horizon plot."""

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
    comparison = results.get('comparison')
    if comparison and comparison['vs']:
        lines += ['', f'#### {comparison["reference"]} against each method, paired over clips',
                  '', f'{_HEADERS[comparison["metric"]]}: the reference minus the method, '
                  'mean over clips (and the views both predict), 95 % bootstrap interval, '
                  'clips the reference wins. An interval containing 0 does not separate them.',
                  '', '| method | difference (dB) | 95 % interval | reference wins |',
                  '|---|---|---|---|']
        for name, entry in comparison['vs'].items():
            low, high = entry['ci95']
            lines.append(f'| {name} | {entry["difference"]:+.2f} | [{low:+.2f}, {high:+.2f}] '
                         f'| {entry["wins"]}/{entry["clips"]} |')
    persistence = results.get('block_persistence')
    if persistence:
        lines += ['', '#### Block persistence', '',
                  'Blocks of the recording that the prediction keeps in place at the end of '
                  'each chunk (recall), and predicted blocks that are really there (precision).',
                  '', '| method | recall | precision | recall, last chunk | blocks seen |',
                  '|---|---|---|---|---|']
        for name, entry in persistence.items():
            lines.append(f'| {name} | {_cell(entry["recall"])} | {_cell(entry["precision"])} '
                         f'| {_cell(entry["per_chunk"][-1])} | {entry["seen"]} |')
    return '\n'.join(lines) + '\n'


def horizon_plot(results: Dict, path: Path) -> Path:
    """Draw moving PSNR (and block persistence, if scored) per 1-s chunk (PNG); return path."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot

    persistence = results.get('block_persistence')
    panels = [('horizon', 'PSNR moving region (dB), mean over views', results['horizon'])]
    if persistence:
        panels.append(('persistence', 'blocks kept in place (recall)',
                       {name: entry['per_chunk'] for name, entry in persistence.items()}))
    figure, all_axes = pyplot.subplots(1, len(panels), figsize=(6.0 * len(panels), 4.0),
                                       dpi=120, squeeze=False)
    colours = pyplot.get_cmap('tab10')
    colour_of = {name: colours(index % 10) for index, name in enumerate(results['methods'])}
    for axes, (_, label, curves) in zip(all_axes[0], panels):
        for name, values in curves.items():
            times = np.arange(1, len(values) + 1)  # one chunk per second of the rollout
            values = [np.nan if value is None else value for value in values]
            axes.plot(times, values, marker='o', markersize=3, label=name,
                      color=colour_of.get(name),
                      linestyle='--' if name in ('copy_last', 'vae_reconstruction') else '-')
        axes.set_xlabel('rollout time (s)')
        axes.set_ylabel(label)
        axes.set_title(f'{results["clips"]} clips')
        axes.legend(fontsize=7)
        axes.grid(alpha=0.3)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    pyplot.close(figure)
    return path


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
