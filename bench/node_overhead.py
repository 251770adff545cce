"""Benchmark: what the world-model node adds to the model's time per chunk, and image latency.

Part 1, node overhead. The node runs in its own process (``default`` model, one torch
thread, recording on); this process sends one 15-step chunk at a time
(``/droid/action_chunk``), subscribes to every output like a recorder (reliable, keep last
1000) and waits for the chunk's last frame. A separate marker process subscribes only to
``/clock``, which the node publishes right after each step's other outputs: the first
arrival of the chunk's last stamp there is when its last frame was published. Per chunk:

* ``e2e``: wall time from publishing the chunk to its last frame published;
* ``engine``: the prediction time the node logs (``predicted in X s``, ``ImaginationEngine
  .step``: adapter, FK, history, sampling, decoding), 10 ms resolution;
* ``overhead = e2e - engine``, split at the log line's stamp into ``before`` (transport,
  the node's 20 ms chunk poll, hand-over to the worker) and ``publish`` (building,
  publishing and recording the 15 steps x 9 messages);
* ``received_overhead``: the same to the last message received by the recorder-like
  Python subscriber (adds its own callback backlog);
* for reference, ``ImaginationEngine.step`` timed directly in this process afterwards.

Target: median overhead < 5 % of the median chunk (engine) time.

Part 2, cross-process image latency: this process publishes three rgb8 views at 15 Hz
(reliable, like the node), stamped with the wall time of publishing, and a separate
subscriber process records ``receipt wall time - header stamp``; at the default model's
view size (64x96) and at the full model's (192x320).

Part 3, with ``--busy-neighbour``: parts 1 and 2 run while a second process keeps one core
busy (a pure-Python spin loop, what a policy client or a recorder beside the node costs
the machine); the node's real-time factor (imagined seconds per wall second, chunk sent
to last frame published) is reported with and without it.

Prints a short report and writes JSON (``--out``). The machine may be shared: timings are
noisy, compare medians. Example::

    python bench/node_overhead.py --chunks 20 --out node_overhead.json
    python bench/node_overhead.py --chunks 10 --busy-neighbour --out node_busy.json
"""

import argparse
import json
import os
from pathlib import Path
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time

from node_driver import (
    Driver, init_context, loopback_env, median, OUTPUTS, percentile, start_node, stop_node)
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image

PREDICTED = re.compile(r'chunk of (\d+) steps \((\w+)\) predicted in ([0-9.]+) s')
LATENCY_TOPICS = ('/bench/exterior_1', '/bench/exterior_2', '/bench/wrist')
TARGET_FRACTION = 0.05


def _velocities(chunk: int) -> np.ndarray:
    phase = 2 * np.pi * (chunk * 15 + np.arange(15)) / 120
    velocities = np.zeros((15, 7))
    velocities[:, 0] = 0.5 * np.sin(phase)
    velocities[:, 3] = 0.3 * np.cos(phase)
    return velocities


