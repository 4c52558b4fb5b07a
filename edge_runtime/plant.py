"""One plant's channel in the daemon: intake (decoding, validation, counters, a bounded
queue) and the plant's observer.  The daemon only wires channels to zenoh and to sinks.

Policies (documented in the README):
- Every rejected frame is counted by reason and changes nothing: malformed (protocol
  reasons), wrong value count, non-finite values, duplicate seq, out-of-order seq, time
  going backwards; a reset with the wrong shape or non-finite values.
- A gap in sequence numbers restarts the observer from the model's initial estimate at
  the new frame (the recurrent observer never integrates past missing data; a
  time-varying observer's clock restarts too).  Counted as `gaps` and `resets`.
- A requested reset restarts the observer AND forgets the last seq and time, so a
  restarted sensor may begin again at seq 1.
- An estimate that is not finite is never published: the observer restarts from its
  initial estimate (counted `non_finite_estimate`).
- Overload: at most `queue_limit` items (measurements and resets) wait per plant; when
  full, the OLDEST waiting one is dropped (counted `dropped_overload`), so estimates stay
  fresh; a dropped measurement then shows up as a gap for the observer.

Counters add up: received = accepted + rejected_total + dropped_overload + queued, where
received and accepted count measurement and reset frames alike.
"""
from __future__ import annotations

import collections
import math
import threading
import time
from typing import NamedTuple

import numpy as np

from edge_runtime.protocol import Frame, FrameError, decode_frame

REJECT_REASONS = ("short", "long", "magic", "version", "checksum", "count", "non_finite", "duplicate",
                  "out_of_order", "time_backwards", "reset_shape", "reset_non_finite")
# an accepted frame whose estimate is not published (the observer restarts)
ESTIMATE_FAILURES = ("non_finite_estimate", "internal")


class Measurement(NamedTuple):
    frame: Frame
    arrival: float  # time.perf_counter() when zenoh handed it over


class Reset(NamedTuple):
    state: np.ndarray | None  # [nx, S], or None for the model's initial estimate


