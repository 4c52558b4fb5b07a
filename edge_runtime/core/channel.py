"""One plant's channel in the daemon: intake (decoding, validation, counters, a bounded
queue) and the plant's observer.  The daemon only wires channels to zenoh and to sinks.

Policies (documented in docs/daemon.md):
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

- A frame with reserved flag bits set (a sensor sets none), a reset state or a measurement
  outside the benchmark's value bounds (`sim`'s `state_bounds` / `measurement_bounds`:
  finite but absurd, e.g. 3e38) is rejected like a malformed one; an estimate outside the
  state bounds is withheld like a non-finite one (`out_of_range_estimate`).
- A parameter-varying plant's coefficients (`Coefficients`, validated at intake against the
  model's training range) are queued in order with its measurements and apply from the next
  frame without a restart; a measurement before the first is rejected (`no_coeffs`).
- A cluster takeover is a `WarmStart` item: the worker applies it, then replays the frames
  the old owner did not answer, before anything queued after it.

Threads: zenoh's receive threads only decode and queue (`offer*`, under `self.lock`); the
worker owns the observer, the shadow and every validation counter; `tick` (the worker, about
twice a second) is where time passes for the `stale` state.  A status read changes nothing.

Counters add up: received = accepted + rejected_total + dropped_overload + queued, where
received and accepted count measurement and reset frames alike (a takeover's replayed
frames count as received when the takeover is queued).
"""
from __future__ import annotations

import collections
import logging
import math
import threading
import time
from typing import NamedTuple

import numpy as np

from edge_runtime.core.logs import fields
from edge_runtime.wire.protocol import Frame, FrameError, decode_frame, measurement_problem

log = logging.getLogger("edge-observer")

REJECT_REASONS = ("short", "long", "magic", "version", "checksum", "count", "non_finite", "out_of_range",
                  "reserved_flags", "duplicate", "out_of_order", "time_backwards", "reset_shape", "reset_non_finite",
                  "reset_out_of_range", "no_coeffs", "coeffs_shape", "coeffs_non_finite", "coeffs_out_of_range", "coeffs_failed",
                  "coeffs_superseded")
# an accepted frame whose estimate is not published (the observer restarts, or assurance withholds it)
ESTIMATE_FAILURES = ("non_finite_estimate", "out_of_range_estimate", "internal", "withheld_degraded")
HEALTH_STATES = ("waiting", "ok", "fallback", "degraded", "stale", "contested", "late")
# Timing assurance (issue 36): an estimate published more than the plant's deadline after its
# measurement arrived is `late` (counted); the plant's health is `late` while the late share
# of its estimates over a LATE_WINDOW_S window exceeds its late threshold.
LATE_WINDOW_S = 1.0
# Two sources on one plant's key (a forger with a sensor credential, two sensors misconfigured
# onto one id) show as frames out of seq order among the accepted ones: an honest sensor's seqs
# only grow.  Over each window of CONTEST_WINDOW_S (judged at the first tick after it), CONTEST_MIN
# such frames that are at least CONTEST_SHARE of the plant's frames make the plant `contested`
# until a window without one.
CONTEST_REASONS = ("duplicate", "out_of_order", "time_backwards")
CONTEST_MIN, CONTEST_SHARE, CONTEST_WINDOW_S = 5, 0.05, 0.5
# the per-plant status fields that only grow (the daemon-wide sums keep them after a plant leaves)
COUNTER_KEYS = ("received", "accepted", "published", "gaps", "dropped_overload", "resets", "resets_requested",
                "non_finite_estimate", "out_of_range_estimate", "internal", "withheld_degraded", "stale",
                "takeovers_warm", "takeovers_cold", "contested", "late")
MONITOR_COUNTER_KEYS = ("alarms", "returns", "fallback_frames", "shadow_failed", "gated", "gate_released")


def counter_totals(plant_status: dict) -> dict:
    """A plant's counters from its status, flat: `rejected:<reason>`, `monitor:<counter>`."""
    out = {k: plant_status[k] for k in COUNTER_KEYS}
    out.update({f"rejected:{r}": n for r, n in plant_status["rejected"].items()})
    if "monitor" in plant_status:
        out.update({f"monitor:{k}": plant_status["monitor"][k] for k in MONITOR_COUNTER_KEYS})
    return out


