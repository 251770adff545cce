"""Checks of configuration values shared by every layer (plain Python).

:func:`check_int` refuses a setting that is not a whole number at or above a minimum
(a bool is not one), :func:`check_range` one outside a closed interval, and
:class:`PositiveFields` validates a config dataclass whose every field is a positive
number; each with the message every config of the package gives.
"""

from dataclasses import fields
import math
from typing import Any


def is_int(value: Any) -> bool:
    """Return whether ``value`` is an int (a bool is not)."""
    return isinstance(value, int) and not isinstance(value, bool)


def check_int(name: str, value: Any, minimum: int, kind: str = 'an int') -> None:
    """Raise ValueError unless ``value`` is an int (not a bool) >= ``minimum``.

    The message reads '<name> must be <kind> >= <minimum>, got <value!r>'.
    """
    if not is_int(value) or value < minimum:
        raise ValueError(f'{name} must be {kind} >= {minimum}, got {value!r}')


def check_range(name: str, value: Any, low: float, high: float, unit: str = '') -> None:
    """Raise ValueError unless ``low <= value <= high`` (NaN is outside).

    The message reads '<name> must be in [<low>, <high>]<unit>, got <value!r>', the bounds
    written as ``%g`` (0.0 as '0') and ``unit`` with its leading space (e.g. ' m').
    """
    if not low <= value <= high:
        raise ValueError(f'{name} must be in [{low:g}, {high:g}]{unit}, got {value!r}')


class PositiveFields:
    """Base of a config dataclass whose every field must be a positive finite number.

    Its ``__post_init__`` refuses a field that is not an int or a float (a bool is not
    one), not finite or not > 0: '<name> must be a positive number, got <value!r>'.
    """

    def __post_init__(self) -> None:
        """Validate that every field is a positive finite number."""
        for item in fields(self):
            value = getattr(self, item.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value > 0):
                raise ValueError(f'{item.name} must be a positive number, got {value!r}')
