import numpy as np
import pytest
from scipy import stats

from opticnav.evaluation.stats import STAT_KEYS, describe, f_test, t_test


def test_describe_against_numpy():
    rng = np.random.default_rng(3)
    for n in (2, 5, 101):
        v = rng.normal(1.0, 0.3, n)
        d = describe(v)
        assert tuple(d) == STAT_KEYS
        assert d["n"] == n
        assert d["mean"] == pytest.approx(v.mean())
        assert d["std"] == pytest.approx(np.std(v, ddof=1))
        assert d["rms"] == pytest.approx(np.sqrt(np.mean(v**2)))
        assert d["median"] == pytest.approx(np.median(v))
        assert d["q1"] <= d["median"] <= d["q3"]
        assert d["min"] == v.min() and d["max"] == v.max()


def test_describe_quartiles_analytic():
    d = describe([1, 2, 3, 4, 5])
    assert (d["q1"], d["median"], d["q3"]) == (2.0, 3.0, 4.0)
    assert d["rms"] == pytest.approx(np.sqrt(11.0))


def test_describe_empty_and_nan():
    d = describe([])
    assert d["n"] == 0 and np.isnan(d["mean"])
    d = describe([1.0, np.nan, 3.0])
    assert d["n"] == 2 and d["mean"] == 2.0


def test_t_test_matches_scipy_and_detects_shift():
    rng = np.random.default_rng(1)
    a, b = rng.normal(0, 1, 200), rng.normal(0.5, 1, 150)
    r = t_test(a, b)
    ref = stats.ttest_ind(a, b, equal_var=False)
    assert r.statistic == pytest.approx(ref.statistic) and r.p_value == pytest.approx(ref.pvalue)
    assert r.significant


def test_f_test_analytic_and_calibrated():
    rng = np.random.default_rng(2)
    a, b = rng.normal(0, 2, 300), rng.normal(0, 1, 300)
    r = f_test(a, b)
    assert r.statistic == pytest.approx(a.var(ddof=1) / b.var(ddof=1))
    assert r.significant
    # under the null the p-value is uniform: about alpha of tests reject
    rej = np.mean([f_test(rng.normal(size=30), rng.normal(size=40)).significant
                   for _ in range(2000)])
    assert 0.035 < rej < 0.065


def test_tests_bad_input():
    with pytest.raises(ValueError, match="at least 2"):
        t_test([1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="at least 2"):
        f_test([1.0, 2.0], [np.nan])
