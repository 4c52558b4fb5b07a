"""`edge-observer plant`: a real-time plant simulator node, to try the closed loop without
hardware (issue 21).

It steps the true plant (`sim.closed_loop.ActuatedPlant`) in wall-clock time at `rate` frames
per second.  Actuation (`actuate`): `frame` (the default) is a digital controller's
sample-and-hold clocked by the sensor: the input taken at a frame's start is held over all of
its internal steps, so a U that arrives during frame k + 1 applies from frame k + 2, and each
frame's input is exactly the one its measurement was made under, as the closed-loop model's
contract says and as the in-process loop (sim.closed_loop) steps (results/realtime.md: the loop
over zenoh then ends where the in-process one does; on 0.4 U switched in mid-frame and the
final norm was 2-2.7x it).  `substep`: each internal step takes the input held at that moment
(0.4's behaviour: the lowest delay, a frame whose input changed part-way).  At every frame it
publishes `<prefix>/<plant>/y` (the measurement followed by the input it held over the last
internal step, the closed-loop frame)
and `<prefix>/<plant>/truth`; a metered road (`sim.arz_ramp.MeteredRoad`) publishes y alone,
and its constants on `<prefix>/<plant>/coeffs` before frame 1 and with every frame until its
first U arrives (a U answers an estimate, which needed them).  It subscribes to `<prefix>/<plant>/u` and applies the latest U
(zero-order hold) that answers a measurement it sent: a U whose seq is not one of its own y
frames, or not newer than the one it holds, is counted (`u_refused`) and dropped, as is one
that answers a measurement sent more than `u_max_age` s ago (`u_stale`); a U that is
not finite, has the wrong size, or is beyond any actuator (|U| > sim's VALUE_LIMIT,
`u_out_of_range`: a forged 3e38 is not applied) is counted and the last one held.  The loop
stops at sim's own divergence rule (the state norm grown `sim.closed_loop.DIVERGED`-fold)
and the summary's `diverged` says so (never null on a diverged run).  An actuator watchdog:
after `hold_timeout` s without a fresh U the node applies the safe input (what it holds before
the first U: 0, at which a metered road's meter holds v*), counted (`hold_episodes`,
`frames_held_safe`) and logged, and returns to the loop when a U comes back.

Threads: the zenoh callback only takes the newest accepted U under a lock; the loop (the
caller's thread) owns the plant.
"""
from __future__ import annotations

import collections
import logging
import math
import threading
import time

import numpy as np

from edge_runtime.wire.keys import KeySpace
from edge_runtime.wire.protocol import ENCODING as FRAME_ENCODING, COEFF_HEAD_START_S, FrameError, decode_frame, encode_frame
from sim.base import VALUE_LIMIT
from sim.closed_loop import DIVERGED

SENT_KEPT = 4096  # the y seqs a U may answer (older answers are stale)
ACTUATIONS = ("frame", "substep")  # when a fresh U is taken: at a frame's start, or at any internal step
log = logging.getLogger("edge-observer")


