"""A BC network run as a policy, and widening its vocabulary for fine-tuning.

:class:`BCPolicy` runs a :class:`~ctrl_world_ros.policies.bc.network.BCNetwork` as a
:class:`~ctrl_world_ros.policies.base.Policy`; :func:`with_vocabulary` copies one that
also knows new instruction words.
"""

from typing import Any, Dict, Iterable, Mapping, Optional

import numpy as np
import torch

from ctrl_world_ros.data.episode_frames import resize_views
from ctrl_world_ros.policies.base import Policy, PolicyObservation
from ctrl_world_ros.policies.bc.config import BCConfig, build_vocabulary, UNKNOWN_TOKEN
from ctrl_world_ros.policies.bc.network import BCNetwork, images_to_tensor


class BCPolicy(Policy):
    """A :class:`BCNetwork` as a policy: each :meth:`infer` returns ``execute`` actions.

    Args:
        network: the network (put in eval mode; not copied).
        metadata: training facts (data, steps, losses), JSON-ready.

    """

    name = 'bc'

    def __init__(self, network: BCNetwork, metadata: Optional[Mapping[str, Any]] = None
                 ) -> None:
        """Hold ``network`` (eval mode) and its metadata."""
        if not isinstance(network, BCNetwork):
            raise ValueError(f'network must be a BCNetwork, got {type(network).__name__}')
        self.network = network.eval()
        self.metadata = dict(metadata or {})
        self._instruction = ''
        self._tokens: Dict[str, torch.Tensor] = {}

    @property
    def config(self) -> BCConfig:
        """Return the network's configuration."""
        return self.network.config

    def reset(self, instruction: str) -> None:
        """Remember the episode's instruction (used when an observation carries none)."""
        self._instruction = str(instruction)

    def _instruction_tokens(self, instruction: str) -> torch.Tensor:
        if instruction not in self._tokens:
            self._tokens[instruction] = torch.from_numpy(self.config.tokens(instruction))[None]
        return self._tokens[instruction]

    def observation_images(self, observation: PolicyObservation) -> np.ndarray:
        """Return the observation's views as uint8 [V, H, W, 3] at the policy's input size.

        Blob features (with ``blob_features``) are computed from ``observation.images``
        at their own resolution, not from these resized views.

        Raises:
            ValueError: a view of ``config.views`` is missing.

        """
        missing = [view for view in self.config.views if view not in observation.images]
        if missing:
            raise ValueError(f'the bc policy needs views {list(self.config.views)}; the '
                             f'observation lacks {missing} (has {sorted(observation.images)})')
        height, width = self.config.image_height, self.config.image_width
        return np.stack([resize_views(np.asarray(observation.images[view]), height, width)
                         for view in self.config.views])

    def infer(self, observation: PolicyObservation) -> np.ndarray:
        """Return the first ``execute`` actions of the predicted chunk, float64 [execute, 8]."""
        config = self.config
        images = images_to_tensor(self.observation_images(observation)[None]) \
            if config.use_images else None
        blobs = torch.from_numpy(config.blobs(observation.images,
                                              observation.calibration)[None]) \
            if config.blob_features else None
        joints = torch.from_numpy(observation.joint_position[None].astype(np.float32))
        gripper = torch.tensor([np.clip(observation.gripper_position, 0.0, 1.0)],
                               dtype=torch.float32)
        tokens = self._instruction_tokens(observation.instruction or self._instruction)
        with torch.inference_mode():
            actions = self.network(images, joints, gripper, tokens, blobs)[0]
        return actions[:self.config.execute].double().numpy()


def with_vocabulary(policy: BCPolicy, instructions: Iterable[str]) -> BCPolicy:
    """Return a copy of ``policy`` that also knows the words of ``instructions``.

    New words are appended to the vocabulary (the ids of known words stay), and their
    embeddings start as the ``<unk>`` embedding, so the copy acts exactly as ``policy``
    until it is trained (fine-tuning can then tell "left" from "right"). ``policy`` itself
    is returned when every word is known.
    """
    config = policy.config
    known = set(config.vocabulary)
    new = tuple(word for word in build_vocabulary(instructions) if word not in known)
    if not new:
        return policy
    wider = BCConfig.from_dict({**config.to_dict(),
                                'vocabulary': list(config.vocabulary + new)})
    network = BCNetwork(wider)
    state = {key: value.clone() for key, value in policy.network.state_dict().items()}
    old_rows = state['word_embedding.weight']
    rows = old_rows[UNKNOWN_TOKEN].expand(len(new), -1)
    state['word_embedding.weight'] = torch.cat([old_rows, rows], dim=0)
    network.load_state_dict(state)
    return BCPolicy(network, policy.metadata)
