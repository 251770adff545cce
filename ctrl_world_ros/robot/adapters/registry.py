"""Adapters by name: ``NAME`` or ``NAME:PATH`` specs, and the fitted ones shipped here."""

import difflib
from importlib import resources
from typing import Callable, Mapping, Optional, Tuple

from ctrl_world_ros.robot.adapters.base import JointVelocityAdapter
from ctrl_world_ros.robot.adapters.blend import BlendAdapter
from ctrl_world_ros.robot.adapters.impedance import ImpedanceAdapter, OBSERVER_HISTORY
from ctrl_world_ros.robot.adapters.mlp import MLPAdapter
from ctrl_world_ros.robot.adapters.naive import NaiveAdapter
from ctrl_world_ros.robot.adapters.official import OfficialAdapter
from ctrl_world_ros.robot.adapters.reference import ReferenceAdapter
from ctrl_world_ros.robot.adapters.tracking import TrackingAdapter

ASSETS_PACKAGE = 'ctrl_world_ros.robot'
"""Package whose ``assets/`` folder holds the shipped adapter files."""

SHIPPED_FILES: Mapping[str, str] = {
    'impedance': 'impedance_adapter.json',
    'tracking': 'tracking_adapter.json',
    'mlp': 'mlp_adapter.safetensors',
}
"""Shipped adapter name -> file name in ``ctrl_world_ros/robot/assets``."""


def _load_blend(path: str) -> BlendAdapter:
    """Blend the shipped impedance adapter with the official weights at ``path``."""
    return BlendAdapter(_load_shipped('impedance'), OfficialAdapter.from_path(path))


def _load_impedance_history(path: str) -> ImpedanceAdapter:
    """Load the impedance adapter at ``path`` with :data:`OBSERVER_HISTORY` settings."""
    return ImpedanceAdapter.load(path).with_history(OBSERVER_HISTORY)


_LOADERS: Mapping[str, Callable[[str], JointVelocityAdapter]] = {
    'impedance': ImpedanceAdapter.load,
    'impedance_history': _load_impedance_history,
    'tracking': TrackingAdapter.load,
    'mlp': MLPAdapter.load,
    'official': OfficialAdapter.from_path,
    'reference': ReferenceAdapter,
    'blend': _load_blend,
}

ADAPTER_NAMES: Tuple[str, ...] = ('naive', 'impedance', 'impedance_history', 'tracking', 'mlp',
                                  'official', 'blend', 'reference')
"""Every adapter kind ``load_adapter`` knows."""


def parse_spec(spec: str) -> Tuple[str, Optional[str]]:
    """Split ``NAME`` or ``NAME:PATH`` into (name, path or None).

    Raises:
        ValueError: an empty spec, an empty path, or an unknown name (the message
            suggests the closest known name).

    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f'empty adapter spec {spec!r}; expected NAME or NAME:PATH with '
                         f'NAME one of {", ".join(ADAPTER_NAMES)}')
    name, sep, path = spec.partition(':')
    name = name.strip()
    if name not in ADAPTER_NAMES:
        close = difflib.get_close_matches(name, ADAPTER_NAMES, n=1)
        hint = f'; did you mean {close[0]!r}?' if close else ''
        raise ValueError(f'unknown adapter {name!r} (known: {", ".join(ADAPTER_NAMES)})'
                         f'{hint}')
    if sep and not path:
        raise ValueError(f'adapter spec {spec!r} has an empty path after the colon')
    return name, (path if sep else None)


def shipped_adapter_names() -> Tuple[str, ...]:
    """Names of the fitted adapters shipped in the package (``impedance``, ``tracking``, ...)."""
    assets = resources.files(ASSETS_PACKAGE) / 'assets'
    return tuple(name for name, file in SHIPPED_FILES.items() if (assets / file).is_file())


def _load_shipped(name: str) -> JointVelocityAdapter:
    asset = resources.files(ASSETS_PACKAGE) / 'assets' / SHIPPED_FILES[name]
    if not asset.is_file():
        raise FileNotFoundError(f'the shipped {name} adapter ({SHIPPED_FILES[name]}) is '
                                'missing from ctrl_world_ros/robot/assets')
    with resources.as_file(asset) as path:
        return _LOADERS[name](str(path))


def load_adapter(spec: str) -> JointVelocityAdapter:
    """Build the adapter of ``spec``.

    ``spec`` is ``naive``, ``reference[:PATH]`` (the reference tracking model, the
    simulator's arm; PATH a tracking calibration JSON), ``impedance[:PATH]``,
    ``impedance_history[:PATH]`` (that impedance model given the last 10 steps before
    each chunk: the state observer and disturbance-torque estimate of
    :data:`~ctrl_world_ros.robot.adapters.impedance.OBSERVER_HISTORY`, whatever
    history settings the file holds; callers that pass no history get plain
    ``impedance``), ``tracking[:PATH]``, ``mlp[:PATH]``,
    ``official:PATH`` or ``blend:PATH``; ``impedance``, ``impedance_history``,
    ``tracking`` and ``mlp`` without a path load the parameters shipped in the package
    (fit on the DROID samples);
    ``blend:PATH`` mixes the shipped impedance adapter with the official weights at
    PATH (``model2_15_9.pth``; :mod:`ctrl_world_ros.robot.adapters.blend`).

    Raises:
        ValueError: an unknown name (closest name suggested), ``naive`` with a path,
            ``official`` or ``blend`` without one, or a file that is not a valid
            adapter.
        FileNotFoundError: no file at PATH.

    """
    name, path = parse_spec(spec)
    if name == 'naive':
        if path is not None:
            raise ValueError(f'the naive adapter takes no file, got {spec!r}')
        return NaiveAdapter()
    if name == 'reference':
        return ReferenceAdapter(path)  # None: the shipped calibration (the simulator's arm)
    if name == 'impedance_history' and path is None:
        return _load_shipped('impedance').with_history(OBSERVER_HISTORY)
    if path is None:
        if name not in SHIPPED_FILES:
            raise ValueError(f'the {name} adapter needs a file: {name}:PATH, PATH the '
                             f'official weights (e.g. {name}:.../model2_15_9.pth)')
        return _load_shipped(name)
    return _LOADERS[name](path)