def measure_node(args, env, folder: Path) -> dict:
    """Drive the node chunk by chunk; return the per-chunk timings and their summary."""
    parameters = {'model': args.model, 'torch_threads': args.threads,
                  'sampler_preset': args.preset}
    if args.record:
        parameters['record_folder'] = str(folder / 'recordings')
    marker = subprocess.Popen([sys.executable, os.path.abspath(__file__), '--clock-listener'],
                              env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert marker.stdout.readline().strip() == 'ready'
    node = start_node(env, folder / 'node.log', parameters)
    context = init_context(env)
    driver = Driver(context)
    chunks = []
    try:
        driver.wait_for_node(args.timeout)
        driver.reset(args.timeout)
        for chunk in range(args.warmup + args.chunks):
            mark = driver.counts()
            logs = len(driver.log_lines())
            sent = time.time()
            driver.send_chunk(_velocities(chunk), np.full(15, 0.5))
            driver.wait_for_new(mark, 15, args.timeout)
            received = max(driver.arrivals[topic][mark[topic] + 14] for topic in OUTPUTS)
            last_stamp = driver.stamps['/joint_states'][mark['/joint_states'] + 14]
            driver.wait_until(lambda: any(PREDICTED.search(line.msg) for line in
                                          driver.log_lines(logs)), args.timeout,
                              'the prediction log line')
            line = next(line for line in driver.log_lines(logs) if PREDICTED.search(line.msg))
            if chunk >= args.warmup:
                chunks.append({'sent': sent, 'received': received, 'last_stamp': last_stamp,
                               'engine_s': float(PREDICTED.search(line.msg).group(3)),
                               'logged': line.stamp.sec + line.stamp.nanosec * 1e-9})
            if not args.quiet:
                print(f'chunk {chunk + 1}/{args.warmup + args.chunks}: '
                      f'{received - sent:.3f} s to the last message', file=sys.stderr)
    finally:
        driver.close()
        rclpy.try_shutdown(context=context)
        code = stop_node(node)
        out, _ = marker.communicate(input='', timeout=args.timeout)
    if code != 0:
        raise RuntimeError(f'the node exited with {code}; see {folder / "node.log"}')
    published_at = {int(k): v for k, v in json.loads(out.strip().splitlines()[-1]).items()}
    rows = []
    missed = [item for item in chunks if item['last_stamp'] not in published_at]
    if missed:  # the marker's subscription can drop a message on a loaded machine
        print(f'the publish-time marker missed the last message of {len(missed)} of '
              f'{len(chunks)} chunks; they are left out', file=sys.stderr)
    if len(missed) == len(chunks):
        raise RuntimeError('the publish-time marker received the last message of no chunk; '
                           f'see {folder / "node.log"}')
    for item in chunks:
        if item in missed:
            continue
        published = published_at[item['last_stamp']]
        engine, sent, logged = item['engine_s'], item['sent'], item['logged']
        rows.append({
            'e2e_s': published - sent, 'engine_s': engine,
            'overhead_s': published - sent - engine,
            'before_s': logged - engine - sent, 'publish_s': published - logged,
            'received_e2e_s': item['received'] - sent,
            'received_overhead_s': item['received'] - sent - engine})
    keys = ('e2e_s', 'engine_s', 'overhead_s', 'before_s', 'publish_s', 'received_e2e_s',
            'received_overhead_s')
    summary = {key: {'median': median([r[key] for r in rows]),
                     'p90': percentile([r[key] for r in rows], 90)} for key in keys}
    engine = summary['engine_s']['median']
    fraction = summary['overhead_s']['median'] / engine
    return {'chunks': rows, 'summary': summary, 'overhead_fraction': fraction,
            'received_overhead_fraction': summary['received_overhead_s']['median'] / engine,
            'target_fraction': TARGET_FRACTION, 'pass': fraction < TARGET_FRACTION}


def measure_engine_directly(args) -> dict:
    """Time ``ImaginationEngine.step`` in this process with the node's default settings."""
    import torch

    from ctrl_world_ros.ros.node_config import WorldModelNodeConfig
    from ctrl_world_ros.ros.world_model_setup import (
        build_engine, load_initial_observation, load_world_model, robot_description)

    torch.set_num_threads(args.threads)
    config = WorldModelNodeConfig(model=args.model, torch_threads=args.threads,
                                  sampler_preset=args.preset)
    loaded = load_world_model(config.model, config.device, config.seed)
    engine = build_engine(config, loaded.model)
    model_config = loaded.model.config
    # the node's own start (the shipped simulator frame, with its rig calibration)
    observation, _ = load_initial_observation(
        config, (model_config.view_height, model_config.view_width), robot_description(config))
    engine.reset(observation)
    times = []
    for chunk in range(args.warmup + args.direct_chunks):
        started = time.perf_counter()
        engine.step(_velocities(chunk), np.full(15, 0.5))
        if chunk >= args.warmup:
            times.append(time.perf_counter() - started)
    return {'median_s': median(times), 'p90_s': percentile(times, 90), 'times_s': times}


# ---------------------------------------------------------------- the clock marker

def clock_listener_main(args) -> int:
    """Run the marker process: note when each new /clock value arrives; print at stdin EOF.

    The node publishes /clock right after each step's other outputs, so the first arrival
    of a chunk's last stamp marks the moment its last frame was published (plus the
    sub-millisecond transport), free of the recorder-like subscriber's own backlog.
    """
    rclpy.init()
    node = Node('bench_clock_marker')
    arrivals = {}

    def on_clock(message):
        stamp = message.clock.sec * 1_000_000_000 + message.clock.nanosec
        arrivals.setdefault(stamp, time.time())

    node.create_subscription(Clock, '/clock', on_clock,
                             QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    print('ready', flush=True)
    try:
        while not done.is_set():
            rclpy.spin_once(node, timeout_sec=0.05)
        print(json.dumps({str(k): v for k, v in arrivals.items()}), flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ---------------------------------------------------------------- image latency

def listener_main(args) -> int:
    """Run the subscriber process: receive ``--frames`` image sets, print latencies (ms)."""
    rclpy.init()
    node = Node('bench_image_listener')
    latencies = {topic: [] for topic in LATENCY_TOPICS}

    def on_image(topic, message):
        received = time.time_ns()
        stamp = message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
        latencies[topic].append((received - stamp) / 1e6)

    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    for topic in LATENCY_TOPICS:
        node.create_subscription(Image, topic, lambda m, t=topic: on_image(t, m), qos)
    print('ready', flush=True)
    deadline = time.monotonic() + args.timeout
    try:
        while min(len(v) for v in latencies.values()) < args.frames \
                and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        print(json.dumps(latencies), flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def measure_latency(args, env, size) -> dict:
    """Publish 3 views at 15 Hz to a subscriber process; return its latency statistics."""
    height, width = size
    listener = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), '--listener', '--frames',
         str(args.latency_frames), '--timeout', str(args.timeout)],
        env=env, stdout=subprocess.PIPE, text=True)
    context = init_context(env)
    node = Node('bench_image_talker', context=context)
    qos = QoSProfile(depth=30, reliability=ReliabilityPolicy.RELIABLE)
    publishers = [node.create_publisher(Image, topic, qos) for topic in LATENCY_TOPICS]
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        assert listener.stdout.readline().strip() == 'ready'
        deadline = time.monotonic() + args.timeout
        while any(p.get_subscription_count() == 0 for p in publishers):
            if time.monotonic() > deadline:
                raise TimeoutError('the image listener did not subscribe')
            time.sleep(0.05)
        time.sleep(0.5)
        rng = np.random.default_rng(0)
        pixels = rng.integers(0, 255, (height, width * 3), dtype=np.uint8).tobytes()
        start = time.monotonic()
        for index in range(args.latency_frames + 15):  # extra frames: nothing waits on a drop
            delay = start + index / 15 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for publisher in publishers:
                now = time.time_ns()
                message = Image(height=height, width=width, encoding='rgb8', step=width * 3)
                message.header.stamp.sec, message.header.stamp.nanosec = divmod(
                    now, 1_000_000_000)
                message.data = pixels
                publisher.publish(message)
            if listener.poll() is not None:
                break
        out, _ = listener.communicate(timeout=args.timeout)
    finally:
        executor.shutdown()
        thread.join(timeout=10)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        if listener.poll() is None:
            listener.kill()
    latencies = json.loads(out.strip().splitlines()[-1])
    values = [v for topic in LATENCY_TOPICS for v in latencies[topic][:args.latency_frames]]
    return {'size_hw': [height, width], 'messages': len(values),
            'median_ms': median(values), 'p90_ms': percentile(values, 90),
            'max_ms': float(max(values)) if values else float('nan')}


def main() -> int:
    """Run both parts, print the report, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--model', default='default', help='world-model config or checkpoint')
    parser.add_argument('--preset', default='fast', help='sampler preset')
    parser.add_argument('--threads', type=int, default=1, help='torch threads (node and here)')
    parser.add_argument('--chunks', type=int, default=20, help='measured chunks')
    parser.add_argument('--direct-chunks', type=int, default=10,
                        help='chunks of the direct engine reference')
    parser.add_argument('--warmup', type=int, default=2, help='chunks not measured first')
    parser.add_argument('--latency-frames', type=int, default=150,
                        help='image sets per size (15 Hz)')
    parser.add_argument('--no-record', dest='record', action='store_false',
                        help='run the node without recording')
    parser.add_argument('--domain', type=int, default=None, help='ROS domain id')
    parser.add_argument('--timeout', type=float, default=300.0)
    parser.add_argument('--out', default=None, help='write the JSON results here')
    parser.add_argument('--quiet', action='store_true')
    parser.add_argument('--busy-neighbour', action='store_true',
                        help='measure while another process keeps one core busy')
    parser.add_argument('--listener', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--clock-listener', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--frames', type=int, default=150, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.listener:
        return listener_main(args)
    if args.clock_listener:
        return clock_listener_main(args)
    with tempfile.TemporaryDirectory(prefix='node_overhead_') as scratch:
        folder = Path(scratch)
        env = loopback_env(folder / 'ros_log', args.domain)
        neighbour = (subprocess.Popen([sys.executable, '-c', 'while True: pass'])
                     if args.busy_neighbour else None)
        try:
            node = measure_node(args, env, folder)
        finally:
            if neighbour is not None:
                neighbour.kill()
                neighbour.wait()
        direct = measure_engine_directly(args)
        latency = [measure_latency(args, env, size) for size in ((64, 96), (192, 320))]
    e2e = node['summary']['e2e_s']['median']  # to the last frame published
    results = {
        'model': args.model, 'preset': args.preset, 'threads': args.threads,
        'busy_neighbour': args.busy_neighbour, 'realtime_factor': 1.0 / e2e,
        'record': args.record, 'cpu': platform.processor() or platform.machine(),
        'cpu_count': os.cpu_count(), 'load_average': os.getloadavg(), 'node': node,
        'engine_direct': direct,
        'overhead_vs_direct_s': e2e - direct['median_s'],
        'overhead_vs_direct_fraction': (e2e - direct['median_s']) / direct['median_s'],
        'image_latency': latency,
    }
    summary = node['summary']
    print(f'node overhead ({args.model}, {args.chunks} chunks, {args.threads} torch thread(s), '
          f'recording {"on" if args.record else "off"}):')
    print(f'  chunk sent -> last frame published: median {e2e:.3f} s ({1.0 / e2e:.2f}x real '
          f'time{", one core kept busy by a neighbour" if args.busy_neighbour else ""}); '
          f'engine (node log) median {summary["engine_s"]["median"]:.3f} s; engine timed '
          f'directly here {direct["median_s"]:.3f} s')
    print(f'  overhead median {summary["overhead_s"]["median"] * 1e3:.1f} ms '
          f'(p90 {summary["overhead_s"]["p90"] * 1e3:.1f} ms) = '
          f'{100 * node["overhead_fraction"]:.2f} % of the chunk time '
          f'(target < {100 * TARGET_FRACTION:.0f} %: {"PASS" if node["pass"] else "FAIL"}): '
          f'{summary["before_s"]["median"] * 1e3:.1f} ms before the prediction, '
          f'{summary["publish_s"]["median"] * 1e3:.1f} ms publishing')
    print(f'  to the last message received by a recorder-like Python subscriber: overhead '
          f'median {summary["received_overhead_s"]["median"] * 1e3:.1f} ms = '
          f'{100 * node["received_overhead_fraction"]:.2f} %')
    for item in latency:
        print(f'  image latency {item["size_hw"][0]}x{item["size_hw"][1]} rgb8, 3 views at '
              f'15 Hz: median {item["median_ms"]:.2f} ms, p90 {item["p90_ms"]:.2f} ms, max '
              f'{item["max_ms"]:.2f} ms ({item["messages"]} messages)')
    print(f'  load average {results["load_average"][0]:.2f} on {os.cpu_count()} cores '
          '(timings are noisy on a shared machine)')
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))
    return 0 if node['pass'] else 1


if __name__ == '__main__':
    sys.exit(main())
