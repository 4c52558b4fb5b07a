"""The `edge-observer run` daemon: measurement source -> per-plant observer -> sinks.

Wiring only.  The pieces: a `Transport` (edge_runtime.wire.transport: zenoh, or in memory),
`KeySpace` (which keys exist, what a plant id may be), the `ChannelTable` (which plants are
served: admission, eviction, retired counts; the cluster's host), each plant's `PlantChannel`
(intake: decoding, validation, counters, queue, the plant's observer), a `ModelSlot` (the model,
its runner, the observer and shadow factories), the `Swapper` (proposals, canaries,
promotions), the `Emitter` (the sinks, in order), the status (edge_runtime.serve.status) as a
queryable and a liveliness token, and with `--cluster` a `ClusterMember` (edge_runtime.serve.cluster)
that decides which plants are this daemon's.  The `Worker` (edge_runtime.serve.worker) runs the
rounds that step the observers.  Threads: see docs/architecture.md (who may touch what); only
the worker (the baton's holder) touches observers.
"""
from __future__ import annotations

import collections
import json
import logging
import os
import signal
import threading
import time
import uuid

from edge_runtime.core.channel_table import ChannelTable
from edge_runtime.serve.cluster import ClusterMember
from edge_runtime.serve.daemon_config import (ASSURANCE_FRAMES_MAX, BACKENDS, DAY_S, LIMITS, RATIO_MAX,  # noqa: F401 - re-exported
                                        STALE_MIN_S, DaemonConfig)
from edge_runtime.serve.emitter import Emitter
from edge_runtime.core.histogram import Histogram, latency_buckets
from edge_runtime.wire.keys import KeySpace, check_id
from edge_runtime.core.logs import fields
from edge_runtime.core.model import ModelInfo
from edge_runtime.core.observers import value_bounds
from edge_runtime.core.channel import counter_totals
from edge_runtime.wire.protocol import decode_frame
from edge_runtime.core.sinks import EstimatePublisher, Sink
from edge_runtime.core.slot import ModelSlot
from edge_runtime.serve.status import daemon_status
from edge_runtime.operations.supervision import Notifier
from edge_runtime.lifecycle.swapper import Swapper
from edge_runtime.serve.worker import Worker

log = logging.getLogger("edge-observer")


