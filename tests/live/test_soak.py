"""A short run of the soak benchmark (benchmarks/bench_stream_soak.py runs 10 minutes)."""

from __future__ import annotations

import pytest
from benchmarks.bench_stream_soak import MAX_RSS_GROWTH_MB, TOOLS, run_soak


@pytest.mark.slow
def test_short_soak_three_clients():
    r = run_soak(15.0)
    assert r["errors"] == []
    assert r["balance_ok"]  # sent + dropped = produced, every connection
    assert r["stays"]["produced"] == r["stays"]["sent"] == r["stays"]["received"] \
        == r["produced_total"] == len(TOOLS) * r["frames"]
    assert r["stays"]["dropped"] == 0
    assert r["slow"]["dropped"] > 0 and r["slow"]["received"] == r["slow"]["sent"]
    assert r["rejoins"]["sessions"] >= 5 and r["rejoins"]["matched"] == r["rejoins"]["sessions"]
    assert r["rss_growth_mb"] <= MAX_RSS_GROWTH_MB
    assert r["ok"]
