r"""Smoke measurement: train the BC policy on simulator demonstrations, run it in the simulator.

Reads the first ``--episodes`` successful expert demonstrations of ``--tasks`` from a
``ctrl-world sim generate`` dataset, trains a :class:`~ctrl_world_ros.policies.bc.BCPolicy`
(``--steps`` steps at ``--batch``), saves it to ``OUT/policy`` and the training metrics to
``OUT/metrics.jsonl``, then runs it in ``DroidSimEnv`` for ``--seeds`` seeds per task
(``--max-steps`` steps each, judged by ``env.evaluate()``). Prints and writes
``OUT/results.json``: data, training speed and losses, inference time and the success
table. ``--policy FOLDER`` skips the training and evaluates a saved policy; ``--execute N``
evaluates it executing N actions per inference (closed loop more often).
``--blob-features`` adds the colour-blob features of the views to the policy input
(``--blob-count`` slots per view and colour; ``--blob-calibrated`` adds each blob's
table-plane point from the camera calibration; ``--blob-heads`` instruction-driven colour
selections), ``--flange-input`` the flange pose from the joints, ``--no-images`` drops
the conv encoder (features only); ``--chunk`` and ``--hidden`` set the chunk length and
MLP width. ``--eval-tasks`` evaluates on other
tasks than the training ones (e.g. the downstream tasks); ``--data`` takes several
dataset folders.

Example (one torch thread, as on a shared machine)::

    OMP_NUM_THREADS=1 python bench/bc_smoke.py --data DATASET --out RUN_FOLDER \
        --episodes 150 --steps 2000 --seeds 10

    OMP_NUM_THREADS=1 python bench/bc_smoke.py --data DATASET --out RUN_FOLDER \
        --tasks pick_place --episodes 0 --blob-features --blob-calibrated --blob-heads 2 \
        --flange-input --no-images --execute 4
"""

import argparse
from dataclasses import replace
import json
from pathlib import Path
import statistics
import time

import numpy as np
import torch

from ctrl_world_ros.policies.base import check_action_chunk, PolicyObservation
from ctrl_world_ros.policies.bc import BCConfig, BCNetwork, BCPolicy, load_bc, save_bc
from ctrl_world_ros.robot.actions import ARM_DOF, normalize_joint_velocity
from ctrl_world_ros.sim.env import DroidSimConfig, DroidSimEnv
from ctrl_world_ros.training.bc import BCTrainConfig, train_bc
from ctrl_world_ros.training.demonstrations import DemoFilter, load_demonstrations


def _observation(observation, calibration) -> PolicyObservation:
    return PolicyObservation(images=dict(observation.images),
                             joint_position=np.array(observation.joint_position),
                             gripper_position=float(np.clip(observation.gripper_position, 0, 1)),
                             instruction=observation.instruction, step=observation.step,
                             calibration=calibration)


def run_episode(env: DroidSimEnv, policy, task: str, seed: int, max_steps: int) -> dict:
    """Run ``policy`` for one seeded episode of ``task``; return its outcome and timings."""
    started = time.perf_counter()
    observation = env.reset(task=task, seed=seed)
    calibration = env.calibration()
    policy.reset(observation.instruction)
    infer_s = 0.0
    while env.step_count < max_steps:
        tic = time.perf_counter()
        actions = check_action_chunk(policy.infer(_observation(observation, calibration)))
        infer_s += time.perf_counter() - tic
        actions = actions[:max_steps - env.step_count]
        actions[:, :ARM_DOF] = normalize_joint_velocity(actions[:, :ARM_DOF])
        actions[:, ARM_DOF] = np.clip(actions[:, ARM_DOF], 0.0, 1.0)
        for action in actions:
            observation = env.step(action)
    evaluation = env.evaluate()
    return {'task': task, 'seed': seed, 'success': bool(evaluation.success),
            'instruction_followed': bool(evaluation.instruction_followed),
            'instruction': observation.instruction, 'steps': env.step_count,
            'wall_s': time.perf_counter() - started, 'infer_s': infer_s}


def inference_ms(policy, env: DroidSimEnv, repeats: int = 100) -> float:
    """Return the median wall time of one ``infer`` on a simulator observation, ms."""
    observation = _observation(env.reset(task='pick_place', seed=0), env.calibration())
    policy.infer(observation)
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        policy.infer(observation)
        times.append(time.perf_counter() - tic)
    return 1e3 * statistics.median(times)


