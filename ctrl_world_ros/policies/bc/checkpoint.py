"""A BC policy's checkpoint folder: ``config.json``, ``model.safetensors``, ``metadata.json``.

:func:`save_bc` / :func:`load_bc` write and read it (safetensors only, no pickle).
"""

import datetime
import json
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

from safetensors.torch import save_file
import torch

from ctrl_world_ros.policies.bc.config import BCConfig
from ctrl_world_ros.policies.bc.network import BCNetwork
from ctrl_world_ros.policies.bc.policy import BCPolicy
from ctrl_world_ros.robot.tensor_file import read_tensor_file

FORMAT_NAME = 'ctrl_world_ros.bc_policy'
FORMAT_VERSION = 1
CONFIG_FILE = 'config.json'
WEIGHTS_FILE = 'model.safetensors'
METADATA_FILE = 'metadata.json'

PathLike = Union[str, Path]


class BCCheckpointError(ValueError):
    """A BC checkpoint folder is not one, or does not match its configuration."""


def _network_of(policy_or_network: Union[BCPolicy, BCNetwork]) -> Tuple[BCNetwork, dict]:
    if isinstance(policy_or_network, BCPolicy):
        return policy_or_network.network, policy_or_network.metadata
    if isinstance(policy_or_network, BCNetwork):
        return policy_or_network, {}
    raise ValueError(f'expected a BCPolicy or BCNetwork, got {type(policy_or_network).__name__}')


def save_bc(policy_or_network: Union[BCPolicy, BCNetwork], folder: PathLike,
            metadata: Optional[Mapping[str, Any]] = None) -> Path:
    """Write a policy (or bare network) to ``folder`` (created if needed); return it.

    The folder holds ``config.json`` (the :class:`BCConfig`), ``model.safetensors`` (the
    state dict) and ``metadata.json`` (format, creation time, parameter count and the
    training facts: the policy's metadata updated with ``metadata``, JSON-ready).
    """
    network, training = _network_of(policy_or_network)
    training = {**training, **dict(metadata or {})}
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {name: tensor.detach().cpu().contiguous()
               for name, tensor in network.state_dict().items()}
    save_file(tensors, str(folder / WEIGHTS_FILE), metadata={'format': FORMAT_NAME})
    (folder / CONFIG_FILE).write_text(json.dumps(network.config.to_dict(), indent=2) + '\n')
    info = {'format': FORMAT_NAME, 'format_version': FORMAT_VERSION,
            'created_utc': datetime.datetime.now(datetime.timezone.utc).isoformat(),
            'parameter_count': network.parameter_count(), 'torch': torch.__version__,
            'training': training}
    (folder / METADATA_FILE).write_text(json.dumps(info, indent=2) + '\n')
    return folder


def _require(folder: Path, name: str) -> Path:
    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(f'{folder} is not a bc policy folder: it has no {name}')
    return path


def _check_state(folder: Path, network: BCNetwork,
                 tensors: Mapping[str, torch.Tensor]) -> None:
    expected = {name: tuple(t.shape) for name, t in network.state_dict().items()}
    found = {name: tuple(t.shape) for name, t in tensors.items()}
    problems = [f'missing {name}' for name in sorted(set(expected) - set(found))]
    problems += [f'unexpected {name}' for name in sorted(set(found) - set(expected))]
    problems += [f'{name}: {found[name]} in the weights, {expected[name]} in the config'
                 for name in sorted(set(found) & set(expected)) if found[name] != expected[name]]
    if problems:
        shown = '; '.join(problems[:5]) + (f' (+{len(problems) - 5} more)'
                                           if len(problems) > 5 else '')
        raise BCCheckpointError(f'{folder}: the weights do not match {CONFIG_FILE}: {shown}')


def load_bc(folder: PathLike) -> BCPolicy:
    """Read a policy written by :func:`save_bc` (safetensors only, nothing unpickled).

    Raises:
        FileNotFoundError: no folder, or it lacks config.json / model.safetensors.
        BCCheckpointError: another format, an invalid config, or weights that do not
            match the config.

    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f'no bc policy folder at {folder}')
    config_path = _require(folder, CONFIG_FILE)
    weights_path = _require(folder, WEIGHTS_FILE)
    try:
        config = BCConfig.from_dict(json.loads(config_path.read_text()))
    except (json.JSONDecodeError, TypeError, ValueError) as error:
        raise BCCheckpointError(f'{config_path}: not a valid BCConfig ({error})') from error
    tensors, _ = read_tensor_file(weights_path, FORMAT_NAME, 'a bc policy', BCCheckpointError)
    network = BCNetwork(config)
    _check_state(folder, network, tensors)
    network.load_state_dict(tensors)
    training: Dict[str, Any] = {}
    if (folder / METADATA_FILE).is_file():
        try:
            info = json.loads((folder / METADATA_FILE).read_text())
        except json.JSONDecodeError as error:
            raise BCCheckpointError(f'{folder / METADATA_FILE}: not JSON ({error})') from error
        if info.get('format_version') != FORMAT_VERSION:
            raise BCCheckpointError(f'{folder / METADATA_FILE}: format_version '
                                    f'{info.get("format_version")!r}; this code reads '
                                    f'{FORMAT_VERSION}')
        training = dict(info.get('training', {}))
    return BCPolicy(network, training)
