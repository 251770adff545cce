"""The statistics of the improvement experiment: success rates and Fisher's exact test."""

from typing import Optional, Tuple

from scipy import stats

from ctrl_world_ros.evaluation.ranking import wilson_interval

TEST_NAME = "Fisher's exact test (scipy.stats.fisher_exact), two-sided"
"""The significance test of the experiment's report."""


def success_rate(successes: int, trials: int) -> dict:
    """Return the rate (None without trials), the counts and the 95 % Wilson interval."""
    low, high = wilson_interval(successes, trials)
    return {'rate': successes / trials if trials else None, 'successes': successes,
            'n': trials, 'ci95': [low, high]}


def fisher_test(after: Tuple[int, int], before: Tuple[int, int]) -> Optional[dict]:
    """Return Fisher's exact test of two (successes, trials) rates, or None without trials.

    ``p_value`` is two-sided; ``p_value_greater`` tests after > before (one-sided).
    """
    (a_hits, a_total), (b_hits, b_total) = after, before
    if not a_total or not b_total:
        return None
    table = [[a_hits, a_total - a_hits], [b_hits, b_total - b_hits]]
    two_sided = stats.fisher_exact(table, alternative='two-sided')
    greater = stats.fisher_exact(table, alternative='greater')
    return {'test': TEST_NAME, 'difference': a_hits / a_total - b_hits / b_total,
            'p_value': float(two_sided.pvalue), 'p_value_greater': float(greater.pvalue)}
