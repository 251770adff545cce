"""Soak benchmark: continuous imagined rollout, then episodes back to back through ~/reset.

The world-model node runs in its own process (``default`` model, one torch thread,
recording to a scratch folder); this process drives it and subscribes to every output like
a recorder (reliable, keep last 1000). Two phases on the one node:

1. ``--minutes`` of continuous rollout in one episode: DROID actions, one 15-step chunk
   after the other (the next is sent when the previous chunk's last joint state arrived);
2. ``--episodes`` episodes back to back: ``~/reset``, one chunk, wait for its frames.

Checked, against the targets: the node's resident memory (VmRSS) after warm-up grows by
less than 5 % (phase 1: from the first sample after ``--warmup-minutes`` to the last;
phase 2: from the end of the first 10 % of the episodes to the last); no output message
is lost (every topic got every step, stamps contiguous at 15 Hz); and after the node has
stopped, every episode file reads back whole with ``EpisodeReader`` and holds every step.

Prints a short report and writes JSON (``--out``). Example (about 13 min on 2 cores)::

    python bench/soak.py --minutes 10 --episodes 100 --out soak.json

Quick check: ``python bench/soak.py --minutes 0.5 --episodes 3 --warmup-minutes 0.1``.
"""

import argparse
import json
import os
from pathlib import Path
import platform
import sys
import tempfile
import time

from node_driver import (
    chunk_actions, Driver, init_context, loopback_env, OUTPUTS, rss_mib, start_node,
    STEP_NS, stop_node)
import numpy as np
import rclpy
from tqdm import tqdm

from ctrl_world_ros.bag import EpisodeReader

TARGET_GROWTH = 0.05
SAMPLE_PERIOD_S = 5.0


def _check_contiguous(driver: Driver, mark, expected: int) -> dict:
    """Return per-topic counts since ``mark`` and whether stamps step 1/15 s apart."""
    result = {}
    for topic in OUTPUTS:
        stamps = np.asarray(driver.stamps[topic][mark[topic]:], np.int64)
        steps = np.diff(stamps)
        result[topic] = {'received': int(stamps.size), 'expected': expected,
                         'contiguous': bool(np.all(np.abs(steps - STEP_NS) <= 1))}
    return result


def _growth(samples, start_time_s: float):
    """Return (first sample at or after start, last sample, relative growth)."""
    after = [rss for t, rss in samples if t >= start_time_s]
    if len(after) < 2:
        return None, None, None
    return after[0], after[-1], (after[-1] - after[0]) / after[0]


def continuous(driver: Driver, pid: int, args) -> dict:
    """Phase 1: chunks back to back for ``args.minutes``; memory samples and loss checks."""
    mark = driver.counts()
    driver.reset(args.timeout)  # a fresh episode: its step 0, then the chunks
    start = time.monotonic()
    samples = [(0.0, rss_mib(pid))]
    next_sample = SAMPLE_PERIOD_S
    chunks = 0
    bar = tqdm(total=round(args.minutes * 60), unit='s', desc='continuous rollout',
               disable=args.quiet, file=sys.stderr)
    while time.monotonic() - start < args.minutes * 60:
        before = driver.counts()
        driver.send_actions(chunk_actions(chunks))
        driver.wait_for_new(before, 15, args.timeout, topics=('/joint_states',))
        chunks += 1
        elapsed = time.monotonic() - start
        if elapsed >= next_sample:
            samples.append((elapsed, rss_mib(pid)))
            next_sample += SAMPLE_PERIOD_S
        bar.update(round(elapsed) - bar.n)
    bar.close()
    elapsed = time.monotonic() - start
    driver.wait_for_new(mark, 1 + 15 * chunks, args.timeout)  # every output caught up
    samples.append((elapsed, rss_mib(pid)))
    warm, last, growth = _growth(samples, args.warmup_minutes * 60)
    topics = _check_contiguous(driver, mark, 1 + 15 * chunks)
    lost = sum(item['expected'] - item['received'] for item in topics.values())
    return {'minutes': elapsed / 60, 'chunks': chunks, 'imagined_s': chunks,
            'realtime_factor': chunks / elapsed, 'rss_mib_start': samples[0][1],
            'rss_mib_after_warmup': warm, 'rss_mib_end': last,
            'rss_mib_max': max(rss for _, rss in samples), 'rss_growth': growth,
            'rss_samples': samples, 'topics': topics, 'lost_messages': lost,
            'contiguous': all(item['contiguous'] for item in topics.values())}


