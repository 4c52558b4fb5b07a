"""The daemon's worker: its rounds, where observers are stepped (one holder of the baton at a time).

A round takes one frame from every plant that had work when it began (the ready queue: each
channel with queued work once), validates them per plant, steps them together batch by batch
(`batch_cap`) and hands what the observers release to the emitter; the clock (`tick`, every
TICK_S) is where time passes (stale, contested, late, eviction).  Who runs a round: the
`observer-worker` thread (`run`), or, with `inline` (the default), the transport thread whose
frame finds the baton free, no other plant waiting and the daemon idle (`arrived`; issue 36:
no thread hand-off on the path of a plant at its pace).  The baton is the one guard: whoever
holds it owns the observers, the shadows and every validation counter (docs/architecture.md).

It reads the daemon's wiring (`d`: table, swaps, emitter, slot/info, config, member, counters,
notifier, stopping, log_counters) and owns the rest: the ready queue, the baton, the step
statistics, the batch-size histogram, the worker's health and its thread.
"""
from __future__ import annotations

import collections
import logging
import math
import threading
import time

from edge_runtime.core.batch_cost import BatchCost
from edge_runtime.core.channel import PlantChannel
from edge_runtime.core.histogram import Histogram, batch_buckets
from edge_runtime.core.logs import fields
from edge_runtime.core.observers import push_many
from edge_runtime.operations.supervision import WorkerHealth

TICK_S = 0.5  # how often the worker lets time pass (stale states, eviction)
log = logging.getLogger("edge-observer")


