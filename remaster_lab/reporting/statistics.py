"""
The statistics every report of the lab uses: the paper's final success rate (the last 1,000
episodes of a phase), mean and S.E.M. over seeds, a trailing moving average, and the two tests
behind the claims (an exact Mann-Whitney U test between variants, a paired t-test within seeds).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from scipy.stats import mannwhitneyu, ttest_rel

#: Episodes at the end of a phase over which its final success rate is taken (the paper's).
FINAL_EPISODES = 1000


def final_success(success: Sequence[float] | np.ndarray, last: int = FINAL_EPISODES) -> float:
    """
    The final success rate: the mean success (0/1) over the last ``last`` episodes (all of them if
    there are fewer); NaN if there is none.

    :param success: Per-episode success of one phase, in order.
    :param last: Episodes at the end that count (the paper: 1,000).
    """
    if last < 1:
        raise ValueError(f"last must be >= 1, got {last}")
    success = np.asarray(success)
    return float(np.mean(success[-last:])) if len(success) else math.nan


def final_success_by_phase(log: Mapping[str, np.ndarray], last: int = FINAL_EPISODES) -> dict[int, float]:
    """:func:`final_success` of every phase of an episode log (``read_episode_log``: its ``phase``
    and ``success`` columns, in episode order)."""
    phases = np.asarray(log["phase"])
    success = np.asarray(log["success"])
    return {int(phase): final_success(success[phases == phase], last) for phase in np.unique(phases)}


def mean_sem(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean, S.E.M. (NaN for one value) and count of the finite values, e.g. one per seed."""
    finite = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if len(finite) == 0:
        return math.nan, math.nan, 0
    sem = float(np.std(finite, ddof=1) / math.sqrt(len(finite))) if len(finite) > 1 else math.nan
    return float(np.mean(finite)), sem, len(finite)


#: A claimed difference counts as shown where its two-sided test gives p below this.
SIGNIFICANCE = 0.05


def rank_test(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Two-sided exact Mann-Whitney U test of two independent samples (e.g. one value per seed of
    two variants; scipy); ``None`` without a value on either side. With 4 seeds a side its p can go
    down to 0.029, with 6 to 0.0022."""
    if not len(a) or not len(b):
        return None
    return float(mannwhitneyu(a, b, alternative="two-sided", method="exact").pvalue)


def paired_test(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Two-sided paired t-test of two measurements of the same seeds, in the same order (scipy);
    ``None`` under two pairs, or where every difference is the same (no spread to test). A paired
    t-test, not Wilcoxon's signed-rank test, because the exact signed-rank test cannot go below
    p = 0.125 with 4 pairs."""
    if len(a) != len(b):
        raise ValueError(f"a paired test needs as many values on each side, got {len(a)} and {len(b)}")
    differences = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if len(differences) < 2 or np.ptp(differences) == 0:
        return None
    return float(ttest_rel(a, b).pvalue)


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start)."""
    values = np.asarray(values, dtype=np.float64)
    cumulative = np.concatenate([[0.0], np.cumsum(values)])
    index = np.arange(1, len(values) + 1)
    start = np.maximum(index - window, 0)
    return (cumulative[index] - cumulative[start]) / (index - start)