def episodes(driver: Driver, pid: int, args) -> dict:
    """Phase 2: ``args.episodes`` x (reset, one chunk); memory per episode, loss checks."""
    rss = []
    lost = 0
    broken = 0
    seconds = []
    for index in tqdm(range(args.episodes), desc='episodes', disable=args.quiet,
                      file=sys.stderr):
        started = time.monotonic()
        mark = driver.counts()
        driver.reset(args.timeout)
        driver.send_actions(chunk_actions(index))
        driver.wait_for_new(mark, 16, args.timeout)
        seconds.append(time.monotonic() - started)
        topics = _check_contiguous(driver, mark, 16)
        lost += sum(item['expected'] - item['received'] for item in topics.values())
        broken += sum(not item['contiguous'] for item in topics.values())
        rss.append(rss_mib(pid))
    warmup = max(1, args.episodes // 10)
    warm = rss[warmup - 1] if len(rss) > warmup else None
    growth = (rss[-1] - warm) / warm if warm else None
    return {'episodes': args.episodes, 'seconds_per_episode': float(np.median(seconds)),
            'rss_mib_after_warmup': warm, 'rss_mib_end': rss[-1] if rss else None,
            'rss_mib_max': max(rss) if rss else None, 'rss_growth': growth,
            'warmup_episodes': warmup, 'rss_mib_per_episode': rss, 'lost_messages': lost,
            'non_contiguous_topics': broken}


def check_files(folder: Path, phase1_steps: int, episodes_run: int) -> dict:
    """Open every episode file; return how many read back whole with every step."""
    files = sorted(folder.glob('*.mcap'))
    expected = [1, phase1_steps] + [16] * episodes_run  # the start-up episode, then ours
    problems = []
    for index, path in enumerate(files):
        try:
            with EpisodeReader(path) as reader:
                counts = {t: reader.topics()[t].message_count for t in OUTPUTS}
        except Exception as error:  # any failure to read back is what this checks
            problems.append(f'{path.name}: {type(error).__name__}: {error}')
            continue
        want = expected[index] if index < len(expected) else None
        if want is not None and set(counts.values()) != {want}:
            problems.append(f'{path.name}: {counts}, expected {want} per output')
    return {'files': len(files), 'expected_files': len(expected),
            'whole': len(files) - len(problems), 'problems': problems}


def _pct(value) -> str:
    return 'n/a' if value is None else f'{100 * value:+.2f} %'


def _mib(value) -> str:
    return 'n/a' if value is None else f'{value:.1f} MiB'


def main() -> int:
    """Run both phases, check the files, print the report, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--minutes', type=float, default=10.0, help='continuous rollout')
    parser.add_argument('--episodes', type=int, default=100, help='episodes back to back')
    parser.add_argument('--warmup-minutes', type=float, default=1.0,
                        help='phase 1 memory growth is measured from this point')
    parser.add_argument('--model', default='default', help='world-model config or checkpoint')
    parser.add_argument('--threads', type=int, default=1, help='torch threads of the node')
    parser.add_argument('--domain', type=int, default=None, help='ROS domain id')
    parser.add_argument('--keep', default=None, metavar='DIR',
                        help='record into DIR and keep it (default: a scratch folder)')
    parser.add_argument('--timeout', type=float, default=300.0)
    parser.add_argument('--out', default=None, help='write the JSON results here')
    parser.add_argument('--quiet', action='store_true')
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix='soak_') as scratch:
        folder = Path(args.keep) if args.keep else Path(scratch) / 'recordings'
        folder.mkdir(parents=True, exist_ok=True)
        env = loopback_env(Path(scratch) / 'ros_log', args.domain)
        node = start_node(env, Path(scratch) / 'node.log', {
            'model': args.model, 'torch_threads': args.threads, 'record_folder': str(folder)})
        context = init_context(env)
        driver = Driver(context)
        try:
            driver.wait_for_node(args.timeout)
            phase1 = continuous(driver, node.pid, args)
            phase2 = episodes(driver, node.pid, args)
        finally:
            driver.close()
            rclpy.try_shutdown(context=context)
            code = stop_node(node)
            log = (Path(scratch) / 'node.log').read_text()
        files = check_files(folder, 1 + 15 * phase1['chunks'], args.episodes)
    results = {
        'model': args.model, 'threads': args.threads,
        'cpu': platform.processor() or platform.machine(), 'cpu_count': os.cpu_count(),
        'load_average_end': os.getloadavg(), 'node_exit_code': code,
        'continuous': phase1, 'episodes': phase2, 'episode_files': files,
        'target_growth': TARGET_GROWTH,
    }
    checks = {
        'continuous_rss_growth_below_target': (phase1['rss_growth'] is not None
                                               and phase1['rss_growth'] < TARGET_GROWTH),
        'episodes_rss_growth_below_target': (phase2['rss_growth'] is not None
                                             and phase2['rss_growth'] < TARGET_GROWTH),
        'no_message_lost': phase1['lost_messages'] == 0 and phase2['lost_messages'] == 0
        and phase1['contiguous'] and phase2['non_contiguous_topics'] == 0,
        'every_file_whole': (not files['problems']
                             and files['files'] == files['expected_files']),
        'node_exit_0': code == 0,
    }
    results['checks'] = checks
    print(f'soak ({args.model}, {args.threads} torch thread(s)):')
    print(f'  continuous: {phase1["minutes"]:.1f} min, {phase1["chunks"]} chunks '
          f'({phase1["realtime_factor"]:.2f}x real time); RSS '
          f'{_mib(phase1["rss_mib_start"])} at start, {_mib(phase1["rss_mib_after_warmup"])} '
          f'after warm-up, {_mib(phase1["rss_mib_end"])} at the end: growth '
          f'{_pct(phase1["rss_growth"])}; lost {phase1["lost_messages"]} messages')
    print(f'  episodes: {phase2["episodes"]} x (reset + 1 chunk), median '
          f'{phase2["seconds_per_episode"]:.2f} s each; RSS '
          f'{_mib(phase2["rss_mib_after_warmup"])} after {phase2["warmup_episodes"]} '
          f'episodes, {_mib(phase2["rss_mib_end"])} at the end: growth '
          f'{_pct(phase2["rss_growth"])}; lost {phase2["lost_messages"]} messages')
    print(f'  episode files: {files["whole"]}/{files["files"]} read back whole '
          f'(expected {files["expected_files"]}); node exit code {code}')
    print(f'  checks: {checks}')
    print(f'  load average at the end {results["load_average_end"][0]:.2f} on '
          f'{os.cpu_count()} cores (timings are noisy on a shared machine)')
    if not checks['node_exit_0']:
        print(log[-3000:], file=sys.stderr)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))
    return 0 if all(checks.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