class Worker:
    """`Worker(daemon)`: built by the daemon after its table, swapper and emitter."""

    def __init__(self, d):
        self.d = d
        self.frame_interval = d.frame_interval
        self.inline = d.config.inline
        # channels with queued work, each once (PlantChannel.scheduled): the worker visits
        # these, not every plant, so a quiet fleet of thousands costs nothing per frame
        self.ready: collections.deque[PlantChannel] = collections.deque()
        self.wake = threading.Event()
        # who may run a round (observers, the ready queue's consumer side): the worker thread, or
        # a transport thread stepping a frame inline; one at a time
        self.baton = threading.Lock()
        self.stopped = False  # stop() holds the baton from then on
        self.round_end = -math.inf  # perf_counter at the end of the last round (the baton holder's)
        self.next_tick = self.next_log = 0.0
        self.batch_sizes = Histogram(batch_buckets(d.config.max_batch))  # plants per observer call
        self.step_us_per_plant: float | None = None  # running mean of the observer call's cost per plant
        self.cost = BatchCost(d.config.max_batch)  # what calls of each size cost: the batch cap's source
        self.step_seconds = 0.0  # seconds spent in observer calls in all
        self.health = WorkerHealth()
        self.thread: threading.Thread | None = None  # from start()

    def start(self) -> None:
        self.thread = threading.Thread(target=self.run, name="observer-worker", daemon=True)
        self.thread.start()

    def stop(self, timeout: float) -> None:
        """After the daemon stopped taking input: the thread drains what is queued and ends; an
        inline round in flight on a transport thread ends before the sinks close, none starts
        after (the baton stays taken)."""
        self.wake.set()
        if self.thread is not None:  # (an in-process daemon driven by hand has no worker thread)
            self.thread.join(timeout)
        if not self.stopped:
            self.stopped = self.baton.acquire(timeout=timeout)

    def schedule(self, ch: PlantChannel) -> None:
        """A channel whose offer made it ready: into the worker's ready queue, and wake it."""
        self.ready.append(ch)
        self.wake.set()

    def arrived(self, ch: PlantChannel, arrival: float | None) -> None:
        """A transport callback's frame made `ch` ready.  With `inline` (the default) a
        measurement that finds the baton free, no other plant waiting, and the daemon idle (its
        plant's previous frame at least half a frame interval ago, the last round ended at least
        a quarter of one ago) is stepped right here, on the transport's thread: no thread
        hand-off (results/realtime.md).  A burst is not (its frames waited in the socket while
        a round ran, so they come right after it): they go to the bounded queue, where overload
        drops the oldest, while the transport's thread keeps reading.  Otherwise, and for
        whatever is left, the worker is woken.  (Never under the table's lock: the baton is
        only tried, never waited for.)"""
        self.ready.append(ch)
        paced = arrival is not None and arrival - ch.last_arrival >= 0.5 * self.frame_interval and \
            arrival - self.round_end >= 0.25 * self.frame_interval
        if arrival is not None:
            ch.last_arrival = arrival  # (the transport's threads' alone: a pacing hint, not a counter)
        if self.inline and paced and len(self.ready) == 1 and self.baton.acquire(blocking=False):
            try:
                self._round()
            finally:
                self.baton.release()
            if not self.ready:
                return
        self.wake.set()

    def work_once(self) -> bool:
        """One frame from every plant that had work when the round began: validated per plant,
        stepped together.  False when no plant had work."""
        self.d.swaps.round()
        while self.d.table.closed:
            plant = self.d.table.closed.popleft()
            if self.d.table.get(plant) is None:  # (not served again meanwhile)
                self.d.emitter.fan("forget", plant)
        ready = []
        for _ in range(len(self.ready)):
            ch = self.ready.popleft()
            if ch.closed:  # given up to another cluster member
                continue
            try:
                m = ch.next_measurement()
            except Exception as e:  # noqa: BLE001 - this plant's failure is this plant's
                self._plant_failed(ch, "intake", e)
                m = None
            if m is not None:
                ready.append((ch, m))
                self.d.emitter.fan("measurement", ch.plant, m.frame.seq, m.frame.t, m.frame.values)
            if ch.still_ready():
                self.ready.append(ch)
        if not ready:
            return bool(self.ready)
        start = 0
        while start < len(ready):  # step and publish batch by batch: the first plants need not wait
            cap = self.batch_cap(len(ready) - start)
            self._step_batch(ready[start:start + cap])
            start += cap
        return True

    def batch_cap(self, waiting: int | None = None) -> int:
        """Plants per observer call: at most --max-batch, and no more than calls of that size
        were measured to finish within half a frame interval (`frame_interval`: the model's h
        unless the plants send less often; the worker is not held longer than that by one call,
        whatever the fleet's size, but for a probe of the next size up), unless the `waiting`
        plants could not all be served within a frame interval that way: then the size that
        costs least per plant (core.batch_cost)."""
        return self.cost.cap(0.5 * self.frame_interval, time.monotonic(), waiting, self.frame_interval)

    def _step_batch(self, ready):
        canary = self.d.swaps.canary
        if canary is not None:
            for ch, _ in ready:
                canary.before_step(ch)
        # what the observers take: a plant with a shadow may gate a measurement (assurance.Shadow.gate)
        values = [m.frame.values if ch.shadow is None else ch.shadow.gate(m.frame.values) for ch, m in ready]
        try:
            t0 = time.perf_counter()
            results = push_many([ch.observer for ch, _ in ready], values)
            spent = time.perf_counter() - t0
            self.batch_sizes.observe(len(ready))
            self.step_seconds += spent
            per_plant = spent * 1e6 / len(ready)
            prev = self.step_us_per_plant
            self.step_us_per_plant = per_plant if prev is None else 0.8 * prev + 0.2 * per_plant
            self.cost.observe(len(ready), spent, time.monotonic())
        except Exception:  # (logged) a failing step must not stop the daemon
            log.exception("observer step failed for %s; observers restarted", [ch.plant for ch, _ in ready][:20],
                          extra=fields("observer_failed"))
            for ch, _ in ready:
                ch.step_failed()
            return
        if canary is not None:
            canary.step([(ch, v) for (ch, _), v, est in zip(ready, values, results) if not isinstance(est, Exception)])
        feedforward = self.d.info.kind != "recurrent"
        for (ch, m), v, estimates in zip(ready, values, results):
            if isinstance(estimates, Exception):  # this plant's own step failed: it restarts alone
                log.warning("plant %r: observer step failed (%s); observer restarted", ch.plant, estimates,
                            extra=fields("observer_failed", ch.plant))
                ch.step_failed()
                continue
            try:
                released = ch.release(estimates)
                if not released and estimates:  # withheld: both observers restarted, the shadow skips this frame too
                    log.warning("plant %r: non-finite or out-of-range estimate withheld, observer restarted", ch.plant,
                                extra=fields("estimate_withheld", ch.plant))
                    continue
                if ch.shadow is None:
                    for seq, t, est, arrival in released:
                        self.d.emitter.emit(ch, seq, t, est, arrival)
                else:
                    self.d.emitter.assured(ch, v, released, feedforward)
            except Exception as e:  # noqa: BLE001 - this plant's failure is this plant's
                self._plant_failed(ch, "release", e)

    def _plant_failed(self, ch: PlantChannel, where: str, error: Exception) -> None:
        """One plant's code raised (a defect, never its input: input is validated): the plant's
        observers restart, the others are served on; counted (`plant_errors`) and logged."""
        self.d.counters["plant_errors"] += 1
        log.error("plant %r: %s failed (%s: %s); its observer restarted", ch.plant, where, type(error).__name__,
                  str(error)[:200], extra=fields("plant_failed", ch.plant))
        try:
            ch.step_failed()
        except Exception:  # noqa: BLE001 - a channel that cannot restart is closed and made anew on its next frame
            self.d.table.drop(ch, "it failed to restart")

    def tick(self, now: float | None = None) -> None:
        """Where time passes (the worker, every TICK_S): stale, contested and late states, eviction
        by --evict-after, a cluster member's hang check."""
        now = time.monotonic() if now is None else now
        channels = self.d.table.values()
        for ch in channels:
            for event, message in ch.tick(now):
                log.warning("plant %r: %s", ch.plant, message,
                            extra=fields(event, ch.plant, {k: ch.counters[k] for k in ("contested", "late")}))
        self.d.table.tick(now, channels)
        if self.d.member is not None:
            self.d.member.tick(now)

    def _round(self, tick: bool = False) -> bool:
        """One worker round (under the baton): time passing when due (`tick`), then
        `work_once`.  A failure is counted, logged and survived (health)."""
        try:
            if tick and time.monotonic() >= self.next_tick:
                self.next_tick = time.monotonic() + TICK_S
                self.tick()
            busy = self.work_once()
            self.round_end = time.perf_counter()
            if tick and time.time() >= self.next_log:
                self.next_log = time.time() + self.d.config.log_every
                self.d.log_counters()
            self.health.ok()
            return busy
        except Exception:  # (logged) the worker outlives any one failure; counted, logged, in the status
            n = self.health.failed()
            if n == 1 or n % 1000 == 0:
                log.exception("worker round failed (%d so far); serving on", n,
                              extra=fields("worker_failed", counters={"worker_errors": n}))
            return False

    def run(self):
        self.next_log = time.time() + self.d.config.log_every
        while True:
            if self.health.round():  # a ping per healthy round, not on a timer: a stuck or failing worker stops them
                self.d.notifier.watchdog()
            with self.baton:
                busy = self._round(tick=True)
            if not busy and not self.ready:
                if self.d.stopping.is_set():
                    return
                self.wake.wait(0.05)
                self.wake.clear()
