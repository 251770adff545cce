"""Instructions of the simulator's tasks: what they ask for, table-driven from the templates.

:func:`parse_instruction` gives the task, the target colour, the goal and a referring
relation ('left', 'larger', ...) from the task templates of :mod:`ctrl_world_ros.sim.tasks`
(:mod:`ctrl_world_ros.policies.referring` resolves the relations); :func:`object_color`
names the colour an object is seen by.
"""

from dataclasses import dataclass
import re
from types import MappingProxyType
from typing import Mapping, Tuple

from ctrl_world_ros.sim.tasks import SIDES, SIZES, TASKS
from ctrl_world_ros.sim.vocabulary import COLORS, NOVEL_BLOCK_COLORS

OBJECT_COLORS: Mapping[str, str] = MappingProxyType({
    'bowl': 'white', 'towel': 'purple', 'region': 'orange'})
"""Colour (a key of :data:`ctrl_world_ros.sim.vocabulary.COLORS`) of each non-block object."""

GOAL_KINDS: Mapping[str, str] = MappingProxyType({
    'pick_place': 'bowl', 'place_on_towel': 'towel', 'push_to_region': 'region',
    'stack': 'block', 'pick_place_spatial': 'bowl', 'pick_place_size': 'bowl',
    'pick_place_unseen': 'bowl'})
"""What the goal of each task is: an object name, or 'block' (another block)."""

BLOCK_GOAL = 'block'


@dataclass(frozen=True)
class ParsedInstruction:
    """What an instruction asks for.

    Attributes:
        task: the task whose template matched (a key of ``sim.tasks.TASKS``; an
            instruction of ``pick_place``'s form whose colour is one of
            ``NOVEL_BLOCK_COLORS`` is ``pick_place_unseen``).
        target: colour of the block to move (a key of ``COLORS``); '' when the
            instruction names no colour ('left' / 'right': any block).
        goal: 'bowl', 'towel', 'region' or 'block' (put it on another block).
        goal_color: colour of the goal (the other block's for 'block').
        relation: the referring expression that picks the block among the candidates:
            '' (the colour alone), 'left' / 'right' (the block with the largest /
            smallest base-frame y), 'larger' / 'smaller' (of the blocks of the target
            colour); see :mod:`ctrl_world_ros.policies.referring`.

    """

    task: str
    target: str
    goal: str
    goal_color: str
    relation: str = ''

    @property
    def goal_name(self) -> str:
        """Name the goal is located by: the goal block's colour, or the goal object."""
        return self.goal_color if self.goal == BLOCK_GOAL else self.goal


_PLACEHOLDERS: Mapping[str, str] = MappingProxyType({
    'target': '(?P<target>[a-z]+)', 'goal': '(?P<goal>[a-z]+)',
    'side': '(?P<side>' + '|'.join(SIDES) + ')',
    'size': '(?P<size>' + '|'.join(SIZES) + ')'})

_NOVEL_TASKS: Mapping[str, str] = MappingProxyType({'pick_place': 'pick_place_unseen'})
"""The task an instruction of a base task's form is when it names a novel colour."""


def _template_pattern(template: str) -> 're.Pattern':
    parts = re.split(r'(\{[a-z]+\})', template)
    regex = ''.join(_PLACEHOLDERS[part[1:-1]] if part.startswith('{') else
                    r'\s+'.join(re.escape(word) for word in part.split(' '))
                    for part in parts)
    return re.compile(regex.replace(r'\ ', r'\s+'))


_PATTERNS: Tuple[Tuple[str, 're.Pattern'], ...] = tuple(
    (name, _template_pattern(template)) for name, task in sorted(TASKS.items())
    for template in task.templates)


def parse_instruction(instruction: str) -> ParsedInstruction:
    """Parse an instruction of the simulator's tasks (case and spacing insensitive).

    Raises:
        ValueError: no task template matches, or it names an unknown colour.

    """
    text = ' '.join(str(instruction).lower().replace('.', ' ').split())
    for task, pattern in _PATTERNS:
        match = pattern.fullmatch(text)
        if match is None:
            continue
        groups = match.groupdict()
        target = groups.get('target') or ''
        goal = GOAL_KINDS[task]
        goal_color = groups.get('goal') or OBJECT_COLORS.get(goal, '')
        relation = groups.get('side') or groups.get('size') or ''
        for color in ((target, goal_color) if 'target' in groups else (goal_color,)):
            if color not in COLORS:
                raise ValueError(f'instruction {instruction!r} names an unknown colour '
                                 f'{color!r} (known: {", ".join(sorted(COLORS))})')
        if target in NOVEL_BLOCK_COLORS and task in _NOVEL_TASKS:
            task = _NOVEL_TASKS[task]
        return ParsedInstruction(task, target, goal, goal_color, relation)
    examples = '; '.join(TASKS[name].templates[0] for name in sorted(TASKS))
    raise ValueError(f'cannot parse instruction {instruction!r}: it matches no task template '
                     f'(e.g. {examples})')


def object_color(name: str) -> str:
    """Colour of an object name: a block colour is itself; 'bowl' is 'white', etc."""
    if name in OBJECT_COLORS:
        return OBJECT_COLORS[name]
    if name in COLORS:
        return name
    raise ValueError(f'unknown object {name!r} (a colour of {", ".join(sorted(COLORS))} '
                     f'or one of {", ".join(OBJECT_COLORS)})')
