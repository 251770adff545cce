"""The public Ctrl-World joint-velocity adapter (``model2_15_9.pth``) as an adapter.

The file is a plain torch state_dict of the MLP 112 -> 512 -> 512 -> 105 (SiLU) with
keys ``net.0.*``, ``net.2.*``, ``net.4.*``; it maps onto :class:`JointDeltaMLP` with
the official normalisation bounds and runs in float32, as the original does.
"""

from pathlib import Path
import pickle
from typing import Union

import torch

from ctrl_world_ros.robot.adapters.mlp import (JointDeltaMLP, MLPAdapter, MLPConfig,
                                               VELOCITY_HIGH, VELOCITY_LOW)

OFFICIAL_HIDDEN = 512
"""Hidden width of the official adapter."""

OFFICIAL_DELTA_LOW = (-0.2801219, -0.397792, -0.22935797, -0.3351759, -0.42025003,
                      -0.36825255, -0.450706)
"""Per-joint lower bound of the official adapter's cumulative-delta decoding, rad."""

OFFICIAL_DELTA_HIGH = (0.2827909, 0.42184818, 0.33529875, 0.35958457, 0.375613,
                       0.44463825, 0.4697690)
"""Per-joint upper bound of the official adapter's cumulative-delta decoding, rad."""

OFFICIAL_CONFIG = MLPConfig(hidden=OFFICIAL_HIDDEN, velocity_low=VELOCITY_LOW,
                            velocity_high=VELOCITY_HIGH, delta_low=OFFICIAL_DELTA_LOW,
                            delta_high=OFFICIAL_DELTA_HIGH, residual=False,
                            yaw_invariant=False)
"""Configuration that reproduces the official adapter."""


class OfficialAdapter(MLPAdapter):
    """The official Ctrl-World adapter: q0 + decoded MLP output (15-step horizon)."""

    name = 'official'

    @classmethod
    def from_path(cls, path: Union[str, Path]) -> 'OfficialAdapter':
        """Load ``model2_15_9.pth`` (``weights_only=True``, on the CPU).

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: the file needs code execution to load (it is refused), is not
                a torch file, or is not the official adapter's state_dict.

        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f'no official adapter file at {path}')
        try:
            state = torch.load(path, map_location='cpu', weights_only=True)
        except pickle.UnpicklingError as error:
            raise ValueError(
                f'{path}: refused to load: the file needs code execution to unpickle '
                f'(only plain tensors are accepted, weights_only=True): {error}') from error
        except (RuntimeError, EOFError, OSError) as error:
            raise ValueError(f'{path}: not a torch state_dict file ({error})') from error
        if not isinstance(state, dict):
            raise ValueError(f'{path}: expected a state_dict, got {type(state).__name__}')
        module = JointDeltaMLP(OFFICIAL_CONFIG, dtype=torch.float32)
        expected = module.state_dict()
        if set(state) != set(expected):
            raise ValueError(f'{path}: keys {sorted(state)} differ from the official '
                             f'adapter keys {sorted(expected)}')
        for key, value in state.items():
            if not isinstance(value, torch.Tensor) or value.shape != expected[key].shape:
                shape = list(getattr(value, 'shape', []))
                raise ValueError(f'{path}: {key} has shape {shape}, expected '
                                 f'{list(expected[key].shape)}')
        module.load_state_dict({k: v.to(torch.float32) for k, v in state.items()})
        return cls(module, metadata={'source': str(path)})
