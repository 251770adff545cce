"""The improvement experiment's statistics: Fisher's exact test of two rates."""

import pytest

from ctrl_world_ros.improvement.experiment_statistics import fisher_test


def test_fisher_test_of_a_clear_improvement():
    result = fisher_test((9, 10), (1, 10))
    assert result['difference'] == pytest.approx(0.8)
    assert result['p_value'] < 0.01 and result['p_value_greater'] < result['p_value']
    assert fisher_test((3, 10), (0, 0)) is None
