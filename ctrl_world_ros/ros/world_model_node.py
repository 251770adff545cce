"""The world-model node: a virtual DROID robot whose observations a video world model imagines.

Commands come in as on the real robot (joint velocities, gripper positions, DROID actions,
whole action chunks). The node batches them into chunks of ``chunk_steps`` control steps
(1 s at 15 Hz), predicts each chunk in a worker thread while the subscriptions keep
queueing commands, then publishes the chunk's camera images, joint states, flange pose and
``/clock`` with simulated timestamps (the node owns sim time: +1/15 s per step). Every
episode is recorded to MCAP. ``~/reset`` starts a new episode. The interface, the command
checks, the chunking and the recording are those of every robot node
(:mod:`ctrl_world_ros.ros.robot_interface`); this module adds the world model. See
``msg_docs/world_model_node.md`` for the interface and its timing model.

SIGINT / SIGTERM stop a prediction in progress between two sampler steps (the engine's
``should_stop``; ``sampler_step_delay_s`` makes every sampler step wait, to test that).
"""

from dataclasses import replace
import time
from typing import NoReturn, Optional, Sequence, Tuple

import numpy as np
from std_msgs.msg import String
import torch

from ctrl_world_ros.bag.episode_metadata import EpisodeMetadata
from ctrl_world_ros.data.rig_from_episode import rig_record
from ctrl_world_ros.rollout.command_buffer import CommandChunk
from ctrl_world_ros.rollout.engine import ChunkPrediction
from ctrl_world_ros.ros.node_config import WorldModelNodeConfig
from ctrl_world_ros.ros.node_startup import exit_process, run_guarded, run_node
from ctrl_world_ros.ros.robot_interface import EpisodeStart, RobotNode, RobotSetup
from ctrl_world_ros.ros.topic_qos import latched_qos
from ctrl_world_ros.ros.world_model_setup import (
    build_engine, load_initial_observation, load_world_model, robot_description)

NODE_NAME = 'world_model_node'


class WorldModelNode(RobotNode):
    """Imagines a DROID robot's observations from its commands (see the module docstring)."""

    CHUNK_VERB = 'predicted'

    def __init__(self, **node_options):
        """Declare the parameters, load the model, open the first episode, start the worker.

        Raises:
            SetupError: a parameter value is invalid, or the model, adapter or initial
                observation cannot be loaded (the message says which and why).

        """
        super().__init__(NODE_NAME, WorldModelNodeConfig, **node_options)

    def _prepare(self, config: WorldModelNodeConfig) -> RobotSetup:
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        started = time.monotonic()
        self._loaded = load_world_model(config.model, config.device, config.seed)
        self._engine = build_engine(config, self._loaded.model)
        description = robot_description(config)
        model_config = self._loaded.model.config
        view_size = (model_config.view_height, model_config.view_width)
        output_size = ((config.output_height, config.output_width)
                       if config.output_height else view_size)
        self._observation, warning = load_initial_observation(config, view_size, description)
        if warning:
            self.get_logger().warning(warning)
        self._instruction = config.instruction or self._observation.instruction
        self.get_logger().info(
            f'world model {self._loaded.source!r} ({self._loaded.model.parameter_count():,} '
            f'parameters) on {config.device}, adapter {config.adapter!r}, views '
            f'{view_size[0]}x{view_size[1]} published at '
            f'{output_size[0]}x{output_size[1]} {config.image_encoding}; loaded in '
            f'{time.monotonic() - started:.1f} s')
        return RobotSetup(description, output_size, self._observation.gripper_position)

    def _create_extra_interface(self) -> None:
        self._subscribe_input(String, self._topics.instruction, self._on_instruction,
                              latched_qos())

    def _log_random_weights(self) -> None:
        if self._loaded.random_weights:
            self.get_logger().error(
                f'UNTRAINED WORLD MODEL: {self._loaded.source!r} is a config name, so its '
                'weights are RANDOM and the imagined images are noise. Pass a checkpoint '
                'folder as the model parameter for real predictions.')

    # episodes

    def _begin_episode(self, episode: int) -> EpisodeStart:
        config = self._config
        seed = config.seed + episode - 1
        observation = replace(self._observation, instruction=self._instruction)
        state = self._engine.reset(observation, seed=seed)
        first = ChunkPrediction(
            images=self._engine.image[None], joint_position=state.joint_position[None],
            joint_velocity=np.zeros((1, 7)), gripper_position=np.array([state.gripper_position]),
            pose=state.pose[None], steps=np.array([0]))
        metadata = EpisodeMetadata(
            model_name=self._loaded.name, checkpoint_hash=self._loaded.checkpoint_hash,
            seed=seed, instruction=self._instruction, initial_observation=observation.source,
            extra={'model_source': self._loaded.source,
                   'random_weights': str(self._loaded.random_weights).lower(),
                   'adapter': config.adapter, 'sampler_preset': config.sampler_preset,
                   **rig_record(observation.calibration)})
        return EpisodeStart(first, metadata)

    def _episode_started(self) -> None:
        self._log_random_weights()

    # commands and prediction

    def _on_instruction(self, message: String) -> None:
        self._record_received(self._inputs[self._topics.instruction], message)
        self._instruction = str(message.data)
        self.get_logger().info(f'instruction {self._instruction!r}: used from the next reset '
                               '(the current episode keeps its own)')

    def _run_chunk(self, chunk: CommandChunk) -> Tuple[ChunkPrediction, None]:
        return self._engine.step(chunk.velocities, chunk.gripper,
                                 should_stop=self._sampler_poll), None

    def _sampler_poll(self) -> bool:
        """Return True when the prediction should stop (polled between sampler steps).

        With ``sampler_step_delay_s`` it first waits that long, unless shutdown comes.
        """
        delay = self._config.sampler_step_delay_s
        if delay > 0:
            return self._hold(delay)
        return self._should_stop()


def main(args: Optional[Sequence[str]] = None) -> NoReturn:
    """Run the node until SIGINT / SIGTERM; exit with status 0, or 1 when it cannot start.

    The process ends here (:func:`ctrl_world_ros.ros.node_startup.exit_process`).
    """
    exit_process(run_guarded(run_node, WorldModelNode, NODE_NAME, args))


if __name__ == '__main__':
    main()
