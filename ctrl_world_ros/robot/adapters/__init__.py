"""Joint-velocity -> joint-position adapters: how the real DROID arm follows commands.

One interface (:class:`JointVelocityAdapter`), six adapters: ``naive`` (DROID's
target integration), ``impedance`` (a physical model of the arm under DROID's
impedance control), ``tracking`` (a fitted ARX model of the arm's lag), ``mlp`` (a
learned network), ``official`` (the public Ctrl-World weights) and ``blend`` (the
weighted mean of ``impedance`` and ``official``, the lowest leave-one-episode-out
error).
:func:`load_adapter` builds one from a ``NAME`` or ``NAME:PATH`` spec
(``impedance_history``: the impedance model that also uses the last 10 commands and
joints before each chunk, which the imagination engine passes it).
"""

from ctrl_world_ros.robot.adapters.base import CHUNK_STEPS, JointVelocityAdapter
from ctrl_world_ros.robot.adapters.blend import BlendAdapter
from ctrl_world_ros.robot.adapters.impedance import ImpedanceAdapter
from ctrl_world_ros.robot.adapters.mlp import MLPAdapter
from ctrl_world_ros.robot.adapters.naive import NaiveAdapter
from ctrl_world_ros.robot.adapters.official import OfficialAdapter
from ctrl_world_ros.robot.adapters.registry import (ADAPTER_NAMES, load_adapter,
                                                    shipped_adapter_names)
from ctrl_world_ros.robot.adapters.tracking import TrackingAdapter

__all__ = [
    'ADAPTER_NAMES',
    'BlendAdapter',
    'CHUNK_STEPS',
    'ImpedanceAdapter',
    'JointVelocityAdapter',
    'MLPAdapter',
    'NaiveAdapter',
    'OfficialAdapter',
    'TrackingAdapter',
    'load_adapter',
    'shipped_adapter_names',
]
