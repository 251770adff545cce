"""Colour segmentation of the scene's colours and connected components."""

import colorsys

import cv2
import numpy as np
import pytest

from ctrl_world_ros.policies.segmentation import (
    color_mask, find_blobs, SegmentationConfig, to_hsv)
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS, COLORS, NOVEL_BLOCK_COLORS


def test_color_mask_classifies_shaded_and_blurred_colours():
    names = list(BLOCK_COLORS) + ['orange', 'purple', 'white'] + list(NOVEL_BLOCK_COLORS)
    table = np.array([0.62, 0.50, 0.38])
    patch = 12
    image = np.tile((table * 255).astype(np.uint8), (patch, patch * len(names), 1))
    for index, name in enumerate(names):
        shade = 0.65 if index % 2 else 1.0
        rgb = np.clip(np.array(COLORS[name][:3]) * shade, 0, 1)
        image[:, index * patch:(index + 1) * patch] = (rgb * 255).astype(np.uint8)
    # Blur as a world model would, then shrink like the 64x96 views.
    blurred = cv2.GaussianBlur(image, (5, 5), 1.5)
    small = cv2.resize(blurred, None, fx=1 / 3, fy=1 / 3, interpolation=cv2.INTER_AREA)
    for picture, scale in ((image, 1), (blurred, 1), (small, 3)):
        hsv = to_hsv(picture)
        for index, name in enumerate(names):
            mask = color_mask(hsv, name)
            centre = int((index + 0.5) * patch / scale)
            assert mask[int(patch / 2 / scale), centre], (name, scale)
            others = np.concatenate([mask[:, :int(index * patch / scale)],
                                     mask[:, int((index + 1) * patch / scale):]], axis=1)
            assert others.mean() < 0.1, (name, scale)
    plain = to_hsv(np.tile((table * 255).astype(np.uint8), (4, 4, 1)))
    assert not any(color_mask(plain, name).any() for name in names)
    with pytest.raises(ValueError, match='unknown colour'):
        color_mask(plain, 'pink')


def test_novel_colours_take_no_pixels_of_the_base_colours():
    """A hue sweep: each base colour's mask is what it was without the novel colours."""
    hue = np.arange(0.0, 360.0, 0.25, dtype=np.float32)
    hsv = np.stack([hue, np.full_like(hue, 0.8), np.full_like(hue, 0.8)], axis=-1)[None]
    base = [name for name in COLORS if name not in NOVEL_BLOCK_COLORS
            and colorsys.rgb_to_hsv(*COLORS[name][:3])[1] > 0.3]
    hues = np.array([360.0 * colorsys.rgb_to_hsv(*COLORS[name][:3])[0] for name in base])
    distance = np.abs(hue[:, None] - hues)
    distance = np.minimum(distance, 360.0 - distance)
    config = SegmentationConfig()
    for index, name in enumerate(base):
        expected = (np.argmin(distance, axis=-1) == index) & (
            distance[:, index] <= config.max_hue_distance)
        np.testing.assert_array_equal(color_mask(hsv, name)[0], expected, err_msg=name)
    for name in NOVEL_BLOCK_COLORS:
        novel = color_mask(hsv, name)[0]
        assert novel.sum() > 100
        assert not any((novel & color_mask(hsv, other)[0]).any() for other in base)


def test_find_blobs_largest_first():
    mask = np.zeros((20, 30), dtype=bool)
    mask[2:4, 2:4] = True
    mask[10:16, 10:20] = True
    blobs = find_blobs(mask, min_area=2)
    assert [b.area for b in blobs] == [60, 4]
    assert blobs[0].centroid == pytest.approx((14.5, 12.5))
    assert find_blobs(mask, min_area=5)[0].area == 60


@pytest.mark.parametrize('kwargs, message', [
    ({'min_saturation': 1.5}, 'min_saturation'),
    ({'max_hue_distance': 0.0}, 'max_hue_distance'),
    ({'min_blob_pixels': 0}, 'min_blob_pixels'),
])
def test_segmentation_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SegmentationConfig(**kwargs)