def main() -> None:
    """Train (unless --policy), evaluate in the simulator, print and write the results."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--data', nargs='+',
                        help='dataset folder(s) of MCAP episodes (for training)')
    parser.add_argument('--out', required=True, help='run folder (policy, metrics, results)')
    parser.add_argument('--policy', help='evaluate this saved policy instead of training')
    parser.add_argument('--tasks', default='pick_place,stack,place_on_towel')
    parser.add_argument('--episodes', type=int, default=150, help='demonstrations to train on')
    parser.add_argument('--steps', type=int, default=2000, help='training steps')
    parser.add_argument('--batch', type=int, default=64)
    parser.add_argument('--learning-rate', type=float, default=1e-3)
    parser.add_argument('--seed', type=int, default=0, help='training seed')
    parser.add_argument('--seeds', type=int, default=10, help='simulator episodes per task')
    parser.add_argument('--first-seed', type=int, default=0, help='simulator seed of trial 0')
    parser.add_argument('--max-steps', type=int, default=225, help='step budget per episode')
    parser.add_argument('--size', default='192x320', help='simulator image HxW')
    parser.add_argument('--execute', type=int, default=0,
                        help='actions executed per inference (0: as the policy config)')
    parser.add_argument('--chunk', type=int, default=15, help='actions predicted per step')
    parser.add_argument('--hidden', type=int, default=256, help='width of the action MLP')
    parser.add_argument('--blob-features', action='store_true',
                        help='colour-blob features of the views as an extra input')
    parser.add_argument('--blob-count', type=int, default=3,
                        help='blob slots per view and colour')
    parser.add_argument('--blob-calibrated', action='store_true',
                        help='blob features with table-plane points (camera calibration)')
    parser.add_argument('--blob-heads', type=int, default=0,
                        help='instruction-driven colour selections of the blob features')
    parser.add_argument('--flange-input', action='store_true',
                        help='the flange pose (forward kinematics of the joints) as an input')
    parser.add_argument('--no-images', action='store_true',
                        help='no conv encoder: the views only through the blob features')
    parser.add_argument('--eval-tasks', default='',
                        help='tasks to evaluate on (default: --tasks)')
    args = parser.parse_args()
    tasks = tuple(t for t in args.tasks.split(',') if t)
    eval_tasks = tuple(t for t in args.eval_tasks.split(',') if t) or tasks
    height, width = (int(v) for v in args.size.split('x'))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {'args': vars(args), 'torch_threads': torch.get_num_threads()}

    if args.policy:
        policy = load_bc(args.policy)
    else:
        if not args.data:
            parser.error('--data is required unless --policy is given')
        config = BCConfig(chunk=args.chunk, execute=args.chunk, hidden=args.hidden,
                          blob_features=args.blob_features, blob_count=args.blob_count,
                          blob_calibrated=args.blob_calibrated, blob_heads=args.blob_heads,
                          flange_input=args.flange_input, use_images=not args.no_images)
        train = BCTrainConfig(steps=args.steps, batch_size=args.batch,
                              learning_rate=args.learning_rate, seed=args.seed,
                              demo_filter=DemoFilter(tasks=tasks, behaviours=('expert',),
                                                     success_only=True,
                                                     max_episodes=args.episodes))
        tic = time.perf_counter()
        dataset = load_demonstrations(args.data, config, train.demo_filter, progress=True)
        load_s = time.perf_counter() - tic
        log = out / 'metrics.jsonl'
        log.unlink(missing_ok=True)
        tic = time.perf_counter()
        policy, history = train_bc(dataset, config, train, log=log)
        train_s = time.perf_counter() - tic
        save_bc(policy, out / 'policy')
        final = [r for r in history if 'loss' in r][-1]
        first_val = next((r for r in history if 'val_loss' in r), None)
        last_val = [r for r in history if 'val_loss' in r]
        results['data'] = {'episodes': dataset.num_episodes, 'steps': len(dataset),
                           'load_s': round(load_s, 1)}
        results['training'] = {
            'wall_s': round(train_s, 1), 'steps_per_s': round(args.steps / train_s, 2),
            'final_loss': final['loss'], 'final_velocity_loss': final['velocity_loss'],
            'final_gripper_loss': final['gripper_loss'],
            'val_loss_start': first_val['val_loss'] if first_val else None,
            'val_loss_end': last_val[-1]['val_loss'] if last_val else None}
        del dataset
    if args.execute:
        network = BCNetwork(replace(policy.config, execute=args.execute))
        network.load_state_dict(policy.network.state_dict())
        policy = BCPolicy(network, policy.metadata)
    results['execute'] = policy.config.execute
    results['parameters'] = policy.network.parameter_count()

    sim = DroidSimConfig(image_height=height, image_width=width)
    episodes = []
    tic = time.perf_counter()
    with DroidSimEnv(sim) as env:
        results['inference_ms'] = round(inference_ms(policy, env), 2)
        for task in eval_tasks:
            for index in range(args.seeds):
                episode = run_episode(env, policy, task, args.first_seed + index,
                                      args.max_steps)
                episodes.append(episode)
                print(json.dumps(episode), flush=True)
    results['evaluation_wall_s'] = round(time.perf_counter() - tic, 1)
    table = {}
    for task in eval_tasks:
        rows = [e for e in episodes if e['task'] == task]
        table[task] = {'episodes': len(rows), 'success': sum(e['success'] for e in rows),
                       'instruction_followed': sum(e['instruction_followed'] for e in rows),
                       'mean_wall_s': round(statistics.mean(e['wall_s'] for e in rows), 2)}
    results['success'] = table
    results['episodes'] = episodes
    (out / 'results.json').write_text(json.dumps(results, indent=2) + '\n')
    print(json.dumps({key: value for key, value in results.items() if key != 'episodes'},
                     indent=2))


if __name__ == '__main__':
    main()
