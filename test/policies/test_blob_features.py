"""Colour-blob features: segmentation, layout, resolution invariance on simulator images."""

import numpy as np
import pytest

from ctrl_world_ros.policies.blob_features import (
    blob_feature_series, blob_features, FEATURE_COLORS, feature_count, label_colors,
    PLANE_SCALE)
from ctrl_world_ros.policies.segmentation import color_mask, to_hsv
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.vocabulary import BLOCK_COLORS, COLORS, NOVEL_BLOCK_COLORS

VIEWS = ('exterior_1', 'exterior_2', 'wrist')
TABLE = (196, 160, 120)


def _rgb(color):
    return tuple(int(round(255 * c)) for c in COLORS[color][:3])


def _scene(height=96, width=160):
    """Return a table-coloured image with a red square, two white squares and a blue bar."""
    image = np.zeros((height, width, 3), np.uint8)
    image[:] = TABLE
    sy, sx = height / 96, width / 160
    image[int(10 * sy):int(20 * sy), int(40 * sx):int(50 * sx)] = _rgb('red')
    image[int(50 * sy):int(70 * sy), int(100 * sx):int(120 * sx)] = _rgb('white')
    image[int(80 * sy):int(86 * sy), int(10 * sx):int(16 * sx)] = _rgb('white')
    image[int(60 * sy):int(62 * sy), int(20 * sx):int(60 * sx)] = _rgb('blue')
    return image


def test_every_block_and_marker_colour_has_a_slot():
    for color in BLOCK_COLORS + NOVEL_BLOCK_COLORS + ('white', 'purple', 'orange'):
        assert color in FEATURE_COLORS
    assert feature_count(VIEWS, FEATURE_COLORS, 2) == 3 * len(FEATURE_COLORS) * 2 * 6
    assert feature_count(VIEWS, FEATURE_COLORS, 2, calibrated=True) == \
        3 * len(FEATURE_COLORS) * 2 * 8


def test_labels_agree_with_the_perception_colour_masks():
    rng = np.random.default_rng(0)
    image = _scene()
    # random colours too: every hue, saturation and value level
    image[::3] = rng.integers(0, 256, image[::3].shape, dtype=np.uint8)
    for colour in COLORS:
        image[90:, 5 * list(COLORS).index(colour):5 * list(COLORS).index(colour) + 5] = \
            _rgb(colour)
    labels = label_colors(image)
    hsv = to_hsv(image)
    for number, colour in enumerate(FEATURE_COLORS, start=1):
        expected = color_mask(hsv, colour)
        assert expected.any()
        np.testing.assert_array_equal(labels == number, expected, err_msg=colour)
    assert label_colors(np.stack([image, image])).shape == (2, 96, 160)


def test_layout_centroid_size_presence_and_the_largest_blobs_first():
    features = blob_features({'wrist': _scene()}, ['wrist'], ('red', 'white', 'green'),
                             blobs=2).reshape(3, 2, 6)
    red, white, green = features
    # red square: pixels 40..49 x 10..19 -> centroid (45, 15) -> (u, v) of the pixel centres
    np.testing.assert_allclose(red[0, :4], [2 * 45 / 160 - 1, 2 * 15 / 96 - 1,
                                            np.sqrt(100 / (96 * 160)), 1.0], atol=1e-5)
    np.testing.assert_allclose(red[0, 4:], [1.0, 0.0], atol=1e-5)  # axis-aligned square
    np.testing.assert_array_equal(red[1], 0.0)  # no second red blob
    assert white[0, 3] == white[1, 3] == 1.0
    assert white[0, 2] > white[1, 2]  # the 20x20 square before the 6x6 one
    assert white[0, 0] > 0 and white[1, 0] < 0
    np.testing.assert_array_equal(green, 0.0)


def test_features_do_not_depend_on_the_image_resolution_synthetic():
    small = blob_features({'wrist': _scene(96, 160)}, ['wrist'], blobs=2)
    large = blob_features({'wrist': _scene(192, 320)}, ['wrist'], blobs=2)
    np.testing.assert_allclose(small, large, atol=0.02)


