"""Image-space work of the compositing model: its candidates' pixels and the network's layout.

The views are stacked along the height for the network (:func:`stack_views`, [V, H, W, 3]
uint8 <-> [3, V*H, W] float in [-1, 1]); the candidates are the current frame warped by a
per-view homography (:func:`warp_views`, :func:`translation`), remapped link by link
(:func:`remap_views`), inpainted where no frame saw (:func:`inpaint_views`), or painted
with a link's colour where no frame showed it (:func:`fill_unseen_links`); a camera on the
flange sees the first frame's static world from its pose (:func:`reference_static_views`).
Plain numpy + OpenCV.
"""

from typing import Optional

import cv2
import numpy as np
import torch

from ctrl_world_ros.model.composite.geometry import ChunkGeometry


def stack_views(images: np.ndarray) -> np.ndarray:
    """[..., V, H, W, 3] uint8 -> [..., 3, V*H, W] float32 in [-1, 1]."""
    images = np.asarray(images)
    moved = np.moveaxis(images, -1, -4)  # [..., 3, V, H, W]
    shape = moved.shape
    stacked = moved.reshape(shape[:-3] + (shape[-3] * shape[-2], shape[-1]))
    return stacked.astype(np.float32) / 127.5 - 1.0


def stack_masks(masks: np.ndarray) -> np.ndarray:
    """[..., V, H, W] -> [..., 1, V*H, W] float32."""
    masks = np.asarray(masks, dtype=np.float32)
    shape = masks.shape
    return masks.reshape(shape[:-3] + (1, shape[-3] * shape[-2], shape[-1]))


def unstack_views(stacked: torch.Tensor, num_views: int) -> np.ndarray:
    """[..., 3, V*H, W] float in [-1, 1] -> [..., V, H, W, 3] uint8 (rounded)."""
    shape = stacked.shape
    height = shape[-2] // num_views
    views = stacked.reshape(shape[:-2] + (num_views, height, shape[-1]))
    pixels = ((views.clamp(-1.0, 1.0) + 1.0) * 127.5).round().to(torch.uint8)
    return pixels.movedim(-4, -1).cpu().numpy()


def warp_views(images: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """Warp views [V, H, W, 3] uint8 by per-view H [V, 3, 3] (target -> source pixels)."""
    out = np.empty_like(images)
    for view in range(images.shape[0]):
        matrix = homography[view]
        if np.allclose(matrix, np.eye(3), atol=1e-9):
            out[view] = images[view]
            continue
        height, width = images.shape[1:3]
        out[view] = cv2.warpPerspective(images[view], matrix.astype(np.float64), (width, height),
                                        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                        borderMode=cv2.BORDER_REPLICATE)
    return out


def reference_static_views(first: np.ndarray, bare: Optional[np.ndarray], geo: ChunkGeometry,
                           index: int) -> np.ndarray:
    """Return views [V, H, W, 3] uint8: the first frame's static world at future frame ``index``.

    ``first`` [V, H, W, 3] uint8 is the reference frame, ``bare`` the same with its objects
    inpainted away (or None). For the cameras on the flange (the pixels where
    ``geo.reference_static_valid``): the reference warped by the relief's sources where
    ``geo`` has them (the table it hides behind an object from ``bare``), else by the
    table-plane homography; the fixed views are ``first`` as is.
    """
    if geo.reference_static_source is None:
        return warp_views(first, geo.reference_homography[index])
    seen = geo.reference_static_valid[index]
    out = remap_views(first, geo.reference_static_source[index], seen)
    hidden = geo.reference_static_bare[index]
    if bare is not None and hidden.any():
        np.copyto(out, remap_views(bare, geo.reference_static_source[index], seen),
                  where=hidden[..., None])
    return out


def remap_views(images: np.ndarray, source: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Return views [V, H, W, 3] sampled at ``source`` [V, H, W, 2] where ``valid`` [V, H, W]."""
    out = images.copy()
    for view in range(images.shape[0]):
        if valid[view].any():
            moved = cv2.remap(images[view], source[view], None, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
            np.copyto(out[view], moved, where=valid[view][..., None] > 0.5)
    return out


def inpaint_views(images: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Return views [V, H, W, 3] with the pixels not ``seen`` [V, H, W] inpainted (Telea)."""
    out = images.copy()
    for view in range(images.shape[0]):
        hole = ~seen[view]
        if hole.any() and not hole.all():
            out[view] = cv2.inpaint(images[view], hole.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    return out


def fill_unseen_links(first: np.ndarray, geo: ChunkGeometry, arms: np.ndarray,
                      valid: np.ndarray) -> np.ndarray:
    """Paint the arm pixels no frame shows with their link's colour; return the new valid.

    ``first`` [V, H, W, 3] is the reference frame, ``arms`` [F, V, H, W, 3] the arm
    candidate (changed in place), ``valid`` [F, V, H, W] where it is offered. A link's
    colour is its median over the reference pixels that show it (8 at least).
    """
    valid = valid.copy()
    for view in range(first.shape[0]):
        shown = geo.reference_link[view]
        colours = {}
        for f in range(arms.shape[0]):
            missing = (geo.future_link[f, view] >= 0) & (valid[f, view] < 0.5)
            for index in np.unique(geo.future_link[f, view][missing]):
                if index not in colours:
                    pixels = first[view][shown == index]
                    colours[index] = (np.median(pixels, axis=0).astype(np.uint8)
                                      if len(pixels) >= 8 else None)
                if colours[index] is None:
                    continue
                region = missing & (geo.future_link[f, view] == index)
                arms[f, view][region] = colours[index]
                valid[f, view][region] = 1.0
    return valid


def translation(shift: np.ndarray) -> np.ndarray:
    """Return H [V, 3, 3] that samples each view at pixel - shift (content moves by shift)."""
    matrix = np.broadcast_to(np.eye(3), (shift.shape[0], 3, 3)).copy()
    matrix[:, 0, 2] = -shift[:, 0]
    matrix[:, 1, 2] = -shift[:, 1]
    return matrix