class Daemon:
    """`Daemon(transport, info, config, sinks)`; `sinks` default: the estimate publisher on
    the transport.  `runner`: an `OnnxRunner` to use instead of the slot's own (a test's
    stand-in).  `notifier`: systemd supervision (edge_runtime.operations.supervision; default: none,
    `run` passes `Notifier.from_environment()`): READY after start, WATCHDOG from the worker
    loop while it is healthy, STOPPING at stop."""

    def __init__(self, transport, info: ModelInfo, config: DaemonConfig | None = None,
                 sinks: list[Sink] | None = None, runner=None, notifier: Notifier | None = None):
        self.transport = transport
        self.config = config = config or DaemonConfig()
        self.keys = KeySpace(config.prefix)
        self.id = check_id(config.daemon_id or f"{os.uname().nodename}-{os.getpid()}-{uuid.uuid4().hex[:6]}",
                           "daemon id")
        config.check_model(info)  # refused at start, not at every frame
        # one runner (one onnxruntime session) for every plant: their frames are stepped together
        self.slot = ModelSlot.build(info, config.backend, config.hop, config.threads,
                                    config.assurance if config.shadow else None, runner, config.gains, config.anchor)
        self.frame_interval = config.frame_interval or info.h
        stale_after = config.stale_after if config.stale_after is not None else max(10 * self.frame_interval,
                                                                                   STALE_MIN_S)
        self.table = ChannelTable(config, lambda: self.slot, stale_after, value_bounds(info),
                                  lambda ch: self.worker.schedule(ch),
                                  config.deadline if config.deadline is not None else self.frame_interval)
        self.channels, self.lock = self.table.channels, self.table.lock  # (the table's, under their old names)
        self.counters = collections.Counter()  # daemon-wide: bad keys, plant errors
        self.swaps = Swapper(self)
        self.latency = Histogram(latency_buckets(info.h))  # arrival -> publication (the worker's)
        self.emitter = Emitter(list(sinks) if sinks is not None else [EstimatePublisher(transport, self.keys)],
                               self.latency, lambda: self.swaps.by_generation.update((self.swaps.generation,)))
        self.sinks = self.emitter.sinks
        self.emitter.fan("attached", self)  # a sink that reads the daemon's state gets its face once
        self.stopping = threading.Event()
        self.started = time.time()
        self._declared = []
        self.notifier = notifier or Notifier(None)
        self.worker = Worker(self)
        self.member = ClusterMember(self.table, transport, self.keys, self.id, h=info.h,
                                    queue_limit=config.queue_limit, max_plants=config.max_plants,
                                    warmup=config.cluster_warmup, lease_s=config.lease_s) if config.cluster else None
        self.table.member = self.member

    # the worker's face on the daemon, as callers since 0.4 use it (d.work_once(), d.tick(),
    # d.ready, d.health, d.thread, the step statistics, ...): edge_runtime.serve.worker owns them
    WORKER_FACE = frozenset({"work_once", "tick", "batch_cap", "schedule", "ready", "wake", "baton", "health", "thread",
                             "step_seconds", "step_us_per_plant", "batch_sizes", "run"})

    def __getattr__(self, name):
        if name in Daemon.WORKER_FACE and "worker" in self.__dict__:
            return getattr(self.__dict__["worker"], name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def info(self) -> ModelInfo:
        return self.slot.info

    @property
    def runner(self):
        return self.slot.runner

    # --- the transport's side: any of its threads --------------------------------------
    def _plant(self, key: str, suffix: str) -> str | None:
        plant, problem = self.keys.plant_of(key, suffix)
        if problem:
            self.counters[problem] += 1
            if self.counters[problem] == 1 or self.counters[problem] % 1000 == 0:
                log.warning("%s: refused a frame on %r (%d so far)", problem, key[:200], self.counters[problem],
                            extra=fields("frame_refused", counters={problem: self.counters[problem]}))
        return plant

    def _on_frame(self, suffix: str, key: str, payload: bytes) -> None:
        """A plant's `y`, `reset` or `coeffs` frame: into its channel's queue, in order (a
        parameter-varying plant may announce its coefficients before its first frame); in a
        cluster the member decides first whether the plant is this daemon's."""
        arrival = time.perf_counter()
        plant = self._plant(key, suffix)
        if plant is None or (self.stopping.is_set() and suffix != "reset"):
            return
        if self.member is None:
            ch = self.table.channel(plant)
        else:
            admit = {"y": lambda: self.member.admit(plant, payload, arrival),
                     "reset": lambda: self.member.admit_reset(plant),
                     "coeffs": lambda: self.member.admit_coeffs(plant, payload)}[suffix]
            with self.lock:
                ch = self.table.channel(plant) if admit() else None
        if ch is None:
            return
        ready = ch.offer(payload, arrival) if suffix == "y" else \
            ch.offer_reset(payload) if suffix == "reset" else ch.offer_coeffs(payload)
        if ready:
            self.worker.arrived(ch, arrival if suffix == "y" else None)

    def _on_truth(self, key: str, payload: bytes) -> None:
        plant = self._plant(key, "truth")
        if plant is None:
            return
        try:
            f = decode_frame(payload)
        except ValueError:
            return  # a truth frame is for display only: a malformed one is simply not shown
        info = self.info
        if f.values.size == info.nx * info.states:
            self.emitter.fan("truth_frame", plant, f.seq, f.t, f.values.reshape(info.nx, info.states),
                             only=lambda sink: sink.wants_truth)

    def coeffs_of(self, plant: str):
        """Worker (a sink's call): the plant's coefficients in force [nx, P], or None."""
        ch = self.table.get(plant)
        return None if ch is None else ch.coeffs

    def status(self) -> dict:
        return daemon_status(self)

    def log_counters(self):
        for plant, s in self.status()["plants"].items():
            lat = s["latency_us"] or {}
            log.info("plant %s: received %d accepted %d published %d rejected %d %s gaps %d dropped %d resets %d "
                     "non-finite estimates %d latency p50 %.0f us p99 %.0f us", plant, s["received"], s["accepted"],
                     s["published"], s["rejected_total"], s["rejected"], s["gaps"], s["dropped_overload"],
                     s["resets"], s["non_finite_estimate"], lat.get("p50", float("nan")), lat.get("p99", float("nan")),
                     extra=fields("plant_counters", plant, {**counter_totals(s), "health": s["health"],
                                                            "latency_us": lat or None}))

    # --- life cycle ------------------------------------------------------------------
    def subscriptions(self) -> list[tuple[str, object]]:
        """(key expression, handler) of everything the daemon listens to (`start` declares
        them; an in-memory test may too)."""
        wanted = ["y", "reset"] + (["truth"] if any(s.wants_truth for s in self.sinks) else []) + \
            (["coeffs"] if self.info.coeff_names else [])

        def handler(suffix):
            return self._on_truth if suffix == "truth" else lambda key, payload: self._on_frame(suffix, key, payload)

        subs = [(self.keys.subscription(plant, suffix), handler(suffix))
                for plant in self.config.plants or [None] for suffix in wanted]
        if self.swaps.models is not None:
            subs.append((self.keys.admin(self.id, "model"), self.swaps.on_admin_model))
        return subs

    def start(self):
        if self.transport.token_exists(self.keys.alive(self.id)):  # two daemons under one id would serve twice
            raise ValueError(f"daemon id {self.id!r} is already in use on this network "
                             f"(its token {self.keys.alive(self.id)} exists): choose another --id")
        for key, handler in self.subscriptions():
            self._declared.append(self.transport.subscribe(key, handler))
        self._declared.append(self.transport.serve(self.keys.status(self.id),
                                                   lambda: json.dumps(self.status()).encode(), "application/json"))
        self._declared.append(self.transport.declare_token(self.keys.alive(self.id)))
        if self.member is not None:
            self.member.join()
        if self.swaps.models is not None:
            self.swaps.models.start()
        warm_up_s = self.slot.warm_up()  # the first call of a session is the slowest: not on a plant's frame
        self.notifier.ready()  # subscribed, warmed up: systemd may start what depends on it
        self.worker.start()
        log.info("serving %s (%s, %s backend) as %s under %s/%s (warm-up step %.1f ms); a frame every %.4g ms "
                 "expected per plant, each estimate due within %.4g ms", self.info.path.name, self.info.kind,
                 self.config.backend, self.id, self.keys.prefix, ",".join(self.config.plants) or "*", warm_up_s * 1e3,
                 self.frame_interval * 1e3, self.table.deadline * 1e3, extra=fields("serving"))
        info, plant = self.info, (self.config.plants or ["<plant>"])[0]
        log.info("a sensor puts %d float32 values per frame (%s) on %s (docs/daemon.md, the frame protocol); the "
                 "estimates come on %s, the status answers a get on %s", info.frame_width,
                 ", ".join(info.measurement_names + info.input_names), self.keys.key(plant, "y"),
                 self.keys.key(plant, "estimate"), self.keys.status(self.id), extra=fields("serving_keys"))

    def stop(self, timeout: float = 5.0):
        """Stop taking input, finish what is queued, flush the sinks, close the transport."""
        self.notifier.stopping()
        self.stopping.set()
        if self.swaps.models is not None:
            self.swaps.models.stop()
        if self.member is not None:
            self.member.leave()
        for d in reversed(self._declared):
            d.undeclare()
        self._declared = []
        self.worker.stop(timeout)
        self.log_counters()
        plants = [ch.status() for ch in self.table.values()]
        late, published = sum(p["late"] for p in plants), sum(p["published"] for p in plants)
        kept_up = late <= self.config.late_threshold * max(published, 1)
        log.info("stopping: %d of %d estimates came after their %.4g ms deadline: the daemon %s", late, published,
                 self.table.deadline * 1e3, "kept up" if kept_up else "did NOT keep up",
                 extra=fields("stopped", counters={"late": late, "published": published}))
        self.emitter.fan("close")  # each sink closes even if one fails: nothing recorded is lost
        self.transport.close()
        self.notifier.close()


def run_until_signal(daemon: Daemon, started=None) -> int:
    """Start, serve until SIGTERM or SIGINT, stop.  `started()`: called once serving (the CLI's
    where-to-reach-me line: after a refused start there is nothing to reach)."""
    done = threading.Event()

    def handler(signum, _frame):
        log.info("signal %d: stopping", signum, extra=fields("stopping"))
        done.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    daemon.start()
    if started is not None:
        started()
    while not done.wait(0.2):
        pass
    daemon.stop()
    return 0
