r"""Benchmark: how far each adapter's imagined arm is from the simulator's for the same commands.

Reads recorded simulator episodes (MCAPs with ``/joint_states`` and the commands, e.g. the
``*.sim.mcap`` files of ``ctrl-world improve run --imagine-in simulator``), cuts them into
15-step chunks starting every 5th frame (3 steps), re-anchors each adapter at the chunk's
recorded joints, replays the recorded commands, and compares with the recorded joints at
the chunk's frames. Prints one JSON object: per adapter the mean per-chunk joint MAE (rad)
and the flange position error at the chunk's end (mean and max over chunks, m).

With ``--chained`` each episode is imagined as the engine imagines it instead: from its
first joints, chunk after chunk (15 steps = 1 s), each from where the adapter's last one
ended; the flange error (m) is reported per second of the episode (mean over episodes).

Example::

    python bench/adapter_vs_simulator.py --episodes reports/improve_expert_sim/episodes \\
        --adapter reference --adapter impedance --adapter tracking
"""

import argparse
import json
from pathlib import Path

import numpy as np

from ctrl_world_ros.data.episode_frames import read_episode
from ctrl_world_ros.robot.adapters.registry import load_adapter
from ctrl_world_ros.robot.arm_geometry import ArmRenderer

CHUNK_FRAMES = 5
STEPS_PER_FRAME = 3


def _chained_drift(adapter, episode, renderer) -> list:
    """Return the flange error (m) at the end of each chained 1-s chunk of ``episode``."""
    flange = renderer.flange_index
    steps = CHUNK_FRAMES * STEPS_PER_FRAME
    q = episode.joints[0]
    errors = []
    for second in range(1, len(episode.joints) // CHUNK_FRAMES):
        commands = episode.actions[(second - 1) * steps:second * steps, :7]
        frame = second * CHUNK_FRAMES
        if len(commands) < steps or frame >= len(episode.joints):
            break
        q = adapter.predict(q, commands)[-1]
        poses = renderer.link_poses(np.stack([q, episode.joints[frame]]))
        errors.append(float(np.linalg.norm(poses[0, flange, :3, 3] - poses[1, flange, :3, 3])))
    return errors


def main() -> None:
    """Score every adapter on every chunk of the episodes and print the JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--episodes', nargs='+', required=True,
                        help='MCAP files or folders (searched recursively)')
    parser.add_argument('--adapter', action='append', help='adapter spec (repeat)')
    parser.add_argument('--chained', action='store_true',
                        help='imagine each whole episode chunk after chunk (the drift)')
    args = parser.parse_args()
    names = args.adapter or ['reference', 'impedance', 'tracking']
    adapters = {name: load_adapter(name) for name in names}
    renderer = ArmRenderer()
    flange = renderer.flange_index
    joint_error = {name: [] for name in names}
    flange_error = {name: [] for name in names}
    episodes = 0
    drift = {name: [] for name in names}
    paths = sorted(p for item in map(Path, args.episodes)
                   for p in ([item] if item.is_file() else item.rglob('*.mcap')))
    for path in paths:
        episode = read_episode(path, 96, 160, STEPS_PER_FRAME)
        if episode.joints is None or len(episode.actions) == 0:
            continue
        episodes += 1
        if args.chained:
            for name, adapter in adapters.items():
                drift[name].append(_chained_drift(adapter, episode, renderer))
            continue
        for start in range(0, len(episode.joints) - CHUNK_FRAMES, 1):
            step = int(episode.steps[start])
            commands = episode.actions[step:step + CHUNK_FRAMES * STEPS_PER_FRAME, :7]
            if len(commands) < CHUNK_FRAMES * STEPS_PER_FRAME:
                break
            truth = episode.joints[start + 1:start + 1 + CHUNK_FRAMES]
            truth_flange = renderer.link_poses(truth[-1:])[0, flange, :3, 3]
            for name, adapter in adapters.items():
                predicted = adapter.predict(episode.joints[start], commands)
                predicted = predicted[STEPS_PER_FRAME - 1::STEPS_PER_FRAME]
                joint_error[name].append(float(np.abs(predicted - truth).mean()))
                end = renderer.link_poses(predicted[-1:])[0, flange, :3, 3]
                flange_error[name].append(float(np.linalg.norm(end - truth_flange)))
    if not episodes:
        raise SystemExit('no episode with joints and commands')
    if args.chained:
        print(json.dumps({'episodes': episodes, 'flange_error_per_second_m': {
            name: [round(float(np.nanmean([d[s] if s < len(d) else np.nan for d in runs])), 4)
                   for s in range(max(map(len, runs)))] for name, runs in drift.items()}},
            indent=1))
        return
    print(json.dumps({'episodes': episodes, 'chunks': len(joint_error[names[0]]),
                      'adapters': {name: {
                          'joint_mae_rad': round(float(np.mean(joint_error[name])), 5),
                          'flange_error_mean_m': round(float(np.mean(flange_error[name])), 4),
                          'flange_error_max_m': round(float(np.max(flange_error[name])), 4)}
                          for name in names}}, indent=1))


if __name__ == '__main__':
    main()
