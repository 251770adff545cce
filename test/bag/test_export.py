"""Side-by-side mp4 and PNG contact sheet of an episode's camera views."""

import cv2
import numpy as np
import pytest

from ctrl_world_ros.bag import BagError, EpisodeReader, EpisodeWriter
from ctrl_world_ros.bag import topics as T
from ctrl_world_ros.bag.export import (
    aligned_views, estimate_fps, export_contact_sheet, export_episode_video, side_by_side)

COLOURS = ((200, 30, 30), (30, 200, 30), (30, 30, 200))  # one flat colour per view


def _flat_episode(path, kit, steps=20, sizes=((48, 64), (48, 64), (48, 64)), every=(1, 1, 1)):
    """Write an episode whose views are flat colours (brightness rising with the step)."""
    with EpisodeWriter(path, {'model_name': 'tiny'}) as writer:
        for topic in T.IMAGE_TOPICS:
            writer.register_topic(topic, T.IMAGE_TYPE, 'sensor_data')
        for step in range(steps):
            t_ns = kit.START_NS + step * kit.STEP_NS
            for view, topic in enumerate(T.IMAGE_TOPICS):
                if step % every[view]:
                    continue
                height, width = sizes[view]
                colour = np.array(COLOURS[view]) * (0.5 + 0.5 * step / steps)
                rgb = np.broadcast_to(colour.astype(np.uint8), (height, width, 3))
                writer.write(topic, kit.image_dict(t_ns, np.ascontiguousarray(rgb)), t_ns)
    return path


def _read_video(path):
    capture = cv2.VideoCapture(str(path))
    assert capture.isOpened()
    meta = (int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)), capture.get(cv2.CAP_PROP_FPS))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    capture.release()
    return meta, frames


def test_video_has_one_frame_per_step_with_the_views_side_by_side(tmp_path, kit):
    bag = _flat_episode(tmp_path / 'e.mcap', kit, steps=20)
    export = export_episode_video(bag, tmp_path / 'e.mp4')
    assert (export.frame_count, export.width, export.height) == (20, 192, 48)
    assert export.fps == pytest.approx(15.0, abs=1e-3)  # from the 15 Hz log times
    (count, width, height, fps), frames = _read_video(export.path)
    assert (count, width, height) == (20, 192, 48) and len(frames) == 20
    assert fps == pytest.approx(15.0, abs=0.01)
    last = frames[-1].astype(float)
    for view, colour in enumerate(COLOURS):
        region = last[8:40, view * 64 + 8:view * 64 + 56].reshape(-1, 3).mean(axis=0)
        expected = np.array(colour) * (0.5 + 0.5 * 19 / 20)
        assert np.abs(region - expected).max() < 12  # mp4v is lossy; colours stay put


def test_video_fps_can_be_given_and_views_are_scaled_to_the_first_height(tmp_path, kit):
    sizes = ((48, 64), (24, 40), (96, 96))
    bag = _flat_episode(tmp_path / 'e.mcap', kit, steps=6, sizes=sizes)
    export = export_episode_video(bag, tmp_path / 'e.mp4', fps=10)
    assert (export.width, export.height, export.fps) == (64 + 80 + 48, 48, 10.0)
    (count, width, height, fps), _ = _read_video(export.path)
    assert (count, width, height) == (6, 192, 48) and fps == pytest.approx(10.0)
    order = (T.WRIST_IMAGE, T.EXTERIOR_1_IMAGE)
    two = export_episode_video(bag, tmp_path / 'two.mp4', topics=order)
    assert (two.width, two.height, two.topics) == (96 + 128, 96, order)


def test_slower_views_are_held_at_their_latest_frame(tmp_path, kit):
    bag = _flat_episode(tmp_path / 'e.mcap', kit, steps=9, every=(1, 3, 2))
    with EpisodeReader(bag) as reader:
        views, times = aligned_views(reader, T.IMAGE_TOPICS)
        second = reader.images(T.EXTERIOR_2_IMAGE).frames
        wrist = reader.images(T.WRIST_IMAGE).frames
    assert [len(v) for v in views] == [9, 9, 9] and len(times) == 9
    for step in range(9):
        assert np.array_equal(views[1][step], second[step // 3])
        assert np.array_equal(views[2][step], wrist[step // 2])


def test_contact_sheet_grid_and_pixels(tmp_path, kit):
    written = kit.write_episode(tmp_path / 'e.mcap', steps=30)
    sheet = export_contact_sheet(written.path, tmp_path / 'sheet.png', every=7, label=False)
    assert sheet.frame_indices == (0, 7, 14, 21, 28)
    assert (sheet.rows, sheet.columns, sheet.width, sheet.height) == (5, 3, 3 * 40, 5 * 24)
    image = cv2.cvtColor(cv2.imread(str(sheet.path)), cv2.COLOR_BGR2RGB)
    assert image.shape == (5 * 24, 3 * 40, 3)
    for row, step in enumerate(sheet.frame_indices):  # PNG is lossless
        expected = side_by_side([kit.frame(step, view) for view in range(3)])
        assert np.array_equal(image[row * 24:(row + 1) * 24], expected)
    labelled = export_contact_sheet(written.path, tmp_path / 'labelled.png', every=15)
    assert (labelled.rows, labelled.height, labelled.width) == (2, 48, 120)
    assert cv2.imread(str(labelled.path)).shape == (48, 120, 3)


def test_export_errors(tmp_path, kit):
    written = kit.write_episode(tmp_path / 'e.mcap', steps=3)
    with EpisodeWriter(tmp_path / 'empty.mcap', {'model_name': 'tiny'}) as writer:
        writer.register_topic(T.WRIST_IMAGE, T.IMAGE_TYPE)
    with pytest.raises(BagError, match="'/wrist/image' has no images"):
        export_episode_video(tmp_path / 'empty.mcap', tmp_path / 'x.mp4', topics=(T.WRIST_IMAGE,))
    with pytest.raises(BagError, match='carries sensor_msgs/msg/CameraInfo'):
        export_episode_video(written.path, tmp_path / 'x.mp4', topics=(T.WRIST_CAMERA_INFO,))
    with pytest.raises(ValueError, match='every'):
        export_contact_sheet(written.path, tmp_path / 'x.png', every=0)
    with pytest.raises(FileNotFoundError):
        export_contact_sheet(tmp_path / 'missing.mcap', tmp_path / 'x.png')
    assert estimate_fps(np.array([5])) == 15.0
    assert estimate_fps(np.arange(4) * 100_000_000) == 10.0
