"""Colour segmentation of the scene's object colours and connected components.

:func:`color_mask` classifies HSV pixels (:func:`to_hsv`) by their nearest scene colour,
tolerant of blur and of small (64 x 96) images; :func:`find_blobs` gives the connected
components of a mask.
"""

import colorsys
from dataclasses import dataclass
from typing import List, Tuple

import cv2
import numpy as np

from ctrl_world_ros.robot.validation import check_range
from ctrl_world_ros.sim.vocabulary import COLORS


@dataclass(frozen=True)
class SegmentationConfig:
    """Colour thresholds (HSV, each in [0, 1]; hue distances in degrees).

    A pixel is of a chromatic colour when its saturation and value are high enough and
    its hue is nearer to that colour's hue than to any other scene colour's, within
    ``max_hue_distance``; white (the bowl) is low saturation and high value.

    Attributes:
        min_saturation: saturation of chromatic pixels (the table has about 0.39).
        orange_min_saturation: saturation of orange pixels (the table's hue is orange's).
        min_value: value of chromatic pixels.
        max_hue_distance: largest hue distance to a colour, degrees.
        white_max_saturation: saturation of white pixels.
        white_min_value: value of white pixels.
        min_blob_fraction: smallest blob, as a fraction of the image area.
        min_blob_pixels: smallest blob in any image, pixels (2: a lone pixel where two
            colours blend, e.g. red next to green looks yellow, is no object).

    """

    min_saturation: float = 0.45
    orange_min_saturation: float = 0.6
    min_value: float = 0.2
    max_hue_distance: float = 22.0
    white_max_saturation: float = 0.16
    white_min_value: float = 0.62
    min_blob_fraction: float = 1.5e-4
    min_blob_pixels: int = 2

    def __post_init__(self) -> None:
        """Validate the thresholds."""
        for name in ('min_saturation', 'orange_min_saturation', 'min_value',
                     'white_max_saturation', 'white_min_value'):
            check_range(name, getattr(self, name), 0.0, 1.0)
        check_range('max_hue_distance', self.max_hue_distance, 1.0, 90.0, ' degrees')
        if not 0.0 <= self.min_blob_fraction < 0.1:
            raise ValueError(f'min_blob_fraction must be in [0, 0.1), got '
                             f'{self.min_blob_fraction!r}')
        if isinstance(self.min_blob_pixels, bool) or not isinstance(
                self.min_blob_pixels, int) or self.min_blob_pixels < 1:
            raise ValueError(f'min_blob_pixels must be an int >= 1, got '
                             f'{self.min_blob_pixels!r}')

    def min_area(self, height: int, width: int) -> int:
        """Smallest blob in an image of height x width, pixels."""
        return max(self.min_blob_pixels, int(round(self.min_blob_fraction * height * width)))


CHROMATIC_COLORS = tuple(name for name in sorted(COLORS)
                         if colorsys.rgb_to_hsv(*COLORS[name][:3])[1] > 0.3)
"""The scene colours told apart by hue (the others, white, by low saturation)."""
_HUES = np.array([360.0 * colorsys.rgb_to_hsv(*COLORS[name][:3])[0] for name in CHROMATIC_COLORS])
"""Hue of each of :data:`CHROMATIC_COLORS`, degrees."""


def to_hsv(image: np.ndarray) -> np.ndarray:
    """HSV float32 [H, W, 3] of an RGB uint8 image: hue in degrees [0, 360), s and v in [0, 1]."""
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
    hsv[..., 0] *= 360.0 / 256.0
    hsv[..., 1:] /= 255.0
    return hsv


def color_mask(hsv: np.ndarray, color: str,
               config: SegmentationConfig = SegmentationConfig()) -> np.ndarray:
    """Bool mask [H, W] of the pixels of ``color`` in an HSV image from :func:`to_hsv`.

    Raises:
        ValueError: ``color`` is not a scene colour.

    """
    if color not in COLORS:
        raise ValueError(f'unknown colour {color!r} (known: {", ".join(sorted(COLORS))})')
    hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    if color not in CHROMATIC_COLORS:
        return (saturation <= config.white_max_saturation) & (value >= config.white_min_value)
    distance = np.abs(hue[..., None] - _HUES)
    distance = np.minimum(distance, 360.0 - distance)
    nearest = np.argmin(distance, axis=-1)
    index = CHROMATIC_COLORS.index(color)
    minimum = config.orange_min_saturation if color == 'orange' else config.min_saturation
    return ((nearest == index) & (distance[..., index] <= config.max_hue_distance)
            & (saturation >= minimum) & (value >= config.min_value))


@dataclass(frozen=True)
class Blob:
    """A connected region of a mask.

    Attributes:
        area: pixels.
        centroid: (u, v) pixels.
        bbox: (u0, v0, width, height) pixels.

    """

    area: int
    centroid: Tuple[float, float]
    bbox: Tuple[int, int, int, int]


def find_blobs(mask: np.ndarray, min_area: int = 1) -> List[Blob]:
    """Return the connected components (8-connected) of a bool mask [H, W], largest first."""
    count, _, stats, centroids = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8)
    blobs = [Blob(int(stats[i, cv2.CC_STAT_AREA]),
                  (float(centroids[i, 0]), float(centroids[i, 1])),
                  tuple(int(x) for x in stats[i, :4]))
             for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] >= min_area]
    return sorted(blobs, key=lambda blob: -blob.area)
