"""Paired statistics for closed-loop comparisons: two planners run on the same seeds (same true parameters
and noise per trial), so their per-trial totals are compared as paired differences.

``paired_difference(a, b)`` takes the per-trial totals of planner A and planner B on the *same* trials (same
order) and returns the mean difference A - B, its standard error, a percentile-bootstrap 95% interval drawn
from an explicit ``torch.Generator``, and the two-sided paired t-test's p-value (``scipy.stats.ttest_rel``).
``paired_table(totals, against)`` does that for every case against reference cases (a DataFrame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

__all__ = ["PairedStats", "paired_difference", "mean_sem", "paired_table"]


@dataclass(frozen=True)
class PairedStats:
    """A - B on paired trials.

    Attributes:
        n: number of pairs.
        mean_a, mean_b: mean of each sample.
        diff: mean of the differences a_i - b_i (> 0: A collects more reward).
        se: standard error of ``diff`` (sample std of the differences, ddof 1, over sqrt(n)); NaN for n < 2.
        ci_low, ci_high: percentile-bootstrap interval of ``diff`` at ``level`` (resampling pairs); NaN for n < 2.
        level: the interval's coverage (0.95).
        t: the paired t statistic diff / se (NaN when se is 0 or n < 2).
        p_value: two-sided p-value of the paired t-test (scipy.stats.ttest_rel); NaN for n < 2 or when
            every difference is equal.
        n_boot: bootstrap resamples drawn.
    """

    n: int
    mean_a: float
    mean_b: float
    diff: float
    se: float
    ci_low: float
    ci_high: float
    level: float
    t: float
    p_value: float
    n_boot: int

    @property
    def significant(self) -> bool:
        """p < 0.05 (two-sided)."""
        return bool(self.p_value < 0.05)


def mean_sem(x: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (ddof 1) of a sample; the SE is NaN for one value."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"x: expected a non-empty 1-D sample, got shape {a.shape}")
    return float(a.mean()), (float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else math.nan)


def paired_difference(a: Sequence[float], b: Sequence[float], *, generator: torch.Generator | None = None,
                      n_boot: int = 10_000, level: float = 0.95) -> PairedStats:
    """Paired comparison of two planners' per-trial totals on the same trials.

    Args:
        a: (n,) totals of planner A, trial i of A paired with trial i of B.
        b: (n,) totals of planner B.
        generator: the bootstrap's randomness (default: ``torch.Generator().manual_seed(0)``, so the
            interval is reproducible); the global RNG is never used.
        n_boot: bootstrap resamples (>= 100).
        level: coverage of the interval, in (0, 1).

    Raises:
        ValueError: a and b of different lengths, empty, or not finite; bad ``n_boot`` or ``level``.
    """
    from scipy import stats  # noqa: PLC0415 (heavy import, only here)

    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.ndim != 1 or y.ndim != 1 or x.shape != y.shape or x.size == 0:
        raise ValueError(f"a, b: expected two 1-D samples of the same non-zero length (paired trials), got "
                         f"shapes {x.shape} and {y.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("a, b: expected finite totals (a NaN total means a trial did not finish)")
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 100:
        raise ValueError(f"n_boot: expected an integer >= 100, got {n_boot!r}")
    if not (0.0 < level < 1.0):
        raise ValueError(f"level: expected a number in (0, 1), got {level!r}")
    d = x - y
    n = int(d.size)
    diff = float(d.mean())
    nan = math.nan
    if n < 2:
        return PairedStats(n, float(x.mean()), float(y.mean()), diff, nan, nan, nan, level, nan, nan, n_boot)
    se = float(d.std(ddof=1) / math.sqrt(n))
    if se > 0:
        t = diff / se
        p = float(stats.ttest_rel(x, y).pvalue)
    else:
        t, p = nan, nan
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    idx = torch.randint(0, n, (n_boot, n), generator=g).numpy()
    boot = np.sort(d[idx].mean(axis=1))
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return PairedStats(n, float(x.mean()), float(y.mean()), diff, se, float(lo), float(hi), level, t, p, n_boot)


def paired_table(totals: Mapping[str, Sequence[float]], against: Sequence[str], *,
                 generator: torch.Generator | None = None, n_boot: int = 10_000):
    """Every case's mean and its paired differences to reference cases, as a pandas DataFrame.

    Args:
        totals: per-trial totals by case label, every sample on the same trials in the same order (paired
            seeds); a case of another length than its reference gets no difference to it (NaN), never an
            unpaired one.
        against: labels of the reference cases (those present in ``totals``); each case other than the
            reference gets ``diff``, ``se``, ``ci_low``, ``ci_high``, ``p`` and ``better`` (trials in which the
            case collected more reward) against each of them, as columns ``<stat>_vs_<reference>``.
        generator: the bootstrap's randomness (default: ``paired_difference``'s seed 0 for every pair).
        n_boot: bootstrap resamples per pair.

    Returns:
        One row per case in the order of ``totals``: ``case``, ``trials``, ``mean``, ``sem`` and the
        difference columns.
    """
    import pandas as pd  # noqa: PLC0415 (heavy import, only here)

    if not isinstance(totals, Mapping) or not totals:
        raise ValueError("totals: expected a non-empty mapping of case label -> per-trial totals")
    refs = [r for r in against if r in totals]
    rows = []
    for label, tot in totals.items():
        x = np.asarray(tot, dtype=np.float64)
        m, se = mean_sem(x)
        row: dict = {"case": label, "trials": int(x.size), "mean": m, "sem": se}
        for ref in refs:
            y = np.asarray(totals[ref], dtype=np.float64)
            keys = ("diff", "se", "ci_low", "ci_high", "p", "better")
            if ref == label or y.shape != x.shape:
                row.update({f"{k}_vs_{ref}": math.nan for k in keys})
                continue
            st = paired_difference(x, y, generator=generator, n_boot=n_boot)
            row.update({f"diff_vs_{ref}": st.diff, f"se_vs_{ref}": st.se, f"ci_low_vs_{ref}": st.ci_low,
                        f"ci_high_vs_{ref}": st.ci_high, f"p_vs_{ref}": st.p_value,
                        f"better_vs_{ref}": int((x > y).sum())})
        rows.append(row)
    return pd.DataFrame(rows)
