# SPDX-License-Identifier: BSD-3-Clause
"""Fixed-memory statistics for long runs (a node may run for hours)."""

from __future__ import annotations

import numpy as np


class DurationHistogram:
    """Percentiles of durations with constant memory: 1 µs bins up to ``max_s``, then overflow.

    p50/p99 are exact to the bin width; ``max`` is exact. An hour at 1 kHz costs nothing more
    than a second (unlike keeping every sample).
    """

    def __init__(self, max_s: float = 0.1, bin_s: float = 1e-6) -> None:
        self.bin_s = bin_s
        self.counts = np.zeros(int(round(max_s / bin_s)) + 1, dtype=np.int64)
        self.n = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        index = min(int(seconds / self.bin_s), self.counts.size - 1)
        self.counts[index] += 1
        self.n += 1
        if seconds > self.max_s:
            self.max_s = seconds

    def percentile(self, p: float) -> float:
        """The p-th percentile [s] (upper edge of its bin; 0 when empty)."""
        if self.n == 0:
            return 0.0
        rank = int(np.ceil(p / 100.0 * self.n))
        index = int(np.searchsorted(np.cumsum(self.counts), max(rank, 1)))
        return min((index + 1) * self.bin_s, self.max_s)

    def summary_ms(self) -> dict:
        return {'p50': self.percentile(50) * 1e3, 'p99': self.percentile(99) * 1e3,
                'max': self.max_s * 1e3, 'samples': self.n}