# Queue items.  Each says how many frames it carries (`frames`: what `received` and `queued`
# count), whether overload may drop it (`droppable`), and what it does on the worker
# (`apply(channel)` -> the Measurement to step, or None): a new item type is a new class
# here, not a change to the channel's loop.
class Measurement(NamedTuple):
    frame: Frame
    arrival: float  # time.perf_counter() when the transport handed it over
    frames = 1
    droppable = True

    def apply(self, ch: "PlantChannel") -> "Measurement | None":
        return self if ch._accept(self) else None


class Reset(NamedTuple):
    state: np.ndarray | None  # [nx, S], or None for the model's initial estimate
    frames = 1
    droppable = True

    def apply(self, ch: "PlantChannel") -> None:
        ch._requested_reset(self.state)


class Coefficients(NamedTuple):
    """A parameter-varying plant's coefficients [nx, P] (validated at intake): the observer
    (and the shadow) use them from the next measurement on."""
    values: np.ndarray
    frames = 1
    droppable = True

    def apply(self, ch: "PlantChannel") -> None:
        ch._coeffs_arrived(self.values)


# A coefficient update can cost a kernel solve (--backend classical: ~37 ms on rd-var), on the
# worker that serves every plant.  So each plant spends from a budget of solve time: it holds
# COEFF_BURST_S (two updates in a row pass), and refills at COEFF_DUTY seconds per second, so a
# plant that floods its coefficients takes at most that share of the worker.  An update that
# finds the budget spent waits, and a newer one replaces it; the
# one waiting applies at the first measurement the budget allows.  (A superseded update is
# counted as a rejection, `coeffs_superseded`: received, never used.)
COEFF_BURST_S = 0.5
COEFF_DUTY = 0.2


class CoeffRange:
    """What a plant's coefficient frame must be: nx * P finite values (node-major, then
    coefficient), each coefficient inside the range the model was trained on."""

    def __init__(self, nx: int, names: list[str], ranges: dict):
        self.nx, self.names = nx, list(names)
        self.low = np.array([ranges[n][0] for n in self.names], np.float64)
        self.high = np.array([ranges[n][1] for n in self.names], np.float64)

    def problem(self, values: np.ndarray) -> str | None:
        if values.size != self.nx * len(self.names):
            return "coeffs_shape"
        if not np.all(np.isfinite(values)):
            return "coeffs_non_finite"
        v = values.reshape(self.nx, len(self.names))
        if np.any(v < self.low) or np.any(v > self.high):
            return "coeffs_out_of_range"
        return None


class WarmStart(NamedTuple):
    """A cluster takeover: continue from another member's last estimate (`state` at seq/t,
    `frame` frames into the plant's stream), or cold (`state` None: nothing usable was known,
    or the frames since the estimate overflowed the standby's buffer: counted as a gap), then
    the frames the old owner did not answer."""
    state: np.ndarray | None
    seq: int | None
    t: float | None
    frame: int
    replayed: list  # [(payload bytes, arrival)] as the standby received them
    overflowed: bool = False
    coeffs: bytes | None = None  # a parameter-varying plant's latest coefficient frame (raw), applied first
    droppable = False  # a takeover waiting at the head stays when the queue overflows

    @property
    def frames(self) -> int:
        return len(self.replayed)

    def apply(self, ch: "PlantChannel") -> None:
        ch._warm_start(self)


class Bounds:
    """What a plausible state and measurement of the model's benchmark can be: per-field
    (low, high), [S] for states, [M] for measurements (sim's bounds).  The checks are on the
    worker's path for every frame: one reduction for a state (NaN and Inf fail it too), plain
    float comparisons for the few values of a measurement."""

    def __init__(self, state_low, state_high, measurement_low, measurement_high):
        self.state_low, self.state_high = np.asarray(state_low, np.float64), np.asarray(state_high, np.float64)
        self._mid = ((self.state_low + self.state_high) / 2).astype(np.float32)
        self._inv_half = (2 / (self.state_high - self.state_low)).astype(np.float32)
        self.measurement_bounds = list(zip(np.asarray(measurement_low, float).tolist(),
                                           np.asarray(measurement_high, float).tolist()))

    def state_ok(self, state: np.ndarray) -> bool:
        """state [..., S] finite and within the bounds."""
        dev = np.abs(state - self._mid)
        dev *= self._inv_half
        return bool(dev.max() <= 1.0)  # NaN: False