class PlantNode:
    def __init__(self, transport, actuated, plant: str, prefix: str = "edge-observer", u_max_age: float | None = None,
                 hold_timeout: float | None = None, actuate: str = "frame"):
        """`actuated`: the simulated plant, one instance (`sim.closed_loop.ActuatedPlant`, or
        `sim.arz_ramp.MeteredRoad`, whose frames carry no input and which publishes its
        constants on `<prefix>/<plant>/coeffs`).  `u_max_age`: seconds after which a U that
        answers a measurement is too old to apply (`u_stale`; None: no limit).  `actuate`:
        `frame` or `substep` (ACTUATIONS; the module's text)."""
        if actuate not in ACTUATIONS:
            raise ValueError(f"actuate must be one of {', '.join(ACTUATIONS)}, got {actuate!r}")
        self.u_max_age, self.hold_timeout, self.actuate = u_max_age, hold_timeout, actuate
        self.last_u_at: float | None = None  # perf_counter of the last accepted U
        self.holding_safe = False
        self.transport, self.plant, self.plant_id = transport, actuated, plant
        self.bench = actuated.bench
        self.keys = KeySpace(prefix)
        self.p = actuated.inputs
        self.lock = threading.Lock()
        self.sent: collections.OrderedDict = collections.OrderedDict()  # seq -> publish time
        self.latest: tuple[int, np.ndarray] | None = None
        self.latencies: list[float] = []
        self.counters = collections.Counter()
        self.failure: str | None = None  # why the plant stopped early (a diverged loop), or None
        self._sub = transport.subscribe(self.keys.key(plant, "u"), self._on_u)

    def _on_u(self, key: str, payload: bytes) -> None:
        now = time.perf_counter()
        try:
            f = decode_frame(payload)
        except (FrameError, ValueError):
            self.counters["u_bad"] += 1
            return
        with self.lock:
            if f.values.size != self.p:
                self.counters["u_bad"] += 1
            elif f.seq not in self.sent or (self.latest is not None and f.seq <= self.latest[0]):
                self.counters["u_refused"] += 1
            elif self.u_max_age is not None and now - self.sent[f.seq] > self.u_max_age:
                self.counters["u_stale"] += 1  # e.g. a daemon stopped (SIGSTOP) and resumed: its U is history
            elif not all(math.isfinite(v) for v in f.values.tolist()):
                self.counters["u_non_finite"] += 1
            elif not all(abs(v) <= VALUE_LIMIT for v in f.values.tolist()):
                self.counters["u_out_of_range"] += 1
            else:
                self.latest = (f.seq, f.values.astype(np.float64).reshape(1, self.p))
                self.last_u_at = now
                self.latencies.append(now - self.sent[f.seq])
                self.counters["u_accepted"] += 1

    def _held(self, substeps: int = 1) -> np.ndarray:
        """The input to apply for the next `substeps` internal steps: the latest U, or the safe
        input before the first and while the watchdog holds (no fresh U for `hold_timeout` s)."""
        with self.lock:
            latest, last = self.latest, self.last_u_at
        timed_out = self.hold_timeout is not None and last is not None and \
            time.perf_counter() - last > self.hold_timeout
        if timed_out != self.holding_safe:
            self.holding_safe = timed_out
            if timed_out:
                self.counters["hold_episodes"] += 1
                log.warning("plant %s: no fresh U for %.3g s: holding the safe input", self.plant_id,
                            self.hold_timeout)
            else:
                log.info("plant %s: U is back: the loop is closed again", self.plant_id)
        if timed_out:
            self.counters["substeps_held_safe"] += substeps
        return self.plant.safe_input if latest is None or timed_out else latest[1]

    def run(self, frames: int, rate: float) -> dict:
        """Frames 1..frames in real time; the trajectory's summary."""
        b, spf = self.bench, self.bench.steps_per_frame
        held = self.plant.safe_input
        norms, inputs = [float(self.plant.norm(held)[0])], [0.0]
        applied_seqs = set()
        coeffs = self.plant.coeffs
        if coeffs is not None:  # before frame 1 (a head start: zenoh orders samples per key only)
            self.transport.put(self.keys.key(self.plant_id, "coeffs"), encode_frame(0, 0.0, coeffs.reshape(-1)),
                               FRAME_ENCODING)
            time.sleep(COEFF_HEAD_START_S)
        start = time.perf_counter()
        for k in range(1, frames + 1):
            for j in range(spf):
                due = start + ((k - 1) * spf + j) / (rate * spf)
                while (delay := due - time.perf_counter()) > 0:
                    time.sleep(min(delay, 0.002))
                if self.actuate == "substep" or j == 0:
                    held = self._held(1 if self.actuate == "substep" else spf)
                with self.lock:
                    if self.latest is not None and not self.holding_safe:
                        applied_seqs.add(self.latest[0])
                try:
                    self.plant.substep(held)
                except (ValueError, ArithmeticError) as e:  # a road's scheme out of range: the loop diverged
                    self.failure = str(e).splitlines()[0]
                    break
            if self.failure:
                break
            y = self.plant.measure(held)
            frame = np.concatenate([y.reshape(-1), held.reshape(-1)]) if self.plant.input_in_frame else y.reshape(-1)
            if coeffs is not None and self.counters["u_accepted"] == 0:
                # again until the first U answers: that the daemon had them (a U needs an estimate)
                self.transport.put(self.keys.key(self.plant_id, "coeffs"), encode_frame(k, k * b.h, coeffs.reshape(-1)),
                                   FRAME_ENCODING)
            with self.lock:
                self.sent[k] = time.perf_counter()
                while len(self.sent) > SENT_KEPT:
                    self.sent.popitem(last=False)
            # the measurement first: the loop waits for its U; the true state is for display only
            self.transport.put(self.keys.key(self.plant_id, "y"), encode_frame(k, k * b.h, frame), FRAME_ENCODING)
            self.transport.put(self.keys.key(self.plant_id, "truth"),
                               encode_frame(k, k * b.h, self.plant.frame(held).reshape(-1)), FRAME_ENCODING)
            norms.append(float(self.plant.norm(held)[0]))
            inputs.append(float(held[0, 0]))
            if not math.isfinite(norms[-1]) or norms[-1] > DIVERGED * max(norms[0], 1e-300):
                self.failure = (f"the state norm grew {norms[-1] / max(norms[0], 1e-300):.3g}-fold by frame {k} "
                                f"(sim's rule: {DIVERGED:g}-fold)")
                break
        seconds = time.perf_counter() - start
        time.sleep(0.2)  # the last answers
        lat = np.asarray(self.latencies)
        return {"benchmark": b.name, "plant": self.plant_id, "frames": len(norms) - 1, "rate_hz": rate,
                "actuate": self.actuate,
                "diverged": self.failure,
                "horizon_s": (len(norms) - 1) * b.h, "seconds": seconds,
                "norm_ratio": norms[-1] / norms[0], "norms": norms, "inputs": inputs,
                "u_applied": len(applied_seqs), **{k: self.counters[k] for k in
                                                   ("u_accepted", "u_refused", "u_stale", "u_non_finite", "u_out_of_range", "u_bad",
                                                    "hold_episodes")},
                "frames_held_safe": self.counters["substeps_held_safe"] // max(1, b.steps_per_frame),
                "kept_up": self.failure is None and not self.counters["u_stale"] and not self.counters["hold_episodes"],
                "latency_s": ({"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                               "max": float(lat.max())} if lat.size else None)}

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001 - a transport stand-in without handles
            pass
