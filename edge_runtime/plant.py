"""One plant's channel in the daemon: validation, counters, a bounded queue, its observer.

Policies (documented in the README):
- Every rejected frame is counted by reason and changes nothing: malformed (protocol
  reasons), wrong value count, non-finite values, duplicate seq, out-of-order seq, time
  going backwards.
- A gap in sequence numbers restarts the observer from the model's initial estimate at
  the new frame (the recurrent observer never integrates past missing data; a
  time-varying observer's clock restarts too).  Counted as `gaps` and `resets`.
- Overload: at most `queue_limit` frames (measurements and resets) wait per plant; when
  full, the OLDEST waiting one is dropped (counted `dropped_overload`), so estimates stay fresh; the drop then
  shows up as a gap for the observer.
"""
from __future__ import annotations

import collections
import math
import threading
import time

import numpy as np

from edge_runtime.protocol import Frame, FrameError, decode_frame

REJECT_REASONS = ("short", "long", "magic", "version", "checksum", "count", "non_finite", "duplicate",
                  "out_of_order", "time_backwards", "reset_shape")


class PlantChannel:
    def __init__(self, plant: str, observer, measurements: int, queue_limit: int = 64):
        self.plant, self.observer, self.measurements = plant, observer, measurements
        self.queue: collections.deque = collections.deque()
        self.queue_limit = queue_limit
        self.lock = threading.Lock()
        self.last_seq: int | None = None
        self.last_t: float | None = None
        self.window_frames: list[tuple[int, float, float]] = []  # (seq, t, arrival) awaiting release
        self.counters = collections.Counter()
        self.rejected = collections.Counter()
        self.latencies: collections.deque = collections.deque(maxlen=2000)

    # --- called from zenoh's receive thread: cheap, never raises ----------------------
    def offer(self, payload: bytes, arrival: float) -> None:
        self.counters["received"] += 1
        try:
            frame = decode_frame(payload)
        except FrameError as e:
            self.rejected[e.reason] += 1
            return
        self._enqueue((frame, arrival))

    def offer_reset(self, state) -> None:
        """A reset waits in the same bounded queue, in order with the measurements."""
        self._enqueue(("reset", state))

    def _enqueue(self, item) -> None:
        with self.lock:
            if len(self.queue) >= self.queue_limit:
                self.queue.popleft()
                self.counters["dropped_overload"] += 1
            self.queue.append(item)

    def pending(self) -> bool:
        return bool(self.queue)

    # --- called from the worker thread -------------------------------------------------
    def take(self):
        with self.lock:
            return self.queue.popleft() if self.queue else None

    def validate(self, frame: Frame) -> str | None:
        if frame.values.size != self.measurements:
            return "count"
        if not np.all(np.isfinite(frame.values)) or not math.isfinite(frame.t):
            return "non_finite"
        if self.last_seq is not None:
            if frame.seq == self.last_seq:
                return "duplicate"
            if frame.seq < self.last_seq:
                return "out_of_order"
            if self.last_t is not None and frame.t < self.last_t:
                return "time_backwards"
        return None

    def admit(self, frame: Frame, arrival: float) -> bool:
        """Validate and book-keep one frame; True when its measurement goes to the observer."""
        reason = self.validate(frame)
        if reason:
            self.rejected[reason] += 1
            return False
        if self.last_seq is not None and frame.seq > self.last_seq + 1:
            self.counters["gaps"] += 1
            self.reset(None)
        self.last_seq, self.last_t = frame.seq, frame.t
        self.counters["accepted"] += 1
        self.window_frames.append((frame.seq, frame.t, arrival))
        return True

    def release(self, estimates) -> list:
        """[(seq, t, estimate, arrival)] for the estimates the observer released."""
        out = []
        for est in estimates:
            seq, t, arr = self.window_frames.pop(0)
            out.append((seq, t, est, arr))
        return out

    def process(self, frame: Frame, arrival: float) -> list:
        """One frame through validation and the observer: [(seq, t, estimate, arrival)]."""
        return self.release(self.observer.push(frame.values)) if self.admit(frame, arrival) else []

    def reset(self, state) -> bool:
        try:
            self.observer.reset(state)
        except ValueError:
            self.rejected["reset_shape"] += 1
            return False
        self.window_frames = []
        self.counters["resets"] += 1
        return True

    def record_latency(self, arrival: float) -> None:
        self.latencies.append(time.perf_counter() - arrival)

    def status(self) -> dict:
        lat = np.array(self.latencies) if self.latencies else None
        return {
            "received": self.counters["received"], "accepted": self.counters["accepted"],
            "published": self.counters["published"],
            "rejected": {r: self.rejected[r] for r in REJECT_REASONS if self.rejected[r]},
            "rejected_total": sum(self.rejected.values()),
            "gaps": self.counters["gaps"], "duplicates": self.rejected["duplicate"],
            "out_of_order": self.rejected["out_of_order"], "dropped_overload": self.counters["dropped_overload"],
            "resets": self.counters["resets"], "queued": len(self.queue),
            "latency_us": None if lat is None else {"p50": float(np.percentile(lat, 50) * 1e6),
                                                    "p99": float(np.percentile(lat, 99) * 1e6), "n": int(lat.size)},
        }
