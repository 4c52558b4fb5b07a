"""How many plants one observer call may take: the measured cost of calls, by size.

A call's cost is not linear in its plants: a batched ONNX call of 8 rd-exp plants costs about
6x one plant's, not 8x, because its fixed part is most of a batch-1 call.  A cap taken from the
cost per plant of batch-1 calls therefore keeps every call at batch 1, the costliest per plant,
and under load the daemon falls behind for good (issue 36: 8 plants at 800 Hz, 4,046 of 4,738
calls at batch 1, a fifth of the estimates back).  So the cost is kept per size bucket (powers of
two up to --max-batch): the cap is the largest bucket whose calls were measured within the
budget, and the bucket above it is tried when it was never measured or its figure is older than
REPROBE_S (costs move with the load on the machine).  A daemon that is behind (the plants waiting
would take longer than a frame interval at that size) takes the size that costs least per plant
instead: splitting a round into small calls only pays for the first plants' latency, and when
the round cannot finish before the next frames are due it costs every plant's.

Threads: the baton holder's (the worker's rounds) alone.
"""
from __future__ import annotations

import math

REPROBE_S = 2.0  # how old a bucket's figure may be before the cap tries that size again
SMOOTHING = 0.2  # weight of the newest call in a bucket's running mean


class BatchCost:
    """`BatchCost(max_batch)`: `observe(plants, seconds, now)` after each call, `cap(budget_s,
    now)` before one (`now`: a monotonic clock's seconds)."""

    def __init__(self, max_batch: int):
        if max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {max_batch}")
        self.max_batch = max_batch
        self.sizes = sorted({min(2**k, max_batch) for k in range(max_batch.bit_length() + 1)})
        self.cost: dict[int, tuple[float, float]] = {}  # bucket -> (mean seconds of a call, when last seen)

    def bucket(self, plants: int) -> int:
        """The smallest bucket that holds a call of `plants` plants."""
        return next(s for s in self.sizes if s >= min(plants, self.max_batch))

    def observe(self, plants: int, seconds: float, now: float) -> None:
        b = self.bucket(plants)
        prev = self.cost.get(b)
        # a stale figure is replaced, not blended: it says how the machine was, not how it is
        fresh = prev is not None and now - prev[1] <= REPROBE_S
        mean = (1 - SMOOTHING) * prev[0] + SMOOTHING * seconds if fresh else seconds
        self.cost[b] = (mean, now)

    def cap(self, budget_s: float, now: float, waiting: int | None = None, interval_s: float | None = None) -> int:
        """Plants for the next call: --max-batch before any call was measured; then the largest
        bucket measured within `budget_s` (the bucket above it when that one is unmeasured or its
        figure older than REPROBE_S).  Behind: when `waiting` plants at that size would take
        longer than `interval_s` (a frame interval: their next frames are due), the size that
        costs least per plant instead, probing upwards: latency when the daemon keeps up,
        throughput when it does not."""
        if not self.cost:
            return self.max_batch
        fits = self._probe_above(max((s for s, (mean, _) in self.cost.items() if mean <= budget_s),
                                     default=self.sizes[0]), now)
        if waiting is None or interval_s is None or waiting <= fits:
            return fits
        seen = self.cost.get(fits)
        if seen is None or math.ceil(waiting / fits) * seen[0] <= interval_s:
            return fits
        limit = self.bucket(waiting)
        measured = [s for s in self.cost if s <= limit]
        cheapest = min(measured, key=lambda s: self.cost[s][0] / s)
        return min(self._probe_above(max(measured), now), limit) if max(measured) == cheapest else cheapest

    def _probe_above(self, size: int, now: float) -> int:
        """`size`, or the bucket above it when that one is unmeasured or its figure is old."""
        above = next((s for s in self.sizes if s > size), None)
        if above is not None:
            seen = self.cost.get(above)
            if seen is None or now - seen[1] > REPROBE_S:
                return above
        return size
