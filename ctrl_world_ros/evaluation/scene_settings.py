"""The settings of an imagined simulator scene: its image size and the world model.

:class:`ImaginedSceneSettings` holds the fields that policy evaluation
(:class:`~ctrl_world_ros.evaluation.policy_eval.PolicyEvalConfig`) and the improvement
loop's rollouts (``improvement.loop.RolloutSettings``) share, declared once: the image
size of the simulator's first observation and the world model that imagines from it.
The configs inherit them, so their fields (and their settings files) stay flat;
:func:`own_fields_first` keeps a config's own fields first in its settings file.
"""

from dataclasses import dataclass, fields
from typing import Any, Dict, Mapping

from ctrl_world_ros.rollout.settings import SIMULATOR_ADAPTER


@dataclass(frozen=True, kw_only=True)
class ImaginedSceneSettings:
    """The simulator image size and the world model of the imagined episodes.

    Attributes:
        image_height: simulator image height (of the first observation), px.
        image_width: simulator image width, px.
        model: world model (checkpoint folder, 'default', or 'random:NAME').
        sampler_preset: diffusion sampler preset of the world model.
        device: torch device of the world model.
        adapter: joint-velocity adapter of the imagined episodes (default: the simulator's
            arm, :data:`~ctrl_world_ros.rollout.settings.SIMULATOR_ADAPTER`).

    """

    image_height: int = 192
    image_width: int = 320
    model: str = 'default'
    sampler_preset: str = 'fast'
    device: str = 'cpu'
    adapter: str = SIMULATOR_ADAPTER

    def scene_settings(self) -> Dict[str, Any]:
        """Return the :class:`ImaginedSceneSettings` fields, by name (to pass them on)."""
        return {item.name: getattr(self, item.name) for item in fields(ImaginedSceneSettings)}


def own_fields_first(data: Mapping[str, Any], shared: type) -> Dict[str, Any]:
    """Return the fields ``data`` of a config with those of its base dataclass ``shared`` last."""
    return {**{key: value for key, value in data.items()
               if key not in shared.__dataclass_fields__}, **data}
