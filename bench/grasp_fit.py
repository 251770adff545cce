r"""Benchmark: the held-object layer's grasp decision against the simulator's grasps.

Where the gripper closes, the layer holds an object only if it fits between the open
fingers (:func:`ctrl_world_ros.model.composite.held_object.find_held_object` with the
flange pose: its centre triangulated from the two fixed views, a finger coming down on it
holds nothing). This runs a scripted policy in the simulator and, at every close, asks
the layer about the episode's first frame (scaled to the model's view size, with the rig
calibration and the flange pose from FK of the joints at the close, lowered to the
block's middle height: in imagination no finger stops on a block) and compares with the
simulator's truth (the block touching both fingers a second later; used for scoring
only). The first frame stands in for the background memory: the blocks have not moved
before a first grasp (a retry may find its block nudged). Prints one JSON line per close
and a last one with the counts (held / missed, judged held / missed / not found).

Example::

    MUJOCO_GL=egl python bench/grasp_fit.py --policy scripted:picker_sloppy@15 \
        --tasks pick_place place_on_towel --seeds 20 --first-seed 600
"""

import argparse
import json

import cv2
import numpy as np
import torch

from ctrl_world_ros.evaluation.environments import SimEnvironment
from ctrl_world_ros.model.composite.config import get_composite_config
from ctrl_world_ros.model.composite.held_object import find_held_object
from ctrl_world_ros.policies.registry import make_policy
from ctrl_world_ros.policies.runtime import PolicyAgent, run_episode, Stage
from ctrl_world_ros.robot.description import gripper_to_finger, TCP_OFFSET
from ctrl_world_ros.robot.kinematics import ForwardKinematics
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv

GRIPPER_ACTS = 0.25
"""Commanded gripper position whose crossing counts as closing (as the layer's)."""

SETTLE_STEPS = 15
"""Control steps after the close at which the simulator's grasp is read."""


class RecordingSimEnvironment(SimEnvironment):
    """The simulator environment that keeps (command, state, joints) after every step."""

    def reset(self) -> str:
        """Reset and start an empty log."""
        self.log = []
        return super().reset()

    def apply(self, actions: np.ndarray) -> None:
        """Step once per action and log the command, the state and the joints."""
        for action in actions:
            super().apply(np.asarray(action)[None])
            self.log.append((float(action[7]), self._env.state(),
                             np.array(self.observation.joint_position)))


def closes(env: RecordingSimEnvironment, sim: DroidSimEnv, size: tuple,
           kinematics: ForwardKinematics):
    """Yield one scored row per close of the episode just run in ``env`` (on ``sim``)."""
    width, height = size
    rig = sim.rig_calibration().resized(width, height)
    memory = np.stack([cv2.resize(np.asarray(env.first_images[name]), (width, height),
                                  interpolation=cv2.INTER_AREA) for name in sim.config.views])
    valid = np.ones(memory.shape[:3], bool)
    commands = [command for command, _, _ in env.log]
    for step in range(1, len(commands)):
        if not commands[step - 1] < GRIPPER_ACTS <= commands[step]:
            continue
        _, state, joints = env.log[step]
        later = env.log[min(step + SETTLE_STEPS, len(env.log) - 1)][1]
        flange = kinematics.flange_matrix(torch.as_tensor(joints, dtype=torch.float64)).numpy()
        point = flange[:3, 3] + TCP_OFFSET * flange[:3, 2]
        blocks = {name: np.asarray(pose, np.float64) for name, pose in state.objects.items()
                  if name not in ('bowl', 'towel') and pose[2] > -0.1}
        nearest = min(blocks, key=lambda name: np.linalg.norm(blocks[name][:2] - point[:2]))
        offset = blocks[nearest][:3] - point
        # where the hand closes in imagination, where no finger stops on a block: at the
        # block's middle height (a finger on it stopped the simulator's hand above)
        lowered = flange.copy()
        lowered[2, 3] += offset[2]
        held, _ = find_held_object(memory, valid, rig.at(lowered), rig.on_flange,
                                   point + np.array([0.0, 0.0, offset[2]]), lowered,
                                   float(gripper_to_finger(commands[step - 1])))
        judged = 'not found' if held is None else ('held' if held.grasped else 'missed')
        yield {'step': step, 'block': nearest, 'held': nearest in later.held,
               'judged': judged, 'along_m': round(float(offset @ flange[:3, 1]), 4),
               'across_m': round(float(offset @ flange[:3, 0]), 4),
               'stopped_above_m': round(float(-offset[2]), 4)}


def main() -> None:
    """Score the grasp decision and print JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--policy', default='scripted:picker_sloppy@15')
    parser.add_argument('--tasks', nargs='+', default=['pick_place'])
    parser.add_argument('--seeds', type=int, default=10)
    parser.add_argument('--first-seed', type=int, default=600)
    parser.add_argument('--max-steps', type=int, default=225)
    parser.add_argument('--config', default='default', help='model config (its view size)')
    args = parser.parse_args()
    config = get_composite_config(args.config)
    kinematics = ForwardKinematics(dtype=torch.float64)
    sim = DroidSimEnv(DroidSimConfig())
    counts = {}
    for task in args.tasks:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            env = RecordingSimEnvironment(sim, task, seed)
            policy = make_policy(args.policy, seed)
            try:
                run_episode(env, [Stage(PolicyAgent(policy), args.max_steps)])
            finally:
                policy.close()
            for row in closes(env, sim, (config.view_width, config.view_height),
                              kinematics):
                row = {'task': task, 'seed': seed, **row}
                key = f"{'held' if row['held'] else 'missed'}, judged {row['judged']}"
                counts[key] = counts.get(key, 0) + 1
                print(json.dumps(row), flush=True)
    print(json.dumps({'policy': args.policy, 'counts': dict(sorted(counts.items()))}))


if __name__ == '__main__':
    main()
