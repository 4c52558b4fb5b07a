"""Where a daemon's estimates go out: the list of sinks, called in order, each one's failure
its own; the latency histogram (arrival to publication); and run-time assurance's emission
(`assurance.Shadow.release` decides what goes out with which flag; this only emits).

Threads: the worker's, except `fan("truth_frame", ...)` from the transport's (display only).
"""
from __future__ import annotations

import collections
import logging
import time

from edge_runtime.core.logs import fields
from edge_runtime.core.sinks import SinkBase

log = logging.getLogger("edge-observer")


class Emitter:
    """`Emitter(sinks, latency, published)`: `latency` a Histogram, `published()` called once per
    estimate that went out (the swapper counts them per model generation)."""

    def __init__(self, sinks: list, latency, published):
        self.sinks, self.latency, self.published = sinks, latency, published
        self.sink_errors = collections.Counter()  # sink class -> calls that raised
        self._callers: dict = {}  # (method, number of sinks) -> [(index, bound method)] worth calling

    def _calls(self, method: str) -> list:
        """[(index, bound method)] of the sinks whose `method` does something: a sink that keeps
        SinkBase's empty one (or lacks it: a sink of the protocol's first version lacks `forget`)
        is skipped, on the worker's path of every frame.  Keyed by the list's length as well: a
        sink appended later (a test's) is seen."""
        key = (method, len(self.sinks))
        calls = self._callers.get(key)
        if calls is None:
            empty = getattr(SinkBase, method, None)
            calls = self._callers[key] = [(i, fn) for i, fn in ((i, getattr(s, method, None)) for i, s in
                                                                enumerate(self.sinks))
                                          if fn is not None and getattr(fn, "__func__", None) is not empty]
        return calls

    def fan(self, method: str, *args, only=None, start: int = 0) -> None:
        """Call `method` on every sink in order (from `start`); a sink that raises is counted
        (`sink_errors`, by its class), logged at its first error and every 1000th, and the next
        sinks still get the call: a broken recorder or viewer never stops the estimates.  An
        `estimate` that returns the inputs its sink commanded (--control's) is followed by a
        `command` to the sinks after it."""
        for i, fn in self._calls(method):
            if i < start:
                continue
            sink = self.sinks[i]
            if only is not None and not only(sink):
                continue
            try:
                commanded = fn(*args)
                if commanded is not None and method == "estimate":
                    self.fan("command", *args[:3], commanded, start=i + 1)
            except Exception:  # (logged) one sink's failure is that sink's
                name = type(sink).__name__
                self.sink_errors[name] += 1
                n = self.sink_errors[name]
                if n == 1 or n % 1000 == 0:
                    log.exception("sink %s failed in %s (%d so far); the other sinks go on", name, method, n,
                                  extra=fields("sink_failed", counters={"sink_errors": n}))

    def emit(self, ch, seq, t, est, arrival, flags=0) -> None:
        latency = time.perf_counter() - arrival
        self.latency.observe(latency)
        self.published()
        self.fan("estimate", ch.plant, seq, t, est, latency, flags)
        ch.published(arrival, seq, t, est)

    def assured(self, ch, y, released, feedforward: bool) -> None:
        """Run-time assurance for one plant's frame (recurrent outside fallback: the neural
        estimate goes out before the shadow steps)."""
        def monitor(seq, t, d, source, u_nn, u_pde):
            self.fan("monitor", ch.plant, seq, t, d, source, u_nn, u_pde)

        resync_to, switches = ch.shadow.release(y, released, feedforward,
                                                lambda seq, t, est, arrival, flags: self.emit(ch, seq, t, est, arrival,
                                                                                             flags), monitor)
        for seq, d, fallback in switches:
            log.warning("plant %r: %s at seq %d (divergence %.3g)", ch.plant,
                        "fallback to the PDE observer" if fallback else "back to the neural observer", seq, d,
                        extra=fields("fallback" if fallback else "fallback_return", ch.plant))
        if resync_to is not None:
            ch.observer.resync(resync_to)
