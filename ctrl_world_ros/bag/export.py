"""Export an episode's camera views: a side-by-side mp4 and a PNG contact sheet (OpenCV).

The first topic is the time base: each of its frames is one output frame, and the other
views show their latest image at or before that frame's log time (their first image
before they start). Views are scaled to the first view's height and laid out left to
right in the order given.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from ctrl_world_ros.bag.episode_reader import EpisodeReader, ImageSeries
from ctrl_world_ros.bag.errors import BagError
from ctrl_world_ros.bag.topics import IMAGE_TOPICS

DEFAULT_FPS = 15.0
FOURCC = 'mp4v'


@dataclass(frozen=True)
class VideoExport:
    """A written mp4.

    Attributes:
        path: the mp4 file.
        frame_count: frames written.
        width: frame width in pixels (sum of the scaled views, rounded up to even).
        height: frame height in pixels (the first view's, rounded up to even).
        fps: frames per second.
        topics: the views, left to right.

    """

    path: Path
    frame_count: int
    width: int
    height: int
    fps: float
    topics: Tuple[str, ...]


@dataclass(frozen=True)
class ContactSheet:
    """A written contact sheet: one row per sampled step, one column per view.

    Attributes:
        path: the PNG file.
        rows: sampled steps (frames 0, every, 2 * every, ...).
        columns: views.
        width: image width in pixels.
        height: image height in pixels (rows x the first view's height).
        frame_indices: the sampled frame indices of the first topic.

    """

    path: Path
    rows: int
    columns: int
    width: int
    height: int
    frame_indices: Tuple[int, ...]


def estimate_fps(log_times_ns: np.ndarray, default: float = DEFAULT_FPS) -> float:
    """Return 1 / median frame interval of [N] log times (ns); ``default`` when N < 2."""
    times = np.asarray(log_times_ns, np.int64)
    if times.size < 2:
        return default
    intervals = np.diff(np.sort(times))
    intervals = intervals[intervals > 0]
    if intervals.size == 0:
        return default
    return round(1e9 / float(np.median(intervals)), 3)


def fit_height(frame: np.ndarray, height: int) -> np.ndarray:
    """Scale an [H, W, 3] frame to ``height`` rows, keeping its aspect ratio."""
    if frame.shape[0] == height:
        return frame
    width = max(1, int(round(frame.shape[1] * height / frame.shape[0])))
    return cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)


def side_by_side(views: Sequence[np.ndarray]) -> np.ndarray:
    """Return [H, sum W, 3] uint8: the views scaled to the first one's height, left to right."""
    if not views:
        raise ValueError('side_by_side needs at least one view')
    height = views[0].shape[0]
    return np.concatenate([fit_height(view, height) for view in views], axis=1)


def aligned_views(reader: EpisodeReader,
                  topics: Sequence[str]) -> Tuple[List[np.ndarray], np.ndarray]:
    """Return per topic [N, H_i, W_i, 3] RGB frames aligned to the first topic's N frames.

    Also returns the [N] log times (ns) of the first topic's frames.
    """
    if not topics:
        raise ValueError('at least one image topic is needed')
    series: List[ImageSeries] = [reader.images(topic) for topic in topics]
    for topic, item in zip(topics, series):
        if len(item.frames) == 0:
            raise BagError(f'{reader.path.name}: topic {topic!r} has no images')
    base_times = series[0].log_times_ns
    aligned = [series[0].frames]
    for item in series[1:]:
        index = np.searchsorted(item.log_times_ns, base_times, side='right') - 1
        aligned.append(item.frames[np.clip(index, 0, len(item.frames) - 1)])
    return aligned, base_times


def _even(frame: np.ndarray) -> np.ndarray:
    pad_h, pad_w = frame.shape[0] % 2, frame.shape[1] % 2
    if not pad_h and not pad_w:
        return frame
    return np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)))


def export_episode_video(bag_path: Union[str, Path], out_mp4: Union[str, Path],
                         topics: Sequence[str] = IMAGE_TOPICS,
                         fps: Optional[float] = None) -> VideoExport:
    """Write the views of an episode side by side into an mp4 (OpenCV, 'mp4v').

    Args:
        bag_path: the episode file.
        out_mp4: the mp4 to write (overwritten).
        topics: sensor_msgs/Image topics, left to right; the first sets the frame times.
        fps: frames per second; default: from the first topic's log times (15 if < 2).

    """
    topics = tuple(topics)
    with EpisodeReader(bag_path, require_episode=False) as reader:
        views, times = aligned_views(reader, topics)
    rate = float(fps) if fps is not None else estimate_fps(times)
    if rate <= 0:
        raise ValueError(f'fps must be > 0, got {rate!r}')
    first = _even(side_by_side([view[0] for view in views]))
    height, width = first.shape[:2]
    out_mp4 = Path(out_mp4)
    video = cv2.VideoWriter(str(out_mp4), cv2.VideoWriter_fourcc(*FOURCC), rate,
                            (width, height))
    if not video.isOpened():
        raise BagError(f'OpenCV could not open {out_mp4} for writing ({FOURCC})')
    try:
        for index in range(len(views[0])):
            frame = _even(side_by_side([view[index] for view in views]))
            video.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        video.release()
    return VideoExport(path=out_mp4, frame_count=len(views[0]), width=width, height=height,
                       fps=rate, topics=topics)


def export_contact_sheet(bag_path: Union[str, Path], out_png: Union[str, Path],
                         every: int = 15, topics: Sequence[str] = IMAGE_TOPICS,
                         label: bool = True) -> ContactSheet:
    """Write a PNG grid: rows = every ``every``-th frame, columns = the views.

    Args:
        bag_path: the episode file.
        out_png: the PNG to write (overwritten).
        every: frame stride (15 = one row per second at 15 Hz).
        topics: sensor_msgs/Image topics, left to right; the first sets the frame times.
        label: draw the frame index and time (s, from the first frame) on each row.

    """
    if not isinstance(every, int) or every < 1:
        raise ValueError(f'every must be an int >= 1, got {every!r}')
    topics = tuple(topics)
    with EpisodeReader(bag_path, require_episode=False) as reader:
        views, times = aligned_views(reader, topics)
    indices = tuple(range(0, len(views[0]), every))
    rows = []
    for index in indices:
        row = np.ascontiguousarray(side_by_side([view[index] for view in views]))
        if label:
            seconds = (int(times[index]) - int(times[0])) / 1e9
            cv2.putText(row, f'#{index}  {seconds:.2f} s', (6, 18), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    sheet = np.concatenate(rows, axis=0)
    out_png = Path(out_png)
    if not cv2.imwrite(str(out_png), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise BagError(f'OpenCV could not write {out_png}')
    return ContactSheet(path=out_png, rows=len(indices), columns=len(topics),
                        width=sheet.shape[1], height=sheet.shape[0], frame_indices=indices)
