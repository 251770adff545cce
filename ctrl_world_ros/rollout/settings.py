"""The imagination settings: which world model, sampler, adapter and arm (plain Python).

:class:`ImaginationSettings` holds what builds an imagination session (the world model,
its device and threads, the sampler, the history, the frame fill, the joint-velocity
adapter, the seed, the arm and the chunk length), with the meaning and defaults of the
world-model node's parameters of the same names (``ros.node_config.WorldModelNodeConfig``
has these fields and returns them with ``imagination()``). Every user of imagination
(the node, the open-loop replay, policy evaluation, the improvement loop) builds its
engine from one of these (``rollout.session``). A setting that cannot be used raises
:class:`SetupError` when the session is built.
"""

from dataclasses import dataclass
import difflib
from types import MappingProxyType
from typing import Any, Mapping, Tuple

from ctrl_world_ros.robot.description import RobotDescription
from ctrl_world_ros.robot.validation import is_int


class SetupError(RuntimeError):
    """A node cannot start: a bad parameter value, model, simulator or initial observation."""


IMAGINATION_CHOICES: Mapping[str, Tuple[str, ...]] = MappingProxyType({
    'sampler_preset': ('fast', 'official', 'accurate', 'fidelity'),
    'history_mode': ('stride', 'pose'),
    'frame_fill': ('hold', 'interpolate'),
    'robot_model': ('fr3', 'panda'),
})
"""Allowed values of the imagination settings that take one of a fixed set."""

AUTO_PREFIX = 'auto'
"""``joint_prefix`` value meaning '<robot_model>_' (e.g. 'fr3_')."""


def fail(name: str, value: Any, expected: str) -> None:
    """Raise the ValueError of a bad parameter value (quoting the value)."""
    raise ValueError(f'parameter {name} must be {expected}, got {value!r}')


def check_choice(name: str, value: Any, allowed: Tuple[str, ...]) -> None:
    """Refuse a value outside ``allowed``, naming the closest allowed value."""
    if value not in allowed:
        close = difflib.get_close_matches(str(value), allowed, n=1)
        hint = f'; did you mean {close[0]!r}?' if close else ''
        raise ValueError(f'parameter {name} must be one of {allowed}, got {value!r}{hint}')


def check_joint_prefix(prefix: str) -> None:
    """Refuse a joint prefix other than 'auto', '' or letters, digits and underscores."""
    if prefix != AUTO_PREFIX and prefix and not (
            prefix.replace('_', 'a').isalnum() and not prefix[0].isdigit()):
        fail('joint_prefix', prefix,
             "'auto', '' or letters, digits and underscores (e.g. 'panda_')")


def resolve_joint_prefix(robot_model: str, prefix: str) -> str:
    """Return the joint prefix with 'auto' resolved to '<robot_model>_'."""
    return f'{robot_model}_' if prefix == AUTO_PREFIX else prefix


SIMULATOR_ADAPTER = 'reference'
"""The adapter of imagined simulator scenes (policy evaluation, the improvement loop): the
reference tracking model, which the simulator's arm follows, so the imagined joints are
the ones the simulator would report for the same commands."""


@dataclass(frozen=True)
class ImaginationSettings:
    """What builds an imagination session; each field means the node parameter's.

    Attributes:
        model: a config name ('default' = the shipped model), 'random:NAME' (random
            weights) or a checkpoint folder.
        device: torch device of the model.
        torch_threads: torch CPU threads (0 = torch default).
        sampler_preset: diffusion sampler preset of latent models.
        steps: sampler steps (0 = the preset's).
        guidance: classifier-free guidance weight, >= 1 (0 = the preset's).
        history_mode: 'stride' or 'pose'.
        frame_fill: 'hold' or 'interpolate'.
        adapter: joint-velocity -> joint-position adapter spec (default
            'impedance_history': the impedance model given the last commands and joints).
        seed: random seed (of the rollout, and of random weights).
        robot_model: 'fr3' or 'panda'.
        joint_prefix: joint and link name prefix ('auto' = '<robot_model>_').
        chunk_steps: control steps per predicted chunk.

    Raises:
        ValueError: on construction, quoting a bad value.

    """

    model: str = 'default'
    device: str = 'cpu'
    torch_threads: int = 0
    sampler_preset: str = 'fast'
    steps: int = 0
    guidance: float = 0.0
    history_mode: str = 'stride'
    frame_fill: str = 'hold'
    adapter: str = 'impedance_history'
    seed: int = 0
    robot_model: str = 'fr3'
    joint_prefix: str = AUTO_PREFIX
    chunk_steps: int = 15

    def __post_init__(self):
        """Validate every field."""
        for name, allowed in IMAGINATION_CHOICES.items():
            check_choice(name, getattr(self, name), allowed)
        if not isinstance(self.model, str) or not self.model.strip():
            fail('model', self.model, "a config name (e.g. 'default') or a checkpoint folder")
        if not isinstance(self.device, str) or not self.device.strip():
            fail('device', self.device, "a torch device such as 'cpu' or 'cuda'")
        if not isinstance(self.adapter, str) or not self.adapter.strip():
            fail('adapter', self.adapter, "an adapter spec such as 'tracking' or 'official:PATH'")
        for name in ('torch_threads', 'steps', 'seed'):
            value = getattr(self, name)
            if not is_int(value) or value < 0:
                fail(name, value, 'an integer >= 0')
        if not is_int(self.chunk_steps) or self.chunk_steps < 1:
            fail('chunk_steps', self.chunk_steps, 'an integer >= 1')
        if isinstance(self.guidance, bool) or not isinstance(self.guidance, (int, float)) \
                or (self.guidance != 0.0 and not self.guidance >= 1.0):
            fail('guidance', self.guidance, "0 (the preset's) or a weight >= 1")
        check_joint_prefix(self.joint_prefix)

    @property
    def resolved_joint_prefix(self) -> str:
        """Return the joint prefix with 'auto' resolved to '<robot_model>_'."""
        return resolve_joint_prefix(self.robot_model, self.joint_prefix)

    def robot_description(self) -> RobotDescription:
        """Return the arm description of the settings."""
        return RobotDescription(model=self.robot_model, joint_prefix=self.resolved_joint_prefix)