class PlantChannel:
    def __init__(self, plant: str, observer, measurements: int, queue_limit: int = 64, shadow=None,
                 stale_after: float | None = None, bounds: Bounds | None = None, coeff_range: CoeffRange | None = None,
                 deadline: float | None = None, late_threshold: float = 0.1):
        self.plant, self.observer, self.measurements = plant, observer, measurements
        self.deadline, self.late_threshold = deadline, late_threshold  # seconds; share (timing assurance)
        self.late_now = False  # as of the last judged window (the worker's)
        self.late_window = [0, 0]  # [published, late] in the window that began at late_window_start
        self.late_window_start = time.monotonic()
        self.bounds = bounds
        self.coeff_range = coeff_range  # None: the model takes no coefficients (a coeffs frame is refused)
        self.coeff_last_ms: dict | None = None  # what the last update cost (the worker's)
        self.coeff_count = 0
        self.coeff_pending: np.ndarray | None = None  # an update waiting for the budget (the worker's)
        self.coeff_budget_s, self.coeff_budget_at = COEFF_BURST_S, time.monotonic()
        self.coeffs: np.ndarray | None = None  # [nx, P] in force (the worker's)
        self.shadow = shadow  # edge_runtime.core.assurance.Shadow, or None
        self.stale_after = stale_after  # seconds without an accepted frame before the plant is `stale`
        self.last_accepted: float | None = None  # time.monotonic()
        self.created = time.monotonic()
        self.was_stale = False  # as of the last tick (the worker's)
        self.contested = False  # as of the last tick (the worker's): two sources fight over the seqs
        self.window_accepted = self.window_misordered = 0  # in the window that began at window_start
        self.window_start = time.monotonic()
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
        self.last_arrival = -math.inf  # perf_counter of the plant's last measurement (the daemon's inline pacing)
        self.closed = False  # given up (cluster: another member owns the plant now)
        self.last_estimate: tuple[int, float, np.ndarray] | None = None  # (seq, t, estimate) last published
        self.replay: collections.deque = collections.deque()  # a takeover's frames, before the queue's
        self.queued_frames = 0  # frames the queued items carry (guarded by self.lock)
        self.droppable_queued = 0  # queued items overload may drop (the bound applies to them)
        self.published_frame = 0  # the observer's frame count at the last published estimate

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
        elif frame.flags:
            self.rejected_intake["reserved_flags"] += 1
        elif not np.all(np.isfinite(frame.values)):
            self.rejected_intake["reset_non_finite"] += 1
        elif self.bounds is not None and not self.bounds.state_ok(frame.values.reshape(self.state_shape)):
            self.rejected_intake["reset_out_of_range"] += 1
        else:
            return self._enqueue(Reset(frame.values.reshape(self.state_shape)))
        return False

    def offer_coeffs(self, payload: bytes) -> bool:
        """A coefficient frame: validated here (shape, finite, the model's training range), then
        queued in order with the measurements."""
        values = self._coeff_values(payload)
        return values is not None and self._enqueue(Coefficients(values))

    def _coeff_values(self, payload: bytes) -> np.ndarray | None:
        """A coefficient frame's values [nx, P], or None (counted) when it is refused."""
        frame = self._decode(payload)
        if frame is None:
            return None
        problem = "coeffs_shape" if self.coeff_range is None else self.coeff_range.problem(frame.values)
        if problem is None and frame.flags:
            problem = "reserved_flags"
        if problem:
            self.rejected_intake[problem] += 1
            return None
        return frame.values.reshape(self.coeff_range.nx, -1).astype(np.float64)

    def _coeffs_arrived(self, values: np.ndarray) -> None:
        """Worker: an update in its place in the queue; applied now if the budget allows."""
        if self.coeff_pending is not None:  # never applied: a frame not used, like a rejected one
            self.rejected["coeffs_superseded"] += 1
        self.coeff_pending = values
        self._apply_pending_coeffs()

    def _apply_pending_coeffs(self) -> None:
        if self.coeff_pending is None:
            return
        now = time.monotonic()
        self.coeff_budget_s = min(COEFF_BURST_S, self.coeff_budget_s + (now - self.coeff_budget_at) * COEFF_DUTY)
        self.coeff_budget_at = now
        if self.coeff_budget_s <= 0 and not self.observer.needs_coeffs:
            return  # waits (the plant's first coefficients always pass: nothing can be served without)
        values, self.coeff_pending = self.coeff_pending, None
        self._set_coeffs(values)
        self.coeff_budget_s -= time.monotonic() - now

    def _set_coeffs(self, values: np.ndarray) -> None:
        """Worker: the observer (and the shadow's PDE observer) take the new coefficients."""
        try:
            cost = self.observer.set_coeffs(values)
            if self.shadow is not None:
                self.shadow.pde.set_coeffs(values)
        except (ValueError, ArithmeticError, RuntimeError):  # e.g. a kernel that does not converge
            self.rejected["coeffs_failed"] += 1  # the plant keeps its previous coefficients
            return
        self.coeffs = values
        self.counters["accepted"] += 1
        self.coeff_count += 1
        self.coeff_last_ms = {k: round(v, 3) for k, v in cost.items()}

    def _decode(self, payload: bytes) -> Frame | None:
        self.counters["received"] += 1
        try:
            return decode_frame(payload)
        except FrameError as e:
            self.rejected_intake[e.reason] += 1
            return None

    def _enqueue(self, item, first: bool = False) -> bool:
        """(any thread) Into the bounded queue; `first`: ahead of everything queued."""
        with self.lock:
            if item.droppable and self.droppable_queued >= self.queue_limit:
                # overload: the oldest droppable item goes (estimates stay fresh)
                i = next(i for i, old in enumerate(self.queue) if old.droppable)
                self._dequeued(self.queue[i])
                del self.queue[i]
                self.counters["dropped_overload"] += 1
            (self.queue.appendleft if first else self.queue.append)(item)
            self.queued_frames += item.frames
            self.droppable_queued += item.droppable
            became_ready, self.scheduled = not self.scheduled, True
            return became_ready

    def _dequeued(self, item) -> None:
        """(under self.lock)"""
        self.queued_frames -= item.frames
        self.droppable_queued -= item.droppable

    def offer_warm_start(self, item: WarmStart) -> bool:
        """A takeover (cluster thread): ahead of every frame queued so far, its replayed
        frames counted as received."""
        with self.lock:
            self.counters["received"] += item.frames
        return self._enqueue(item, first=True)

    def still_ready(self) -> bool:
        """Worker, after taking a measurement: True (stay queued) when more items wait, else
        leave the ready queue; the next offer queues the channel again."""
        with self.lock:
            self.scheduled = bool(self.queue) or bool(self.replay)
            return self.scheduled

    # --- called from the worker thread -------------------------------------------------
    def next_measurement(self) -> Measurement | None:
        """Apply queued items until one measurement is ready for the observer (booked as
        accepted), or nothing waits."""
        while True:
            if self.replay:
                item = self.replay.popleft()
            else:
                with self.lock:
                    item = self.queue.popleft() if self.queue else None
                    if item is not None:
                        self._dequeued(item)
            if item is None:
                return None
            m = item.apply(self)
            if m is not None:
                return m

    def _requested_reset(self, state) -> None:
        self.counters["accepted"] += 1
        self.counters["resets_requested"] += 1
        self._restart(state)
        self.last_seq = self.last_t = None

    def _accept(self, item: Measurement) -> bool:
        """Validate one measurement; a gap restarts the observer.  True when it is to be stepped."""
        if self.coeff_pending is not None:
            self._apply_pending_coeffs()
        reason = self.validate(item.frame)
        if reason:
            self.rejected[reason] += 1
            if reason == "count" and self.rejected["count"] == 1:  # once per plant: a wrong dataset or model
                log.warning("plant %r: a frame of %d values, the model wants %d per frame; such frames are rejected "
                            "(counted rejected.count): a sensor, dataset or model of another layout?", self.plant,
                            item.frame.values.size, self.measurements,
                            extra=fields("frame_wrong_width", self.plant, {"rejected:count": 1}))
            if reason in CONTEST_REASONS:
                self.window_misordered += 1
            return False
        self.window_accepted += 1
        frame = item.frame
        if self.last_seq is not None and frame.seq > self.last_seq + 1:
            self.counters["gaps"] += 1
            self._restart(None)
        self.last_seq, self.last_t = frame.seq, frame.t
        self.last_accepted = time.monotonic()
        self.was_stale = False
        self.counters["accepted"] += 1
        self.window_frames.append((frame.seq, frame.t, item.arrival))
        return True

    def validate(self, frame: Frame) -> str | None:
        if frame.values.size != self.measurements:
            return "count"
        if self.coeff_range is not None and self.observer.needs_coeffs:
            return "no_coeffs"
        problem = measurement_problem(frame, None, self.bounds.measurement_bounds if self.bounds is not None else None)
        if problem is not None:
            return problem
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
        ok = all(self.bounds.state_ok(e) for e in estimates) if self.bounds is not None else \
            all(np.all(np.isfinite(e)) for e in estimates)
        if not ok:  # (the rare path: which of the two)
            finite = all(np.all(np.isfinite(e)) for e in estimates)
            self.counters["non_finite_estimate" if not finite else "out_of_range_estimate"] += 1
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

    def _warm_start(self, item: WarmStart) -> None:
        """Worker: continue a plant another daemon served (cluster takeover), from that daemon's
        last published estimate at seq/t, `frame` frames into the plant's stream (the clock of
        time-varying observers); cold when there is none, or when frames since it were lost
        (a gap).  A parameter-varying plant first takes the coefficients the cluster kept for it
        (the sensor sent them once, to every member).  Then the frames the old owner did not
        answer, before anything newer."""
        if item.coeffs is not None:
            values = self._coeff_values(item.coeffs)
            if values is not None:
                self._set_coeffs(values)
        if item.state is not None and not item.overflowed:
            state = np.asarray(item.state, dtype=np.float32).reshape(self.state_shape)
            self.observer.reset(state)
            self.observer.frame = item.frame
            if self.shadow is not None:
                self.shadow.restart(state)
            self.last_seq, self.last_t = item.seq, item.t
            self.last_estimate = (item.seq, item.t, state)
            self.published_frame = item.frame
            self.counters["takeovers_warm"] += 1
        else:
            self.counters["takeovers_cold"] += 1
            if item.overflowed:
                self.counters["gaps"] += 1
            self._restart(None)
            self.last_seq = self.last_t = None
        self.window_frames = []
        for payload, arrival in item.replayed:
            try:
                self.replay.append(Measurement(decode_frame(payload), arrival))
            except FrameError as e:
                self.rejected[e.reason] += 1

    def published(self, arrival: float, seq: int, t: float, estimate: np.ndarray) -> None:
        self.last_estimate = (seq, t, estimate)
        self.published_frame = self.observer.frame
        self.counters["published"] += 1
        latency = time.perf_counter() - arrival
        self.latencies.append(latency)
        self.late_window[0] += 1
        if self.deadline is not None and latency > self.deadline:
            self.counters["late"] += 1
            self.late_window[1] += 1

    def _restart(self, state) -> None:
        self.observer.reset(state)
        if self.shadow is not None:
            self.shadow.restart(state)
        self.window_frames = []
        self.counters["resets"] += 1

    def tick(self, now: float) -> list[tuple[str, str]]:
        """Worker, about twice a second: where time passes.  A plant silent for `stale_after`
        s turns `stale`, counted once per episode (however often anyone reads the status); one
        whose frames arrive out of seq order turns `contested` (CONTEST_MIN, CONTEST_SHARE);
        one whose estimates miss their deadline turns `late` (LATE_WINDOW_S, its threshold).
        Returns (event, message) for each episode that began here (the daemon logs them)."""
        stale = self.stale_after is not None and self.last_accepted is not None and \
            now - self.last_accepted > self.stale_after
        if stale and not self.was_stale:
            self.counters["stale"] += 1
        self.was_stale = stale
        return [e for e in (self._judge_order(now), self._judge_timing(now)) if e is not None]

    def _judge_order(self, now: float):
        if now - self.window_start < CONTEST_WINDOW_S:
            return None
        bad, good = self.window_misordered, self.window_accepted
        self.window_misordered = self.window_accepted = 0
        self.window_start = now
        began = None
        if bad >= CONTEST_MIN and bad >= CONTEST_SHARE * (bad + good):
            if not self.contested:
                self.counters["contested"] += 1
                began = ("plant_contested", f"two sources fight over its seqs ({bad} frames out of order, {good} "
                                            f"accepted in the last {CONTEST_WINDOW_S:g} s): a second sensor or a forger "
                                            f"on its key; health contested")
            self.contested = True
        elif bad == 0:
            self.contested = False
        return began

    def _judge_timing(self, now: float):
        if now - self.late_window_start < LATE_WINDOW_S:
            return None
        span = now - self.late_window_start
        published, late = self.late_window
        self.late_window, self.late_window_start = [0, 0], now
        was = self.late_now
        self.late_now = published > 0 and late > self.late_threshold * published
        if self.late_now and not was:
            p50 = float(np.percentile(np.array(self.latencies), 50)) if self.latencies else float("nan")
            return ("plant_late", f"{late} of {published} estimates in the last {span:.1f} s came after the "
                                  f"{self.deadline * 1e3:.3g} ms deadline (latency p50 {p50 * 1e3:.3g} ms): the loop "
                                  f"does not keep up; health late")
        return None

    def _coeff_status(self) -> dict:
        """updates applied, and the last update's cost (ms): the kernel solve (classical), the
        gains prediction (neural-gains), the propagator build."""
        return {"updates": self.coeff_count, "last_ms": self.coeff_last_ms,
                "waiting": bool(self.observer.needs_coeffs), "superseded": self.rejected["coeffs_superseded"],
                "pending": self.coeff_pending is not None}

    def silent_for(self, now: float) -> float:
        """Seconds since the last accepted frame (since the channel began, if none yet)."""
        return now - (self.last_accepted if self.last_accepted is not None else self.created)

    def health(self) -> str:
        """`waiting` before the first accepted frame; `stale` when the last tick found the plant
        silent (the monitor's state survives it); `degraded` while the certified PDE observer
        fails (run-time assurance has nothing certified to send); `fallback` while it holds;
        else `ok`.  A read: it changes nothing."""
        if self.last_accepted is None:
            return "waiting"
        if self.was_stale:
            return "stale"
        if self.shadow is not None and self.shadow.failing:
            return "degraded"
        if self.contested:
            return "contested"
        if self.late_now:
            return "late"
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
            "non_finite_estimate": self.counters["non_finite_estimate"],
            "out_of_range_estimate": self.counters["out_of_range_estimate"], "internal": self.counters["internal"],
            "withheld_degraded": self.shadow.counters["withheld"] if self.shadow is not None else 0,
            "queued": self.queued_frames + len(self.replay), "health": self.health(),
            **({"degraded_reason": self.shadow.failure} if self.shadow is not None and self.shadow.failing else {}),
            "stale": self.counters["stale"], "contested": self.counters["contested"], "late": self.counters["late"],
            "takeovers_warm": self.counters["takeovers_warm"], "takeovers_cold": self.counters["takeovers_cold"],
            **({"monitor": self.shadow.status()} if self.shadow is not None else {}),
            **({"coeffs": self._coeff_status()} if self.coeff_range is not None else {}),
            "latency_us": None if lat is None else {"p50": float(np.percentile(lat, 50) * 1e6),
                                                    "p99": float(np.percentile(lat, 99) * 1e6), "n": int(lat.size)},
        }
