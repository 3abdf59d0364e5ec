"""Descriptive statistics of the study's tables, and the tests between detectors.

Every table in the method reports n, mean, std, rms, min, q1, median, q3, max of a
distance in mm. ``std`` is the sample standard deviation (ddof=1) as MATLAB's
``std``; quartiles are numpy's linear interpolation (type 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STAT_KEYS = ("n", "mean", "std", "rms", "min", "q1", "median", "q3", "max")


def describe(values) -> dict[str, float]:
    """n, mean, std (ddof=1), rms, min, q1, median, q3, max of the finite values.

    An empty input gives n = 0 and NaN for the rest (a table row that says so).
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"n": 0, **{k: float("nan") for k in STAT_KEYS[1:]}}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {
        "n": n,
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if n > 1 else float("nan"),
        "rms": float(np.sqrt(np.mean(v * v))),
        "min": float(v.min()),
        "q1": float(q1),
        "median": float(med),
        "q3": float(q3),
        "max": float(v.max()),
    }


@dataclass(frozen=True)
class TestResult:
    """A two-sample test: statistic, p-value, degrees of freedom, the decision at alpha."""

    name: str
    statistic: float
    p_value: float
    df: tuple[float, ...]
    alpha: float

    @property
    def significant(self) -> bool:
        return bool(self.p_value < self.alpha)

    def as_dict(self) -> dict:
        return {"test": self.name, "statistic": self.statistic, "p_value": self.p_value,
                "df": list(self.df), "alpha": self.alpha, "significant": self.significant}


def _clean(x, name):
    v = np.asarray(x, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size < 2:
        raise ValueError(f"{name}: a test needs at least 2 finite values, got {v.size}")
    return v


def t_test(a, b, *, equal_var: bool = False, alpha: float = 0.05) -> TestResult:
    """Two-sample t-test of the means (Welch's by default; Student's with equal_var)."""
    a, b = _clean(a, "a"), _clean(b, "b")
    from scipy import stats  # here: scipy.stats costs a second of import to every command

    r = stats.ttest_ind(a, b, equal_var=equal_var)
    df = float(r.df)
    return TestResult("welch_t" if not equal_var else "student_t", float(r.statistic),
                      float(r.pvalue), (df,), alpha)


def f_test(a, b, *, alpha: float = 0.05) -> TestResult:
    """Two-sided F-test of equal variances (as MATLAB's vartest2): F = var(a) / var(b)."""
    a, b = _clean(a, "a"), _clean(b, "b")
    F = float(a.var(ddof=1) / b.var(ddof=1))
    d1, d2 = a.size - 1, b.size - 1
    from scipy import stats

    cdf = stats.f.cdf(F, d1, d2)
    p = float(min(1.0, 2 * min(cdf, 1 - cdf)))
    return TestResult("f_variance", F, p, (float(d1), float(d2)), alpha)
