"""The Ctrl-World world model: configs, pose encoder, VAE wrapper, UNet denoiser, checkpoints.

The configs import eagerly (no diffusers needed); the model classes and checkpoint I/O load
diffusers on first access: ``from ctrl_world_ros.model import CtrlWorldModel``.
"""

import importlib

from ctrl_world_ros.model.config import (
    config_names,
    get_config,
    TextConfig,
    UNetConfig,
    VAEConfig,
    WorldModelConfig,
)

_LAZY = {
    'CtrlWorldModel': 'ctrl_world_ros.model.world_model',
    'PoseEncoder': 'ctrl_world_ros.model.pose_encoder',
    'CheckpointError': 'ctrl_world_ros.model.checkpoint',
    'load_checkpoint': 'ctrl_world_ros.model.checkpoint',
    'save_checkpoint': 'ctrl_world_ros.model.checkpoint',
}

__all__ = [
    'config_names', 'get_config', 'TextConfig', 'UNetConfig', 'VAEConfig',
    'WorldModelConfig', *_LAZY,
]


def __getattr__(name: str):
    """Import the heavy model modules only when one of their names is used."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
