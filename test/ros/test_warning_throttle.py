"""Tests of the throttle of repeated warnings (plain Python, no ROS graph)."""

from ctrl_world_ros.ros.warning_throttle import WarningThrottle


def test_warning_throttle_counts_repeats_and_loses_none():
    now = [0.0]
    lines = []
    throttle = WarningThrottle(lines.append, interval_s=1.0, clock=lambda: now[0])
    for _ in range(5):
        throttle.warn('full', 'queue full')
    assert lines == ['queue full']
    now[0] = 2.0
    throttle.flush()
    assert lines[-1].startswith('4 more like this')
    throttle.warn('full', 'queue full')  # within 1 s of the flush: counted
    now[0] = 3.5
    throttle.warn('full', 'queue full')
    assert lines[-1] == 'queue full (1 more like this in the last 1 s)'
