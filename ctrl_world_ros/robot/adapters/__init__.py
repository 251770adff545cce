"""Joint-velocity -> joint-position adapters: how the real DROID arm follows commands.

One interface (:class:`JointVelocityAdapter`), four adapters: ``naive`` (DROID's
target integration), ``tracking`` (a fitted physical model of the arm's lag), ``mlp``
(a learned network) and ``official`` (the public Ctrl-World weights).
:func:`load_adapter` builds one from a ``NAME`` or ``NAME:PATH`` spec.
"""

from ctrl_world_ros.robot.adapters.base import CHUNK_STEPS, JointVelocityAdapter
from ctrl_world_ros.robot.adapters.mlp import MLPAdapter
from ctrl_world_ros.robot.adapters.naive import NaiveAdapter
from ctrl_world_ros.robot.adapters.official import OfficialAdapter
from ctrl_world_ros.robot.adapters.registry import (ADAPTER_NAMES, load_adapter,
                                                    shipped_adapter_names)
from ctrl_world_ros.robot.adapters.tracking import TrackingAdapter

__all__ = [
    'ADAPTER_NAMES',
    'CHUNK_STEPS',
    'JointVelocityAdapter',
    'MLPAdapter',
    'NaiveAdapter',
    'OfficialAdapter',
    'TrackingAdapter',
    'load_adapter',
    'shipped_adapter_names',
]
