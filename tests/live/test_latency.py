"""LatencyStats: histogram percentiles against numpy's on the same samples."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.live.latency import BIN_MS, LatencyStats


def test_percentiles_bound_the_exact_ones_within_a_bin():
    rng = np.random.default_rng(3)
    for samples_ms in (rng.gamma(4.0, 4.0, 5000), rng.uniform(0, 50, 37), np.full(10, 12.34)):
        st = LatencyStats()
        for v in samples_ms:
            st.add(v / 1000)
        for q in (50, 95, 99):
            exact = np.percentile(samples_ms, q, method="inverted_cdf")
            got = st.percentile_ms(q)
            assert exact - 1e-9 <= got <= exact + BIN_MS + 1e-9, (q, exact, got)
        assert st.count == len(samples_ms)
        assert st.mean_ms == pytest.approx(samples_ms.mean())
        assert st.max_ms == pytest.approx(samples_ms.max())


def test_overflow_and_empty_and_bad_input():
    st = LatencyStats()
    assert np.isnan(st.percentile_ms(95)) and np.isnan(st.mean_ms)
    st.add(0.010)
    st.add(5.0)  # beyond the 2 s range: reported as the largest sample
    assert st.percentile_ms(99) == pytest.approx(5000.0)
    assert st.percentile_ms(50) == pytest.approx(10.0 + BIN_MS)
    with pytest.raises(ValueError, match="latency_s"):
        st.add(float("nan"))
    with pytest.raises(ValueError, match="q"):
        st.percentile_ms(101)
