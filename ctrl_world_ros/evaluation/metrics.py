"""Image metrics of predicted video: PSNR and SSIM, on whole frames and on moving pixels.

Frames are float tensors in [0, 1], [T, 3, H, W]. The moving region of a clip is every
pixel whose ground truth changes by more than ``MOVING_THRESHOLD`` (any channel) from the
clip's first frame at some time: static background is easy to copy, so the moving
region is where a world model earns its keep.
"""

from typing import Dict, List, Optional

import torch
from torchmetrics.functional.image import structural_similarity_index_measure

MOVING_THRESHOLD = 0.05
"""Change of a ground-truth pixel (fraction of full range) that marks it as moving."""


def moving_mask(truth: torch.Tensor, first: torch.Tensor,
                threshold: float = MOVING_THRESHOLD) -> torch.Tensor:
    """Return the [H, W] bool mask of pixels of ``truth`` [T, 3, H, W] that leave ``first``."""
    change = (truth - first[None]).abs().amax(dim=1)  # [T, H, W]
    return change.amax(dim=0) > threshold


def psnr(mse: torch.Tensor) -> torch.Tensor:
    """Return PSNR in dB of mean squared errors of [0, 1] images."""
    return 10.0 * torch.log10(1.0 / mse.clamp_min(1e-10))


def clip_metrics(predicted: torch.Tensor, truth: torch.Tensor,
                 mask: Optional[torch.Tensor]) -> Dict[str, float]:
    """Return PSNR / SSIM of one clip, on whole frames and on the moving region.

    PSNR is that of the clip's mean squared error (over all its frames, so one exactly
    copied frame cannot dominate a mean of per-frame PSNRs); SSIM is the mean of the SSIM
    map over the frames (and over the moving pixels).

    Args:
        predicted: [T, 3, H, W] in [0, 1].
        truth: [T, 3, H, W] in [0, 1].
        mask: [H, W] moving pixels; None or empty leaves the moving metrics out.

    """
    predicted = predicted.float().clamp(0.0, 1.0)
    truth = truth.float()
    squared = (predicted - truth) ** 2  # [T, 3, H, W]
    _, ssim_map = structural_similarity_index_measure(
        predicted, truth, data_range=1.0, reduction='none', return_full_image=True)
    result = {'psnr': float(psnr(squared.mean())),
              'ssim': float(ssim_map.mean(dim=(1, 2, 3)).mean())}
    if mask is not None and bool(mask.any()):
        result['psnr_moving'] = float(psnr(_masked_mean_per_frame(squared, mask).mean()))
        result['ssim_moving'] = float(_masked_mean_per_frame(ssim_map, mask).mean())
    return result


def _masked_mean_per_frame(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Return the [T] mean of per-pixel ``values`` [T, C, H, W] over the ``mask`` [H, W]."""
    weight = mask.float()[None, None]
    return (values * weight).sum(dim=(1, 2, 3)) / (weight.sum() * values.shape[1])


def segment_psnr_moving(predicted: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor,
                        segment_frames: int) -> List[float]:
    """Return the moving-region PSNR (dB) of each run of ``segment_frames`` frames.

    Args:
        predicted: [T, 3, H, W] in [0, 1].
        truth: [T, 3, H, W] in [0, 1].
        mask: [H, W] moving pixels; must not be empty.
        segment_frames: frames per segment (5 = one 1-s chunk); T must be a multiple.

    """
    frames = truth.shape[0]
    if segment_frames < 1 or frames % segment_frames:
        raise ValueError(f'{frames} frames do not split into segments of {segment_frames}')
    if not bool(mask.any()):
        raise ValueError('the moving mask is empty')
    squared = (predicted.float().clamp(0.0, 1.0) - truth.float()) ** 2
    per_frame = _masked_mean_per_frame(squared, mask)
    segments = per_frame.reshape(frames // segment_frames, segment_frames).mean(dim=1)
    return [float(value) for value in psnr(segments)]
