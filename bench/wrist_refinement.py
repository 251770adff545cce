r"""Benchmark: where a scripted picker locates its block in the wrist view, robot vs imagination.

The scripted pickers refine their target in the wrist camera's view once the hand is above
it (:data:`ctrl_world_ros.policies.scripted.REFINED_EVENT`). This runs each trial's first
seconds in the simulator and, from the same first observation, in the world model, and
compares the targets the two refinements found (attempt by attempt): an imagined wrist view
that shows a block somewhere else (the static world flattened onto the table) sends the
imagined hand beside the block. Prints one JSON line per trial (the errors, m) and a last one
with their median, mean, 90th percentile and maximum, and how many exceed 1 cm.

Example::

    MUJOCO_GL=egl python bench/wrist_refinement.py --policy scripted:picker_expert@15 \
        --tasks pick_place stack place_on_towel --seeds 6 --first-seed 816
"""

import argparse
import json

import numpy as np

from ctrl_world_ros.evaluation.environments import ImaginedEnvironment, SimEnvironment
from ctrl_world_ros.evaluation.policy_eval import open_world_model
from ctrl_world_ros.evaluation.scene_settings import ImaginedSceneSettings
from ctrl_world_ros.policies.registry import make_policy
from ctrl_world_ros.policies.runtime import PolicyAgent, run_episode, Stage
from ctrl_world_ros.policies.scripted import REFINED_EVENT
from ctrl_world_ros.rollout.settings import ImaginationSettings
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv


def refinements(policy) -> list:
    """Return the targets [x, y] (m) of the policy's wrist refinements, in order."""
    return [[float(value) for value in event.split(': ')[1].split()]
            for event in policy.events if event.startswith(REFINED_EVENT + ': ')]


def run(environment, spec: str, seed: int, steps: int) -> list:
    """Run the policy ``spec`` for ``steps`` control steps; return its refinements."""
    policy = make_policy(spec, seed)
    try:
        run_episode(environment, [Stage(PolicyAgent(policy), steps)])
        return refinements(policy)
    finally:
        policy.close()


def main() -> None:
    """Compare the refinements and print JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--policy', default='scripted:picker_expert@15')
    parser.add_argument('--tasks', nargs='+', default=['pick_place'])
    parser.add_argument('--seeds', type=int, default=6)
    parser.add_argument('--first-seed', type=int, default=816)
    parser.add_argument('--steps', type=int, default=75,
                        help='control steps of each run (the first refinement comes by ~45)')
    parser.add_argument('--model', default='default', help='world model (default: shipped)')
    args = parser.parse_args()
    scene = ImaginedSceneSettings(model=args.model)  # as ``ctrl-world evaluate policies``
    imagination = ImaginationSettings(model=scene.model, device=scene.device,
                                      sampler_preset=scene.sampler_preset,
                                      adapter=scene.adapter)
    engine, _ = open_world_model(imagination, print)
    sim = DroidSimEnv(DroidSimConfig(image_height=scene.image_height,
                                     image_width=scene.image_width))
    errors = []
    for task in args.tasks:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            real = SimEnvironment(sim, task, seed)
            robot = run(real, args.policy, seed, args.steps)
            imagined = run(ImaginedEnvironment(engine, imagination, real.start, seed,
                                               real.calibration), args.policy, seed,
                           args.steps)
            trial = [float(np.linalg.norm(np.subtract(a, b))) for a, b in zip(robot, imagined)]
            errors += trial
            print(json.dumps({'task': task, 'seed': seed, 'robot': robot,
                              'imagined': imagined,
                              'error_m': [round(e, 4) for e in trial]}), flush=True)
    values = np.array(errors)
    summary = {'policy': args.policy, 'model': args.model, 'pairs': len(values)}
    if len(values):
        summary.update({'median_m': round(float(np.median(values)), 4),
                        'mean_m': round(float(values.mean()), 4),
                        'p90_m': round(float(np.percentile(values, 90)), 4),
                        'max_m': round(float(values.max()), 4),
                        'over_1cm': int((values > 0.01).sum())})
    print(json.dumps(summary))


if __name__ == '__main__':
    main()
