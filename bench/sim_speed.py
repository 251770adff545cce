"""Benchmark: speed of the reference DROID simulator with a scripted policy.

Runs N episodes of 150 control steps (10 s of sim time at 15 Hz), rendering every view
each step, and prints one JSON object: steps per second, realtime factor (simulated
seconds per wall second), and render / physics / policy milliseconds per step, for the
best episode (least disturbed by other processes) and averaged over episodes.
Example: ``python bench/sim_speed.py --episodes 5 --task pick_place``.
"""

import argparse
import json
import time

import numpy as np

from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.sim.scripted import ScriptedExpert


def run_episode(env: DroidSimEnv, task: str, seed: int, steps: int) -> dict:
    """Run one scripted episode; return its per-step timings (s) and success."""
    env.reset(task=task, seed=seed)
    expert = ScriptedExpert(env)
    physics = render = policy = 0.0
    start = time.perf_counter()
    for _ in range(steps):
        t0 = time.perf_counter()
        action = expert.act()
        t1 = time.perf_counter()
        env.step(action)
        t2 = time.perf_counter()
        images = env.render()
        t3 = time.perf_counter()
        policy += t1 - t0
        physics += t2 - t1
        render += t3 - t2
    wall = time.perf_counter() - start
    assert all(image.dtype == np.uint8 for image in images.values())
    return {'wall': wall, 'physics': physics, 'render': render, 'policy': policy,
            'success': env.success()}


def _summary(episode: dict, steps: int, sim_seconds: float) -> dict:
    return {'steps_per_second': steps / episode['wall'],
            'realtime_factor': sim_seconds / episode['wall'],
            'physics_ms_per_step': 1e3 * episode['physics'] / steps,
            'render_ms_per_step': 1e3 * episode['render'] / steps,
            'policy_ms_per_step': 1e3 * episode['policy'] / steps}


def main() -> None:
    """Time scripted episodes of the simulator and print one JSON object."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--episodes', type=int, default=5)
    parser.add_argument('--steps', type=int, default=150)
    parser.add_argument('--task', default='pick_place')
    parser.add_argument('--height', type=int, default=192)
    parser.add_argument('--width', type=int, default=320)
    parser.add_argument('--substeps', type=int, default=32)
    args = parser.parse_args()
    config = DroidSimConfig(task=args.task, image_height=args.height, image_width=args.width,
                            physics_substeps=args.substeps, render=False)
    with DroidSimEnv(config) as env:
        env.reset(seed=0)
        env.render()  # create the OpenGL context outside the timings
        episodes = [run_episode(env, args.task, seed, args.steps)
                    for seed in range(args.episodes)]
    sim_seconds = args.steps / 15.0
    best = min(episodes, key=lambda e: e['wall'])
    total = {key: sum(e[key] for e in episodes) for key in ('wall', 'physics', 'render',
                                                            'policy')}
    mean = _summary(total, args.steps * args.episodes, sim_seconds * args.episodes)
    print(json.dumps({
        'episodes': args.episodes, 'steps_per_episode': args.steps, 'task': args.task,
        'views': list(config.views), 'image_hw': [args.height, args.width],
        'physics_substeps': args.substeps,
        'best': _summary(best, args.steps, sim_seconds), 'mean': mean,
        'success_rate': float(np.mean([e['success'] for e in episodes])),
    }))


if __name__ == '__main__':
    main()
