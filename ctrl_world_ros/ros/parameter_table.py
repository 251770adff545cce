"""A frozen dataclass of node settings as a ROS parameter table (no rclpy).

Each field made with :func:`param` is one ROS parameter, its description the parameter
description. :class:`ParameterTable` gives the table views every node uses (build from /
convert to parameter values, names, descriptions, defaults, choices, the generated
``config/<NODE_NAME>.yaml`` and ``msg_docs/<NODE_NAME>.md`` table);
:func:`coerce_parameters` turns the values ROS gives (ints for doubles, empty byte arrays
for empty lists) into the fields' types.
"""

from dataclasses import field, fields, replace
import math
import textwrap
from types import MappingProxyType
import typing
from typing import Any, ClassVar, Dict, Mapping, Optional, Tuple

import yaml

from ctrl_world_ros.rollout.settings import check_choice, fail


def param(default: Any, description: str) -> Any:
    """Return a dataclass field that is one ROS parameter: its default and description."""
    return field(default=default, metadata={'description': description})


class ParameterTable:
    """A frozen dataclass of node settings as a ROS parameter table (a mixin of the configs).

    Each field is one parameter, made with :func:`param` (its description is the parameter
    description). This gives the table views every node uses: build from / convert to
    parameter values, names, descriptions, defaults, choices, and the generated
    ``config/<NODE_NAME>.yaml`` and ``msg_docs/<NODE_NAME>.md`` table.
    """

    NODE_NAME: ClassVar[str] = ''
    """The node's default name (the YAML file's top-level key)."""
    TITLE: ClassVar[str] = ''
    """The node's name in prose, e.g. 'world-model node'."""
    CHOICES: ClassVar[Mapping[str, Tuple[str, ...]]] = MappingProxyType({})
    """Allowed values of the string parameters that take one of a fixed set."""
    DYNAMIC: ClassVar[Tuple[str, ...]] = ()
    """Parameters that may change while the node runs (all others are read-only)."""

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any]) -> 'ParameterTable':
        """Build from parameter values by name; unknown names raise ValueError."""
        known = cls.parameter_names()
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f'unknown {cls.TITLE} parameters {unknown}; known: '
                             f'{list(known)}')
        return cls(**dict(values))

    def to_parameters(self) -> Dict[str, Any]:
        """Return the parameter values by name (tuples as lists, as ROS and YAML hold them)."""
        return {item.name: list(value) if isinstance(value, tuple) else value
                for item in fields(self) for value in (getattr(self, item.name),)}

    def with_parameters(self, values: Mapping[str, Any]) -> 'ParameterTable':
        """Return a copy with some parameters changed (validated again)."""
        unknown = sorted(set(values) - set(self.parameter_names()))
        if unknown:
            raise ValueError(f'unknown {self.TITLE} parameters {unknown}')
        return replace(self, **dict(values))

    @classmethod
    def parameter_names(cls) -> Tuple[str, ...]:
        """Return every parameter name, in declaration order."""
        return tuple(item.name for item in fields(cls))

    @classmethod
    def parameter_descriptions(cls) -> Dict[str, str]:
        """Return parameter name -> description."""
        return {item.name: item.metadata['description'] for item in fields(cls)}

    @classmethod
    def parameter_defaults(cls) -> Dict[str, Any]:
        """Return parameter name -> default value (tuples as lists)."""
        return cls().to_parameters()

    @classmethod
    def parameter_choices(cls, name: str) -> Optional[Tuple[str, ...]]:
        """Return the allowed values of parameter ``name``, or None when it is free-form."""
        return cls.CHOICES.get(name)

    @classmethod
    def parameters_yaml(cls) -> str:
        """Return the ROS parameters file of the defaults, each with its description as a comment.

        ``config/<NODE_NAME>.yaml`` is this text (the node's test keeps them equal).
        """
        source = cls.__module__.replace('.', '/') + '.py'
        lines = [f'# Parameters of the {cls.TITLE} (defaults). Generated from',
                 f'# {source} ({cls.__name__}); the test',
                 f'# test/ros/test_{cls.NODE_NAME}.py keeps this file and the dataclass equal.',
                 f'# Use: --ros-args --params-file config/{cls.NODE_NAME}.yaml',
                 f'{cls.NODE_NAME}:', '  ros__parameters:']
        descriptions = cls.parameter_descriptions()
        for name, value in cls.parameter_defaults().items():
            for line in textwrap.wrap(descriptions[name], width=84):
                lines.append(f'    # {line}')
            lines.append(f'    {name}: {yaml_value(value)}')
        return '\n'.join(lines) + '\n'

    @classmethod
    def parameters_markdown(cls) -> str:
        """Return the Markdown table of every parameter: name, type, default, description.

        ``msg_docs/<NODE_NAME>.md`` holds this table verbatim (the node's test checks it).
        """
        rows = ['| Parameter | Type | Default | Description |', '|---|---|---|---|']
        defaults = cls.parameter_defaults()
        for item in fields(cls):
            kind = _TYPE_NAMES.get(item.type) or (
                'string[]' if typing.get_args(item.type)[0] is str else 'double[]')
            default = yaml_value(defaults[item.name]).replace('|', '\\|')
            description = item.metadata['description'].replace('|', '\\|')
            rows.append(f'| `{item.name}` | {kind} | `{default}` | {description} |')
        return '\n'.join(rows) + '\n'


def coerce_parameters(config: Any) -> None:
    """Coerce a node config's fields to their ROS parameter types; check its ``CHOICES``.

    A value outside its choices is refused naming the closest allowed one.
    """
    for item in fields(config):
        object.__setattr__(config, item.name,
                           _coerce(item.name, item.type, getattr(config, item.name)))
    for name, allowed in config.CHOICES.items():
        check_choice(name, getattr(config, name), allowed)


def _coerce(name: str, kind: Any, value: Any) -> Any:
    """Return ``value`` as the field's type; ROS gives ints for floats, [] for empty lists."""
    if kind in (str, 'str'):
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)  # '-p model:=7' arrives as an integer
        fail(name, value, 'a string')
    if kind in (bool, 'bool'):
        if isinstance(value, bool):
            return value
        fail(name, value, 'true or false')
    if kind in (int, 'int'):
        if isinstance(value, bool):
            fail(name, value, 'an integer')
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, int):
            return value
        fail(name, value, 'an integer')
    if kind in (float, 'float'):
        if isinstance(value, (int, float)) and not isinstance(value, bool) \
                and math.isfinite(value):
            return float(value)
        fail(name, value, 'a finite number')
    element = typing.get_args(kind)[0]  # Tuple[str, ...] or Tuple[float, ...]
    if value is None or (isinstance(value, (bytes, bytearray)) and not value):
        return ()  # an empty list arrives as an empty byte array, or unset from a YAML file
    if not isinstance(value, (list, tuple)):
        fail(name, value, f'a list of {element.__name__}')
    items = []
    for item in value:
        if element is str and isinstance(item, str):
            items.append(item)
        elif element is float and isinstance(item, (int, float)) \
                and not isinstance(item, bool):
            items.append(float(item))
        else:
            fail(name, value, f'a list of {element.__name__}')
    return tuple(items)


_TYPE_NAMES = MappingProxyType({str: 'string', int: 'integer', float: 'double', bool: 'bool'})


def yaml_value(value: Any, width: int = 1000) -> str:
    """Return ``value`` as one YAML flow value (lines wrapped at ``width`` characters)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=width).strip()
    return text[:-len('...')].strip() if text.endswith('...') else text
