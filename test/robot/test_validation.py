"""Tests of the configuration checks every layer shares (ctrl_world_ros.robot.validation)."""

from dataclasses import dataclass
import math

import pytest

from ctrl_world_ros.robot.validation import check_int, check_range, is_int, PositiveFields


def test_is_int_refuses_bools_and_floats():
    assert is_int(3) and is_int(-1)
    assert not is_int(True) and not is_int(3.0) and not is_int('3')


def test_check_int_message():
    check_int('steps', 1, 1)
    with pytest.raises(ValueError, match=r'^steps must be an int >= 1, got 0$'):
        check_int('steps', 0, 1)
    with pytest.raises(ValueError, match=r'^seed must be an integer >= 0, got True$'):
        check_int('seed', True, 0, 'an integer')


def test_check_range_is_closed_and_writes_its_bounds_as_g():
    check_range('roll', 0.0, 0.0, 45.0)
    check_range('roll', 45.0, 0.0, 45.0)
    with pytest.raises(ValueError, match=r'^roll must be in \[0, 45\] deg, got 45\.5$'):
        check_range('roll', 45.5, 0.0, 45.0, ' deg')
    with pytest.raises(ValueError, match=r'^gripper must be in \[0, 1\], got nan$'):
        check_range('gripper', math.nan, 0.0, 1.0)
    with pytest.raises(ValueError, match=r'^margin must be in \[-0\.1, 0\.1\] m, got -1$'):
        check_range('margin', -1, -0.1, 0.1, ' m')


@dataclass(frozen=True)
class _Gains(PositiveFields):
    gain: float = 1.0
    steps: int = 3


def test_positive_fields_validates_every_field():
    assert _Gains() == _Gains(1.0, 3)
    for value in (0.0, -1.0, math.inf, math.nan, True, '1', None):
        with pytest.raises(ValueError, match=r'^gain must be a positive number, got '):
            _Gains(gain=value)
    with pytest.raises(ValueError, match=r'^steps must be a positive number, got 0$'):
        _Gains(steps=0)
