"""A cumulative histogram the worker fills and any thread reads (the status, `--metrics`).

Buckets are upper bounds, as Prometheus's `le`; the last bucket is +Inf.  The worker alone
calls `observe`; a reader's `snapshot` may be one observation behind on some bucket, never
inconsistent in a way that matters for a scrape (the counts are monotone).
"""
from __future__ import annotations

import bisect
import math

# arrival -> publication, seconds: 1, 1.5, 2, 3, 4, 6, 8 a decade from 50 us to 10 s, no bucket
# wider than 1.5x (issue 37: a 10 -> 25 ms bucket made Prometheus's interpolated p99 read 20 ms
# where the samples said 15-17); `latency_buckets` adds the model's frame interval and its
# fractions, where a latency budget sits
LATENCY_STEPS = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)
LATENCY_LADDER_S = (5e-5,) + tuple(round(m * 10.0**e, 12) for e in range(-5, 1) for m in LATENCY_STEPS
                                   if 5e-5 < m * 10.0**e < 10.0) + (10.0,)


def latency_buckets(h: float) -> tuple[float, ...]:
    """The ladder with h/10, h/4, h/2, h and 2h (h: the frame interval) added."""
    marks = {round(x, 12) for x in LATENCY_LADDER_S} | {round(h * f, 12) for f in (0.1, 0.25, 0.5, 1.0, 2.0)}
    return tuple(sorted(marks))


def batch_buckets(max_batch: int) -> tuple[float, ...]:
    """Plants per observer call: powers of two up to --max-batch."""
    out, b = [], 1
    while b < max_batch:
        out.append(float(b))
        b *= 2
    return tuple(out + [float(max_batch)])


class Histogram:
    def __init__(self, bounds: tuple[float, ...]):
        """`bounds`: increasing upper bounds; observations above the last go to +Inf."""
        if list(bounds) != sorted(set(bounds)) or not all(math.isfinite(b) for b in bounds):
            raise ValueError(f"histogram bounds must be finite and strictly increasing, got {bounds!r}")
        self.bounds = tuple(float(b) for b in bounds)
        self.counts = [0] * (len(self.bounds) + 1)  # per bucket, not cumulative; the last is +Inf
        self.sum = 0.0

    def observe(self, value: float) -> None:
        self.counts[bisect.bisect_left(self.bounds, value)] += 1
        self.sum += value

    def snapshot(self) -> dict:
        """{"le": bounds + ["+Inf"], "cumulative": counts, "count": n, "sum": s}."""
        cumulative, total = [], 0
        for c in list(self.counts):
            total += c
            cumulative.append(total)
        return {"le": [*self.bounds, "+Inf"], "cumulative": cumulative, "count": total, "sum": self.sum}
