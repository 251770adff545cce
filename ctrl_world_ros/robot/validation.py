"""Checks of configuration values shared by every layer (plain Python).

:func:`check_int` refuses a setting that is not a whole number at or above a minimum
(a bool is not one), with the message every config of the package gives.
"""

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
