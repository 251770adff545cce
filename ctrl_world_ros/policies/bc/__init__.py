"""A small image-based behaviour-cloning policy: views, joints and instruction -> a chunk.

One module per job: the architecture and the instruction tokens
(:mod:`~ctrl_world_ros.policies.bc.config`: :class:`BCConfig`), the network
(:mod:`~ctrl_world_ros.policies.bc.network`: :class:`BCNetwork`, whose module doc
describes the architecture), the policy (:mod:`~ctrl_world_ros.policies.bc.policy`:
:class:`BCPolicy`, :func:`with_vocabulary`) and the checkpoint folder
(:mod:`~ctrl_world_ros.policies.bc.checkpoint`: :func:`save_bc` / :func:`load_bc`, no
pickle). Training: ``training/bc.py``; demonstrations: ``training/demonstrations.py``.
"""

from ctrl_world_ros.policies.bc.checkpoint import (
    BCCheckpointError, CONFIG_FILE, FORMAT_NAME, FORMAT_VERSION, load_bc, METADATA_FILE,
    save_bc, WEIGHTS_FILE)
from ctrl_world_ros.policies.bc.config import (
    BCConfig, build_vocabulary, instruction_words, PAD_TOKEN, UNKNOWN_TOKEN, VIEWS)
from ctrl_world_ros.policies.bc.network import (
    BCNetwork, FLANGE_FEATURES, images_to_tensor, JOINT_SCALE)
from ctrl_world_ros.policies.bc.policy import BCPolicy, with_vocabulary

__all__ = [
    'BCCheckpointError', 'BCConfig', 'BCNetwork', 'BCPolicy', 'CONFIG_FILE', 'FLANGE_FEATURES',
    'FORMAT_NAME', 'FORMAT_VERSION', 'JOINT_SCALE', 'METADATA_FILE', 'PAD_TOKEN',
    'UNKNOWN_TOKEN', 'VIEWS', 'WEIGHTS_FILE', 'build_vocabulary', 'images_to_tensor',
    'instruction_words', 'load_bc', 'save_bc', 'with_vocabulary',
]
