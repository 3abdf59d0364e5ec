"""Latency percentiles in bounded memory: a histogram of 0.1 ms bins up to 2 s.

``LatencyStats.add(seconds)``; ``percentile_ms(95)`` is exact to the bin width
(the upper edge of the bin holding the percentile, so never optimistic); samples
above the range count in an overflow bin reported as the largest sample.
Memory does not grow with the stream's length (a service runs for hours).
"""

from __future__ import annotations

import math

import numpy as np

BIN_MS = 0.1
RANGE_MS = 2000.0


class LatencyStats:
    def __init__(self):
        self._bins = np.zeros(int(RANGE_MS / BIN_MS) + 1, np.int64)  # the last one: overflow
        self.count = 0
        self.total_ms = 0.0
        self.max_ms = float("nan")

    def add(self, latency_s: float) -> None:
        ms = 1000.0 * float(latency_s)
        if not math.isfinite(ms):
            raise ValueError(f"latency_s: expected a finite number, got {latency_s!r}")
        ms = max(ms, 0.0)
        self._bins[min(int(ms / BIN_MS), len(self._bins) - 1)] += 1
        self.count += 1
        self.total_ms += ms
        self.max_ms = ms if self.count == 1 else max(self.max_ms, ms)

    def percentile_ms(self, q: float) -> float:
        """The q-th percentile (0..100) in ms; NaN without samples."""
        if not 0 <= q <= 100:
            raise ValueError(f"q: expected 0..100, got {q}")
        if not self.count:
            return float("nan")
        rank = max(1, math.ceil(q / 100 * self.count))
        k = int(np.searchsorted(np.cumsum(self._bins), rank))
        if k >= len(self._bins) - 1:
            return self.max_ms
        return min((k + 1) * BIN_MS, self.max_ms)

    @property
    def mean_ms(self) -> float:
        return self.total_ms / self.count if self.count else float("nan")

    def summary(self) -> dict[str, float]:
        """{"p50": .., "p95": .., "p99": .., "mean": .., "max": ..} in ms."""
        return {"p50": self.percentile_ms(50), "p95": self.percentile_ms(95),
                "p99": self.percentile_ms(99), "mean": self.mean_ms, "max": self.max_ms}