class PlantChannel:
    def __init__(self, plant: str, observer, measurements: int, queue_limit: int = 64, shadow=None,
                 stale_after: float | None = None):
        self.plant, self.observer, self.measurements = plant, observer, measurements
        self.shadow = shadow  # edge_runtime.assurance.Shadow, or None
        self.stale_after = stale_after  # seconds without an accepted frame before the plant is `stale`
        self.last_accepted: float | None = None  # time.monotonic()
        self.was_stale = False
        self.state_shape = observer.state.shape
        self.queue: collections.deque = collections.deque()
        self.queue_limit = queue_limit
        self.lock = threading.Lock()
        self.last_seq: int | None = None
        self.last_t: float | None = None
        self.window_frames: list[tuple[int, float, float]] = []  # (seq, t, arrival) awaiting release
        self.counters = collections.Counter()
        # two writers, two counters: zenoh's receive thread rejects what does not decode,
        # the worker what does not validate (a shared Counter could lose increments)
        self.rejected_intake = collections.Counter()
        self.rejected = collections.Counter()
        self.latencies: collections.deque = collections.deque(maxlen=2000)
        self.scheduled = False  # in the daemon's ready queue (guarded by self.lock)
        self.closed = False  # given up (cluster: another member owns the plant now)
        self.last_estimate: tuple[int, float, np.ndarray] | None = None  # (seq, t, estimate) last published

    # --- called from zenoh's receive thread: cheap, never raises ----------------------
    # Each returns True when the channel just became ready: the caller queues it for the
    # worker once (a fleet's worker then visits only the plants that have work).
    def offer(self, payload: bytes, arrival: float) -> bool:
        frame = self._decode(payload)
        return frame is not None and self._enqueue(Measurement(frame, arrival))

    def offer_reset(self, payload: bytes) -> bool:
        """An empty payload restores the model's initial estimate; else a state frame.  A
        reset waits in the same bounded queue, in order with the measurements."""
        if not payload:
            self.counters["received"] += 1
            return self._enqueue(Reset(None))
        frame = self._decode(payload)
        if frame is None:
            return False
        if frame.values.size != math.prod(self.state_shape):
            self.rejected_intake["reset_shape"] += 1
        elif not np.all(np.isfinite(frame.values)):
            self.rejected_intake["reset_non_finite"] += 1
        else:
            return self._enqueue(Reset(frame.values.reshape(self.state_shape)))
        return False

    def _decode(self, payload: bytes) -> Frame | None:
        self.counters["received"] += 1
        try:
            return decode_frame(payload)
        except FrameError as e:
            self.rejected_intake[e.reason] += 1
            return None

    def _enqueue(self, item) -> bool:
        with self.lock:
            if len(self.queue) >= self.queue_limit:
                self.queue.popleft()
                self.counters["dropped_overload"] += 1
            self.queue.append(item)
            became_ready, self.scheduled = not self.scheduled, True
            return became_ready

    def still_ready(self) -> bool:
        """Worker, after taking a measurement: True (stay queued) when more items wait, else
        leave the ready queue; the next offer queues the channel again."""
        with self.lock:
            self.scheduled = bool(self.queue)
            return self.scheduled

    # --- called from the worker thread -------------------------------------------------
    def next_measurement(self) -> Measurement | None:
        """Apply queued resets and reject bad frames until one measurement is ready for the
        observer (booked as accepted), or the queue is empty."""
        while True:
            with self.lock:
                item = self.queue.popleft() if self.queue else None
            if item is None:
                return None
            if isinstance(item, Reset):
                self.counters["accepted"] += 1
                self.counters["resets_requested"] += 1
                self._restart(item.state)
                self.last_seq = self.last_t = None
                continue
            reason = self.validate(item.frame)
            if reason:
                self.rejected[reason] += 1
                continue
            frame = item.frame
            if self.last_seq is not None and frame.seq > self.last_seq + 1:
                self.counters["gaps"] += 1
                self._restart(None)
            self.last_seq, self.last_t = frame.seq, frame.t
            self.last_accepted = time.monotonic()
            self.counters["accepted"] += 1
            self.window_frames.append((frame.seq, frame.t, item.arrival))
            return item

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

    def release(self, estimates) -> list:
        """[(seq, t, estimate, arrival)] for the estimates the observer released; none when one
        of them is not finite (the observer restarts then, counted)."""
        if not all(np.all(np.isfinite(e)) for e in estimates):
            self.counters["non_finite_estimate"] += 1
            self._restart(None)
            return []
        out = []
        for est in estimates:
            seq, t, arr = self.window_frames.pop(0)
            out.append((seq, t, est, arr))
        return out

    def step_failed(self) -> None:
        """The observer's step raised: restart it, count it (`internal`)."""
        self.counters["internal"] += 1
        self._restart(None)

    def warm_start(self, state: np.ndarray, seq: int, t: float, frame: int) -> None:
        """Continue a plant another daemon served (cluster takeover): the observer starts from
        that daemon's last published estimate, at seq/t, `frame` frames into the plant's
        stream (the clock of time-varying observers)."""
        state = np.asarray(state, dtype=np.float32).reshape(self.state_shape)
        self.observer.reset(state)
        self.observer.frame = frame
        if self.shadow is not None:
            self.shadow.restart(state)
        self.last_seq, self.last_t = seq, t
        self.last_estimate = (seq, t, state)
        self.counters["takeovers_warm"] += 1

    def published(self, arrival: float, seq: int, t: float, estimate: np.ndarray) -> None:
        self.last_estimate = (seq, t, estimate)
        self.counters["published"] += 1
        self.latencies.append(time.perf_counter() - arrival)

    def _restart(self, state) -> None:
        self.observer.reset(state)
        if self.shadow is not None:
            self.shadow.restart(state)
        self.window_frames = []
        self.counters["resets"] += 1

    def health(self) -> str:
        """`stale` when no frame was accepted for `stale_after` s (counted once per episode; the
        monitor's state survives it), else `fallback` while run-time assurance holds, else `ok`."""
        stale = self.stale_after is not None and self.last_accepted is not None and \
            time.monotonic() - self.last_accepted > self.stale_after
        if stale and not self.was_stale:
            self.counters["stale"] += 1
        self.was_stale = stale
        if stale:
            return "stale"
        return "fallback" if self.shadow is not None and self.shadow.in_fallback else "ok"

    def status(self) -> dict:
        lat = np.array(self.latencies) if self.latencies else None
        rejected = self.rejected + self.rejected_intake
        return {
            "received": self.counters["received"], "accepted": self.counters["accepted"],
            "published": self.counters["published"],
            "rejected": {r: rejected[r] for r in REJECT_REASONS if rejected[r]},
            "rejected_total": sum(rejected.values()),
            "gaps": self.counters["gaps"], "duplicates": rejected["duplicate"],
            "out_of_order": rejected["out_of_order"], "dropped_overload": self.counters["dropped_overload"],
            "resets": self.counters["resets"], "resets_requested": self.counters["resets_requested"],
            "non_finite_estimate": self.counters["non_finite_estimate"], "internal": self.counters["internal"],
            "queued": len(self.queue), "health": self.health(), "stale": self.counters["stale"],
            "takeovers_warm": self.counters["takeovers_warm"],
            **({"monitor": self.shadow.status()} if self.shadow is not None else {}),
            "latency_us": None if lat is None else {"p50": float(np.percentile(lat, 50) * 1e6),
                                                    "p99": float(np.percentile(lat, 99) * 1e6), "n": int(lat.size)},
        }
