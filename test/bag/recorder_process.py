"""A recording process for the signal tests: writes 1-s chunks until it is stopped.

Each step writes the three camera images and a joint state; after every chunk of
``--steps-per-chunk`` steps it calls ``flush_chunk()`` and prints ``flushed <chunks>
<messages>``. With ``--finaliser`` SIGINT / SIGTERM close the file (then the process exits
by the signal's usual path) and the final summary is printed as one JSON line.
"""

import argparse
import json
import signal
import sys

import numpy as np

from ctrl_world_ros.bag import EpisodeWriter, install_signal_finaliser
from ctrl_world_ros.bag import topics as T

STEP_NS = 66_666_667
JOINTS = [f'fr3_joint{i}' for i in range(1, 8)]


def _stamp(t_ns):
    return {'sec': t_ns // 1_000_000_000, 'nanosec': t_ns % 1_000_000_000}


def _record(writer, steps_per_chunk, max_chunks, size):
    height, width = size
    for chunk in range(max_chunks):
        for step_in_chunk in range(steps_per_chunk):
            step = chunk * steps_per_chunk + step_in_chunk
            t_ns = (step + 1) * STEP_NS
            for view, topic in enumerate(T.IMAGE_TOPICS):
                pixels = np.full((height, width, 3), (step + view) % 256, np.uint8)
                writer.write(topic, {
                    'header': {'stamp': _stamp(t_ns), 'frame_id': topic}, 'height': height,
                    'width': width, 'encoding': 'rgb8', 'step': width * 3, 'data': pixels},
                    t_ns)
            writer.write(T.JOINT_STATES, {
                'header': {'stamp': _stamp(t_ns)}, 'name': JOINTS,
                'position': [step * 1e-3] * 7, 'velocity': [1.0] * 7}, t_ns)
        writer.flush_chunk()
        print(f'flushed {chunk + 1} {writer.message_count}', flush=True)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument('path')
    parser.add_argument('--finaliser', action='store_true')
    parser.add_argument('--steps-per-chunk', type=int, default=15)
    parser.add_argument('--max-chunks', type=int, default=3000)
    parser.add_argument('--height', type=int, default=48)
    parser.add_argument('--width', type=int, default=64)
    args = parser.parse_args()
    # Behave like a process started from a terminal: a non-interactive shell starts
    # background jobs (e.g. `bash .ci/run &`) with SIGINT ignored, which children inherit.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    writer = EpisodeWriter(args.path, {'model_name': 'tiny', 'seed': 1, 'instruction': 'wave'},
                           compression='zstd')
    writer.register_topic(T.JOINT_STATES, T.JOINT_STATE_TYPE, 'reliable')
    for topic in T.IMAGE_TOPICS:
        writer.register_topic(topic, T.IMAGE_TYPE, 'sensor_data')
    if args.finaliser:
        install_signal_finaliser(writer)
    try:
        _record(writer, args.steps_per_chunk, args.max_chunks, (args.height, args.width))
    finally:
        if writer.closed:
            summary = writer.close()
            print(json.dumps({'closed': True, 'messages': summary.message_count,
                              'topic_counts': dict(summary.topic_counts),
                              'end_time_ns': summary.end_time_ns}), flush=True)
    writer.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
