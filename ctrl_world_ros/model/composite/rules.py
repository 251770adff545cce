"""Where the robot's geometry decides a pixel's candidate, not the network.

With ``CompositeConfig.geometry_rules`` each pixel of the change gate whose source the
robot knows takes that candidate alone (:func:`forced_candidates`); the network's
mixture decides the rest (above all the carry region of a fixed camera: whether an
object moves with the hand there is what is sampled). Measured cause
(``docs/results.md``): the network, trained on real consecutive frames where the current
frame is almost always right, copies the current frame around the moving arm, so an
imagined arm leaves copies of itself behind.

Fixed cameras, per future frame:

* the arm's pixels (FK render at the future pose) are the ``arm`` candidate where a frame
  shows that link, else ``generated`` (the hand's: see below);
* the pixels the arm leaves (its current render, dilated, outside the future render and
  the carry region) are the background ``memory``;
* the hand's pixels are the network's while the gripper is open; while it is closed now
  and then, the hand and the carry region (below the fingers) are the ``carried``
  candidate: the hand and what it holds move together, and what they leave (the current
  carry region too) is memory. A grasp that missed carries a patch of table (the same
  colour as the table it leaves); the release is the network's again.

A camera on the flange moves as a whole: the network decides its pixels.

Plain numpy + OpenCV.
"""

from typing import Optional, Sequence

import cv2
import numpy as np

NETWORK = -1
"""Forced-candidate value of a pixel the network decides."""

GRIPPER_CLOSED = 0.25
"""Gripper position (0 open .. 1 closed) from which the gripper counts as closed."""


def _dilate(mask: np.ndarray, pixels: int) -> np.ndarray:
    if pixels <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * pixels + 1, 2 * pixels + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def forced_candidates(geometry, arm_valid: np.ndarray, memory_offered: np.ndarray,
                      candidates: Sequence[str], dilation: int, gripper_current: float,
                      gripper_future: np.ndarray, carry_rule: bool = True,
                      hand_link: Optional[int] = None) -> np.ndarray:
    """Return [F, V, H, W] int8: the candidate index each pixel takes, or :data:`NETWORK`.

    Args:
        geometry: the chunk's :class:`~.geometry.ChunkGeometry` (calibrated).
        arm_valid: [F, V, H, W] where the ``arm`` candidate shows the link.
        memory_offered: [V, H, W] bool where the memory candidate is offered.
        candidates: the model's candidate names in logit order.
        dilation: the change gate's dilation, pixels.
        gripper_current: gripper now, 0 open .. 1 closed.
        gripper_future: [F] gripper at the future frames.
        carry_rule: while the gripper is closed (now and then) a fixed camera's carry
            region is the ``carried`` candidate, and what the hand leaves is memory.
        hand_link: the hand's link index (``ChunkGeometry.future_link``); its pixels are
            the network's while the gripper is open and ``carried`` while it is closed
            (the hand and what it holds move together), not the arm candidate, which
            would show the first frame's empty hand over a held object.

    """
    index = {name: i for i, name in enumerate(candidates)}
    frames, views = geometry.change.shape[:2]
    gripper_future = np.asarray(gripper_future, np.float64)
    carrying = carry_rule and gripper_current >= GRIPPER_CLOSED
    forced = np.full(geometry.change.shape, NETWORK, np.int8)
    on_flange = geometry.on_flange or (False,) * views
    for view in range(views):
        if on_flange[view]:
            continue  # a flange camera's whole view moves: the network decides
        leaving = _dilate(geometry.arm_current[view] > 0.5, dilation)
        for f in range(frames):
            arm = geometry.arm_future[f, view] > 0.5
            carry = geometry.carry_future[f, view]
            hand = (geometry.future_link[f, view] == hand_link if hand_link is not None
                    and geometry.future_link is not None else np.zeros_like(arm))
            holding = carrying and gripper_future[f] >= GRIPPER_CLOSED
            if 'arm' in index:
                body = arm & ~hand
                forced[f, view][body & (arm_valid[f, view] > 0.5)] = index['arm']
                forced[f, view][body & (arm_valid[f, view] <= 0.5)] = index['generated']
            left = leaving
            if holding:  # the hand and what it holds move together
                forced[f, view][carry | hand] = index['carried']
                left = leaving | geometry.occupied[view]
            vacated = left & ~_dilate(arm, dilation) & ~carry & memory_offered[view]
            forced[f, view][vacated] = index['memory']
    forced[geometry.change <= 0.5] = NETWORK  # outside the gate: the static candidate anyway
    return forced