def test_features_do_not_depend_on_the_simulator_resolution():
    features = {}
    for height, width in ((96, 160), (192, 320)):
        with DroidSimEnv(DroidSimConfig(image_height=height, image_width=width)) as env:
            observation = env.reset(task='pick_place', seed=3)
            images = {view: np.asarray(observation.images[view]) for view in VIEWS}
        features[height] = blob_features(images, VIEWS, blobs=2).reshape(3, -1, 2, 6)
    small, large = features[96], features[192]
    present = small[..., 3] > 0
    np.testing.assert_array_equal(present, large[..., 3] > 0)
    assert present[:, :len(BLOCK_COLORS)].sum() >= 6  # the three blocks in most views
    np.testing.assert_allclose(small[present][:, :4], large[present][:, :4], atol=0.02)
    # the orientation of a few-pixel blob is coarse: most agree
    agree = np.abs(small[present][:, 4:] - large[present][:, 4:]).max(1) < 0.3
    assert agree.mean() >= 0.6
    np.testing.assert_array_equal(large[~present], 0.0)


def test_series_equals_frame_by_frame_and_refuses_bad_input():
    frames = np.stack([_scene(), _scene()[::-1].copy()])
    series = blob_feature_series({'wrist': frames, 'exterior_1': frames[::-1]},
                                 ['wrist', 'exterior_1'], blobs=2)
    assert series.shape == (2, feature_count(['wrist', 'exterior_1'], FEATURE_COLORS, 2))
    assert series.dtype == np.float32
    for step in range(2):
        np.testing.assert_array_equal(series[step], blob_features(
            {'wrist': frames[step], 'exterior_1': frames[1 - step]}, ['wrist', 'exterior_1'],
            blobs=2))
    with pytest.raises(ValueError, match='missing'):
        blob_features({'wrist': frames[0]}, ['exterior_1'])
    with pytest.raises(ValueError, match='colors'):
        blob_features({'wrist': frames[0]}, ['wrist'], ('magenta',))
    with pytest.raises(ValueError, match='same number'):
        blob_feature_series({'wrist': frames, 'exterior_1': frames[:1]},
                            ['wrist', 'exterior_1'])
    with pytest.raises(ValueError, match='blobs'):
        blob_features({'wrist': frames[0]}, ['wrist'], blobs=0)


def test_calibrated_features_place_the_blocks_on_the_table():
    with DroidSimEnv(DroidSimConfig(image_height=96, image_width=160)) as env:
        observation = env.reset(task='pick_place', seed=0)
        images = {view: np.asarray(observation.images[view]) for view in VIEWS}
        calibrations = env.calibration()
        state = env.state()
        target = env.episode.target
    features = blob_features(images, VIEWS, blobs=2, calibrations=calibrations)
    assert features.shape == (feature_count(VIEWS, FEATURE_COLORS, 2, calibrated=True),)
    features = features.reshape(3, len(FEATURE_COLORS), 2, 8)
    plain = blob_features(images, VIEWS, blobs=2).reshape(3, len(FEATURE_COLORS), 2, 6)
    np.testing.assert_array_equal(features[..., :4], plain[..., :4])
    np.testing.assert_array_equal(features[2, ..., :6], plain[2])  # the wrist: in the image
    color = FEATURE_COLORS.index(target.split('_')[0])
    for view in (0, 1):  # both exterior views put the target where it is, within 2 cm
        assert features[view, color, 0, 3] == 1.0
        np.testing.assert_allclose(features[view, color, 0, 6:] * PLANE_SCALE,
                                   state.objects[target][:2], atol=0.02)
    np.testing.assert_array_equal(features[2, ..., 6:], 0.0)  # no wrist calibration
    np.testing.assert_array_equal(features[..., 4:][features[..., 3] == 0], 0.0)
    # the calibration may be at another image size: the same points
    resized = {view: c.resized(320, 192) for view, c in calibrations.items()}
    np.testing.assert_allclose(blob_features(images, VIEWS, blobs=2, calibrations=resized),
                               features.ravel(), atol=1e-5)
