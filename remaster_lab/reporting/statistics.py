"""
The statistics every report of the lab uses: the paper's final success rate (the last 1,000
episodes of a phase), mean and S.E.M. over seeds, a trailing moving average, and the two tests
behind the claims (an exact Mann-Whitney U test between variants, exact under ties too, a paired t-test
within seeds).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from scipy.stats import mannwhitneyu, rankdata, ttest_rel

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


#: Arrangements of two tied samples up to which :func:`rank_test` enumerates them all (C(12, 6) = 924
#: for 6 seeds a side, C(20, 10) = 184,756 for 10; C(40, 20) ~ 1.4e11 for the paper's 20).
EXACT_ARRANGEMENTS = 200_000
#: Seeded random arrangements beyond that (a Monte Carlo estimate of the same p-value).
RESAMPLES = 100_000


def rank_test(a: Sequence[float], b: Sequence[float]) -> float | None:
    """
    Two-sided exact Mann-Whitney U test of two independent samples (e.g. one value per seed of two
    variants; scipy); ``None`` without a value on either side. With 4 seeds a side its p can go down to
    0.029, with 6 to 0.0022.

    With ties (seeds that end at the same success, common at 1,000 episodes' resolution), scipy's exact
    distribution of U, which assumes none, gives a wrong p-value; the test is then the permutation
    distribution of the rank sum given the ties (mid-ranks), over every arrangement of the values into
    the two samples (up to ``EXACT_ARRANGEMENTS``; beyond, ``RESAMPLES`` seeded random ones).
    """
    if not len(a) or not len(b):
        return None
    values = np.concatenate([np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)])
    if len(np.unique(values)) == len(values):
        return float(mannwhitneyu(a, b, alternative="two-sided", method="exact").pvalue)
    ranks, n_a = rankdata(values), len(a)
    if math.comb(len(values), n_a) <= EXACT_ARRANGEMENTS:
        firsts = np.array(list(itertools.combinations(range(len(values)), n_a)))
    else:
        rng = np.random.default_rng(0)
        firsts = np.array([rng.permutation(len(values))[:n_a] for _ in range(RESAMPLES)])
    sums, observed = ranks[firsts].sum(axis=1), ranks[:n_a].sum()  # mid-ranks: sums are exact halves
    return float(min(1.0, 2 * min(np.mean(sums <= observed), np.mean(sums >= observed))))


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
