"""The reference simulator's vocabulary: colours, table geometry, the scene's inventory.

Pure data (no MuJoCo), so that the policies and their evaluation can name the simulator's
colours and read a :class:`SceneSpec` without the ``sim`` extra;
:mod:`ctrl_world_ros.sim.scene` builds the MJCF from a :class:`SceneSpec`.

World frame = robot base frame (``<prefix>link0``); the table top is the plane z = 0.
Units: metres, kilograms, seconds.
"""

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Tuple

from ctrl_world_ros.robot.description import DROID_CONTROL_HZ, RobotDescription
from ctrl_world_ros.robot.validation import check_range

TABLE_TOP_Z = 0.0
"""Height of the table top in the base frame, m."""

TABLE_EXTENT = ((-0.25, 1.05), (-0.75, 0.75))
"""Table top (x range, y range) in the base frame, m."""

FLOOR_Z = -0.75
"""Height of the floor (inactive objects are parked on it, under the table), m."""

COLORS = MappingProxyType({
    'red': (0.85, 0.12, 0.10, 1.0),
    'green': (0.15, 0.65, 0.20, 1.0),
    'blue': (0.12, 0.30, 0.85, 1.0),
    'yellow': (0.95, 0.80, 0.10, 1.0),
    'orange': (0.95, 0.50, 0.10, 1.0),
    'white': (0.92, 0.92, 0.90, 1.0),
    'purple': (0.50, 0.20, 0.65, 1.0),
    'cyan': (0.10, 0.75, 0.72, 1.0),
})
"""Named RGBA colours of objects and markers."""

BLOCK_COLORS = ('red', 'green', 'blue', 'yellow')
"""Colours of the blocks that the base tasks draw."""

NOVEL_BLOCK_COLORS = ('cyan',)
"""Colours of blocks in the default inventory that the base tasks never draw (only the
``pick_place_unseen`` task does). Cyan's hue (177 deg) is over 50 deg from green's and
blue's, so the colour segmentation of the base colours is unchanged by it."""

BLOCK_SIZES = MappingProxyType({'small': 0.04, 'large': 0.055})
"""Edge lengths of the blocks in the default inventory, m."""

_BLOCK_DENSITY = 600.0
"""Density of the blocks (wood-like), kg/m^3."""


@dataclass(frozen=True)
class BlockSpec:
    """A cube on the table.

    Attributes:
        name: body name, e.g. 'red_block_small'.
        color: a key of :data:`COLORS`.
        size: edge length, m.

    """

    name: str
    color: str
    size: float

    def __post_init__(self) -> None:
        """Validate the colour and size."""
        if self.color not in COLORS:
            raise ValueError(f'unknown block colour {self.color!r} (choices: {sorted(COLORS)})')
        check_range('block size', self.size, 0.01, 0.08, ' m')

    @property
    def mass(self) -> float:
        """Return the mass, kg (wood-like density)."""
        return _BLOCK_DENSITY * self.size ** 3


def default_blocks() -> Tuple[BlockSpec, ...]:
    """Return the default block inventory: BLOCK_COLORS and NOVEL_BLOCK_COLORS, both sizes.

    Blocks that an episode does not use are parked under the table, without contacts.
    """
    return tuple(BlockSpec(f'{color}_block_{label}', color, size)
                 for color in BLOCK_COLORS + NOVEL_BLOCK_COLORS
                 for label, size in BLOCK_SIZES.items())


@dataclass(frozen=True)
class SceneSpec:
    """What the generated scene holds.

    Attributes:
        description: the arm (model, joint and link name prefix).
        physics_substeps: physics steps per 15 Hz control step (timestep 1 / (15 n) s).
        blocks: the block inventory.
        bowl_inner_radius: inner radius of the bowl, m.
        bowl_height: height of the bowl's wall, m.
        towel_size: (x, y) size of the towel, m.
        region_size: edge of the square region marker, m.
        exterior_fovy: vertical field of view of the exterior cameras, degrees.
        wrist_fovy: vertical field of view of the wrist camera, degrees.
        render_width: largest image width to render, pixels (offscreen buffer).
        render_height: largest image height to render, pixels (offscreen buffer).

    """

    description: RobotDescription = field(default_factory=RobotDescription)
    physics_substeps: int = 32
    blocks: Tuple[BlockSpec, ...] = field(default_factory=default_blocks)
    bowl_inner_radius: float = 0.08
    bowl_height: float = 0.05
    towel_size: Tuple[float, float] = (0.20, 0.15)
    region_size: float = 0.12
    exterior_fovy: float = 62.0
    wrist_fovy: float = 75.0
    render_width: int = 640
    render_height: int = 480

    def __post_init__(self) -> None:
        """Validate the fields."""
        if not isinstance(self.description, RobotDescription):
            raise ValueError(f'description must be a RobotDescription, got {self.description!r}')
        if not isinstance(self.physics_substeps, int) or not 4 <= self.physics_substeps <= 256:
            raise ValueError(
                f'physics_substeps must be an int in [4, 256], got {self.physics_substeps!r}')
        names = [block.name for block in self.blocks]
        if len(set(names)) != len(names):
            raise ValueError(f'block names must be unique, got {names}')
        if not self.blocks:
            raise ValueError('the scene needs at least one block')
        for name in ('bowl_inner_radius', 'bowl_height', 'region_size'):
            check_range(name, getattr(self, name), 0.01, 0.3, ' m')
        if len(self.towel_size) != 2 or not all(0.05 <= s <= 0.5 for s in self.towel_size):
            raise ValueError(f'towel_size must be two sizes in [0.05, 0.5] m, got '
                             f'{self.towel_size!r}')
        for name in ('exterior_fovy', 'wrist_fovy'):
            check_range(name, getattr(self, name), 10.0, 150.0, ' degrees')
        for name in ('render_width', 'render_height'):
            value = getattr(self, name)
            if not isinstance(value, int) or not 16 <= value <= 4096:
                raise ValueError(f'{name} must be an int in [16, 4096], got {value!r}')

    @property
    def timestep(self) -> float:
        """Return the physics timestep, s."""
        return 1.0 / (DROID_CONTROL_HZ * self.physics_substeps)
