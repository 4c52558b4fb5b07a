"""The `edge-observer run` daemon: measurement source -> per-plant observer -> sinks.

Wiring only.  The pieces: a `Transport` (edge_runtime.transport: zenoh, or in memory),
`KeySpace` (which keys exist, what a plant id may be), `PlantChannel` (intake: decoding,
validation, counters, queue, the plant's observer), a `ModelSlot` (the model, its runner,
the observer and shadow factories), a list of `Sink`s, the status as a queryable and a
liveliness token, and with `--cluster` a `ClusterMember` (edge_runtime.cluster) that
decides which plants are this daemon's.  Threads: see docs/architecture.md (who may touch
what); only the worker touches observers.
"""
from __future__ import annotations

import collections
import json
import logging
import math
import os
import signal
import threading
import time
import uuid
from dataclasses import dataclass, field

from edge_runtime.assurance import AssuranceConfig
from edge_runtime.cluster import ClusterMember
from edge_runtime.histogram import Histogram, batch_buckets, latency_buckets
from edge_runtime.keys import KeySpace, check_id, check_prefix
from edge_runtime.logs import fields
from edge_runtime.model import ModelInfo
from edge_runtime.observers import benchmark_problem, push_many, value_bounds
from edge_runtime.plant import CONTEST_WINDOW_S, CoeffRange, PlantChannel, WarmStart, counter_totals
from edge_runtime.protocol import decode_frame
from edge_runtime.sinks import EstimatePublisher, Sink
from edge_runtime.slot import ModelSlot
from edge_runtime.supervision import Notifier

BACKENDS = ("onnx", "classical", "neural-gains")
UNSERVED_IDS_KEPT = 1024  # plant ids refused at the plant limit that the status lists (the count is exact)
TICK_S = 0.5  # how often the worker lets time pass (stale states, eviction)
WORKER_STUCK_S = 5.0  # one worker round longer than this: the daemon is degraded (a call that never returns)
WORKER_FAILING_S = 2.0  # worker rounds failing for this long: degraded, and the watchdog pings stop

log = logging.getLogger("edge-observer")


STALE_MIN_S = 2.0  # the default `stale` time is 10 frame intervals, never less than this
DAY_S = 86400.0
# every numeric setting's range, its one home (issue 34): DaemonConfig checks these, the CLI's
# flag types are built from them.  Upper bounds where a larger value makes no sense (a frame
# interval of 1e305 s overflowed the batch cap; a 1e30 queue is no limit); (low, high, kind)
LIMITS = {
    "hop": (1, 100_000, int), "threads": (1, 256, int), "max_plants": (1, 1_000_000, int),
    "queue_limit": (1, 100_000, int), "max_batch": (1, 100_000, int), "canary_frames": (1, 1_000_000, int),
    "canary_plants": (1, 100_000, int),
    "log_every": (0, DAY_S, float), "stale_after": (0, 30 * DAY_S, float), "frame_interval": (0, 3600.0, float),
    "evict_after": (0, 30 * DAY_S, float), "cluster_warmup": (0, 3600.0, float), "lease_s": (0, 3600.0, float),
    "canary_margin": (0, 100.0, float),
}
ASSURANCE_FRAMES_MAX = 1_000_000  # --fallback-frames, --fallback-dwell, --monitor-warmup, --gate-hold
RATIO_MAX = 1e9  # --fallback-threshold, --innovation-gate (relative divergences)


@dataclass
class DaemonConfig:
    """What `edge-observer run` decides.  Checked here (`__post_init__`), so the API and the
    CLI refuse the same things: a bad value raises ValueError naming the field and its flag."""

    prefix: str = "edge-observer"
    plants: list[str] = field(default_factory=list)  # serve only these (default: any valid id)
    backend: str = "onnx"  # or "classical", "neural-gains" (parameter-varying plants)
    gains: str | None = None  # neural-gains: the gains model (default: <benchmark>-gains)
    anchor: bool = False  # onnx: a road model's steps anchored at each road's equilibrium (--anchor)
    hop: int | None = None  # feed-forward release step (default: the window)
    threads: int = 1  # onnxruntime intra-op threads
    max_plants: int = 64
    queue_limit: int = 64  # items that may wait per plant
    max_batch: int = 256  # plants per onnxruntime call: bounds how long one call holds the worker
    # seconds between a plant's frames on the wire (default: the model's h, real time); a plant
    # whose dimensionless dynamics run slower (a fleet on a 10 Hz field bus) sends less often,
    # and the worker may then batch more plants into one call (it keeps a call under half of it)
    frame_interval: float | None = None
    daemon_id: str | None = None
    log_every: float = 5.0  # seconds between counter log lines
    shadow: bool = False  # run the PDE observer beside the neural one (run-time assurance)
    assurance: AssuranceConfig = field(default_factory=AssuranceConfig)
    # seconds without an accepted frame: `stale` (default: 10 frame intervals, at least
    # STALE_MIN_S: rd-exp's 10 intervals are 12.5 ms, shorter than a GC pause or a reconnect)
    stale_after: float | None = None
    evict_after: float | None = None  # seconds stale before a plant is dropped (default: only when its slot is needed)
    cluster: bool = False  # share the prefix's plants with the other --cluster daemons on the network
    cluster_warmup: float | None = None  # seconds of standby-only watching before joining (default 1.5 frame intervals)
    # zenoh's transport lease (-c key transport/link/tx/lease, in ms there): how long the others
    # wait before they take a hung member's plants over; a member whose clock jumps past it rejoins
    lease_s: float = 10.0
    # the canary of a model swap (edge_runtime.lifecycle): frames per sampled plant before the
    # decision, the margin a candidate's divergence may exceed the serving model's by, the sample
    canary_frames: int = 200
    canary_margin: float = 0.1
    canary_plants: int = 64

    def __post_init__(self):
        def bad(name, flag, why):
            raise ValueError(f"{name} ({flag}) {why}")

        def whole(name, flag, low=None, high=None, optional=False):
            v = getattr(self, name)
            if v is None and optional:
                return
            low, high = low if low is not None else LIMITS[name][0], high if high is not None else LIMITS[name][1]
            if isinstance(v, bool) or not isinstance(v, int) or v < low or v > high:
                bad(name, flag, f"must be a whole number in [{low}, {high}], got {v!r}")

        def positive(name, flag, optional=True, zero=False):
            v = getattr(self, name)
            if v is None and optional:
                return
            high = LIMITS[name][1]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or \
                    (v == 0 and not zero) or v > high:
                bad(name, flag, f"must be a finite number {'>= 0' if zero else '> 0'} and <= {high:g}, got {v!r}")

        check_prefix(self.prefix)
        self.plants = [check_id(p, "plant id (--plant)") for p in self.plants]
        if self.daemon_id is not None:
            check_id(self.daemon_id, "daemon id (--id)")
        if self.backend not in BACKENDS:
            bad("backend", "--backend", f"must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        whole("hop", "--hop", optional=True)
        whole("threads", "--threads")
        whole("max_plants", "--max-plants")
        whole("queue_limit", "--queue")
        whole("max_batch", "--max-batch")
        positive("log_every", "--log-every", optional=False)
        positive("stale_after", "--stale-after")
        positive("frame_interval", "--frame-interval")
        positive("evict_after", "--evict-after")
        positive("cluster_warmup", "--cluster-warmup", zero=True)
        positive("lease_s", "-c transport/link/tx/lease", optional=False)
        whole("canary_frames", "--canary-frames")
        whole("canary_plants", "--canary-plants")
        positive("canary_margin", "--canary-margin", optional=False, zero=True)
        a = self.assurance
        if a.threshold is not None and not (math.isfinite(a.threshold) and 0 < a.threshold <= RATIO_MAX):
            bad("assurance.threshold", "--fallback-threshold", f"must be a finite number > 0, got {a.threshold!r}")
        if a.gate is not None and not (math.isfinite(a.gate) and 0 < a.gate <= RATIO_MAX):
            bad("assurance.gate", "--innovation-gate", f"must be a finite number > 0, got {a.gate!r}")
        for name, flag, low in (("frames", "--fallback-frames", 1), ("dwell", "--fallback-dwell", 1),
                                ("warmup", "--monitor-warmup", 0), ("gate_hold", "--gate-hold", 1)):
            v = getattr(a, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low or v > ASSURANCE_FRAMES_MAX:
                bad(f"assurance.{name}", flag, f"must be a whole number in [{low}, {ASSURANCE_FRAMES_MAX}], got {v!r}")
        if a.threshold is not None and not self.shadow:
            raise ValueError("--fallback-threshold needs --shadow")
        if a.gate is not None and not self.shadow:
            raise ValueError("--innovation-gate compares each measurement with the PDE observer's prediction: it needs --shadow")
        if self.cluster_warmup is not None and not self.cluster:
            raise ValueError("--cluster-warmup needs --cluster")
        if self.cluster and self.plants:
            raise ValueError("--cluster shares every plant of the prefix: not with --plant")
        if self.gains is not None and self.backend != "neural-gains":
            raise ValueError("--gains names the gains model of --backend neural-gains")
        if self.shadow and self.backend == "classical":
            raise ValueError("--shadow runs the classical observer beside a neural one: not with --backend classical")

    def check_model(self, info: ModelInfo) -> None:
        """What this configuration cannot do with this model (ValueError, one line): checked by
        the daemon and by `run --print-config`, before any socket."""
        if self.backend == "neural-gains":
            from edge_runtime.slot import ModelSlot

            ModelSlot.check_gains(info, self.gains)
        if self.anchor:
            from edge_runtime.observers import anchor_problem

            problem = anchor_problem(info, self.backend)
            if problem:
                raise ValueError(f"--anchor: {problem}")


class Daemon:
    """`Daemon(transport, info, config, sinks)`; `sinks` default: the estimate publisher on
    the transport.  `runner`: an `OnnxRunner` to use instead of the slot's own (a test's
    stand-in).  `notifier`: systemd supervision (edge_runtime.supervision; default: none,
    `run` passes `Notifier.from_environment()`): READY after start, WATCHDOG from the worker
    loop, STOPPING at stop."""

    def __init__(self, transport, info: ModelInfo, config: DaemonConfig | None = None,
                 sinks: list[Sink] | None = None, runner=None, notifier: Notifier | None = None):
        self.transport = transport
        self.config = config = config or DaemonConfig()
        self.keys = KeySpace(config.prefix)
        self.id = check_id(config.daemon_id or f"{os.uname().nodename}-{os.getpid()}-{uuid.uuid4().hex[:6]}",
                           "daemon id")
        if config.backend in ("classical", "neural-gains") or config.shadow:  # refuse at start, not at every frame
            problem = benchmark_problem(info)
            if problem:
                raise ValueError(f"{'--backend classical' if config.backend == 'classical' else '--shadow'} needs "
                                 f"the PDE observer, and {problem}")
        config.check_model(info)
        if info.kind == "recurrent" and config.hop is not None:
            raise ValueError("--hop applies to feed-forward models only")
        if info.window is not None and config.hop is not None and config.hop > info.window:
            raise ValueError(f"--hop must be in 1..{info.window} for this model, got {config.hop}")
        # one runner (one onnxruntime session) for every plant: their frames are stepped together
        self.slot = ModelSlot.build(info, config.backend, config.hop, config.threads,
                                    config.assurance if config.shadow else None, runner, config.gains, config.anchor)
        self._next_slot: ModelSlot | None = None
        self.generation = 1
        self.bounds = value_bounds(info)
        self.frame_interval = config.frame_interval or info.h
        self.stale_after = config.stale_after if config.stale_after is not None else \
            max(10 * self.frame_interval, STALE_MIN_S)
        self.sinks: list[Sink] = list(sinks) if sinks is not None else [EstimatePublisher(transport, self.keys)]
        self.channels: dict[str, PlantChannel] = {}
        # channels with queued work, each once (PlantChannel.scheduled): the worker visits
        # these, not every plant, so a quiet fleet of thousands costs nothing per frame
        self.ready: collections.deque[PlantChannel] = collections.deque()
        self.counters = collections.Counter()  # daemon-wide: refused plants, bad keys
        self.unserved: collections.OrderedDict[str, None] = collections.OrderedDict()  # ids refused at the limit
        self.next_tick = 0.0
        self.evictable: list[PlantChannel] = []  # stale plants at the last tick, longest silent last
        # guards the channel table, and in a cluster the routing of frames with the membership
        # changes (re-entrant: a rebalance creates and closes channels under it)
        self.lock = threading.RLock()
        self.wake = threading.Event()
        self.stopping = threading.Event()
        self.started = time.time()
        self._declared = []
        self.thread: threading.Thread | None = None  # the worker, from start()
        self.worker_round_at: float | None = None  # monotonic start of the worker's current round (the worker's)
        self.worker_failing_since: float | None = None  # first failure of an unbroken run of failing rounds
        self.member = ClusterMember(self, transport, self.keys, self.id, h=info.h, queue_limit=config.queue_limit,
                                    max_plants=config.max_plants, warmup=config.cluster_warmup,
                                    lease_s=config.lease_s) if config.cluster else None
        self.step_us_per_plant: float | None = None  # running mean of the observer call's cost per plant
        self.step_seconds = 0.0  # seconds spent in observer calls in all (the worker's)
        self.latency = Histogram(latency_buckets(info.h))  # arrival -> publication (the worker's)
        self.batch_sizes = Histogram(batch_buckets(config.max_batch))  # plants per observer call (the worker's)
        # counters of the plants no longer served here (evicted, given up): the daemon-wide
        # sums (--metrics) include them, so they never go down (under self.lock)
        self.retired = collections.Counter()
        self.sink_errors = collections.Counter()  # sink class -> calls that raised (the worker's)
        # plants no longer served (evicted, given up; any thread appends): the worker tells the sinks
        self.closed_plants: collections.deque[str] = collections.deque()
        self.notifier = notifier or Notifier(None)
        # model lifecycle: a proposal (any thread sets it) becomes the worker's canary
        self.models = None  # a lifecycle.ModelDir, when attached (--model-dir)
        self._proposed = None  # (slot, source, probe error) waiting for the worker
        self.canary = None  # lifecycle.Canary (the worker's)
        self.canary_deadline = 0.0  # monotonic time by which the canary must have decided
        self.last_swap: dict | None = None  # replaced whole, never mutated: any thread reads it
        self.by_generation = collections.Counter()  # estimates published per model generation (the worker's)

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

    def channel(self, plant: str) -> PlantChannel | None:
        with self.lock:
            ch = self.channels.get(plant)
            if ch is None:
                if self.member is not None and not self.member.owns(plant):
                    return None  # the member set changed since the frame was routed: not ours now
                if len(self.channels) >= self.config.max_plants and not self._evict_for(plant):
                    self._refuse(plant)
                    return None
                ch = self._new_channel(plant)
            return ch

    def _new_channel(self, plant: str) -> PlantChannel:
        """(under self.lock)"""
        slot = self.slot
        coeffs = CoeffRange(slot.info.nx, slot.info.coeff_names, slot.coeff_ranges()) if slot.info.coeff_names else None
        ch = self.channels[plant] = PlantChannel(plant, slot.observer(), slot.info.frame_width,
                                                 self.config.queue_limit, slot.shadow(), self.stale_after, self.bounds,
                                                 coeffs)
        self.unserved.pop(plant, None)
        log.info("new plant %r", plant, extra=fields("plant_new", plant))
        return ch

    def _refuse(self, plant: str) -> None:
        """(under self.lock) A plant over the limit: counted, listed in the status (unserved)."""
        self.counters["plants_refused_frames"] += 1
        self.unserved[plant] = None
        self.unserved.move_to_end(plant)
        if len(self.unserved) > UNSERVED_IDS_KEPT:
            self.unserved.popitem(last=False)
            self.counters["unserved_ids_forgotten"] += 1
        n = self.counters["plants_refused_frames"]
        if n == 1 or n % 1000 == 0:
            log.warning("plant limit %d reached: refusing plant %r (%d frames refused so far)",
                        self.config.max_plants, plant, n,
                        extra=fields("plant_refused", plant, {"plants_refused_frames": n}))

    def _evict_for(self, plant: str) -> bool:
        """(under self.lock) At the plant limit: drop the plant silent longest, if it is stale
        (silent for the stale time; a plant that never sent a valid frame counts from its
        first), to make room for `plant`."""
        now = time.monotonic()
        while self.evictable:  # stale plants, longest silent last, as the last tick found them (no scan per frame)
            victim = self.evictable.pop()
            if self.channels.get(victim.plant) is victim and victim.silent_for(now) > self.stale_after:
                self._evict(victim, f"to make room for plant {plant!r}")
                return True
        return False

    def _evict(self, ch: PlantChannel, why: str) -> None:
        """(under self.lock)"""
        del self.channels[ch.plant]
        ch.closed = True
        self.closed_plants.append(ch.plant)
        self.retired.update(counter_totals(ch.status()))
        self.counters["evicted"] += 1
        log.info("plant %r evicted after %.1f s of silence (%s); %d evicted so far", ch.plant,
                 ch.silent_for(time.monotonic()), why, self.counters["evicted"],
                 extra=fields("plant_evicted", ch.plant, {"evicted": self.counters["evicted"]}))

    # --- the narrow face a ClusterMember uses ----------------------------------------------
    def owned(self) -> list[str]:
        with self.lock:
            return list(self.channels)

    def give_up(self, plant: str):
        """Stop serving `plant` (another member owns it now): (seq, t, estimate, frame) of its
        last published estimate, or None."""
        with self.lock:
            ch = self.channels.pop(plant, None)
            if ch is None:
                return None
            ch.closed = True
            self.closed_plants.append(plant)
            self.retired.update(counter_totals(ch.status()))
            if ch.last_estimate is None:
                return None
            seq, t, est = ch.last_estimate
            return seq, t, est, ch.published_frame

    def take_over(self, plant: str, item: WarmStart) -> bool:
        """Serve `plant` from a takeover.  The channel is created (or found) and the WarmStart
        queued ahead of its frames in one step under the lock, so no frame can start the
        plant cold in between; the worker applies it (it alone touches observers)."""
        with self.lock:
            ch = self.channels.get(plant)
            if ch is None:
                if len(self.channels) >= self.config.max_plants and not self._evict_for(plant):
                    self._refuse(plant)
                    return False
                ch = self._new_channel(plant)
            ready = ch.offer_warm_start(item)
        if ready:
            self.schedule(ch)
        return True

    def plausible(self, values) -> bool:
        """A state frame's values: finite and within the benchmark's bounds."""
        info = self.info
        return values.size == info.nx * info.states and self.bounds.state_ok(values.reshape(info.nx, info.states))

    # --- handlers ------------------------------------------------------------------------
    def _on_y(self, key: str, payload: bytes) -> None:
        arrival = time.perf_counter()
        plant = self._plant(key, "y")
        if plant is None or self.stopping.is_set():
            return
        if self.member is None:
            ch = self.channel(plant)
        else:
            with self.lock:
                ch = self.channel(plant) if self.member.admit(plant, payload, arrival) else None
        if ch is not None and ch.offer(payload, arrival):
            self.schedule(ch)

    def _on_reset(self, key: str, payload: bytes) -> None:
        plant = self._plant(key, "reset")
        if plant is not None and self.member is not None and not self.member.admit_reset(plant):
            return
        ch = self.channel(plant) if plant else None
        if ch is not None and ch.offer_reset(payload):
            self.schedule(ch)

    def _on_coeffs(self, key: str, payload: bytes) -> None:
        """A parameter-varying plant's coefficients (sensor role): into its queue, in order with
        its measurements (a plant may announce them before its first frame)."""
        plant = self._plant(key, "coeffs")
        if plant is None or self.stopping.is_set():
            return
        if self.member is None:
            ch = self.channel(plant)
        else:  # every member keeps them (a takeover applies them); the owner's channel takes them now
            with self.lock:
                ch = self.channel(plant) if self.member.admit_coeffs(plant, payload) else None
        if ch is not None and ch.offer_coeffs(payload):
            self.schedule(ch)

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
            self._fan("truth_frame", plant, f.seq, f.t, f.values.reshape(info.nx, info.states),
                      only=lambda sink: sink.wants_truth)

    def schedule(self, ch: PlantChannel) -> None:
        """A channel whose offer made it ready: into the worker's ready queue, and wake it."""
        self.ready.append(ch)
        self.wake.set()

    def coeffs_of(self, plant: str):
        """Worker (a sink's call): the plant's coefficients in force [nx, P], or None."""
        ch = self.channels.get(plant)
        return None if ch is None else ch.coeffs

    def status(self) -> dict:
        # the table is copied under the lock, the plants' statuses (percentiles) built outside it:
        # a scrape of a thousand plants must not hold the lock that every frame takes
        with self.lock:
            channels = list(self.channels.items())
            retired = dict(self.retired)
        plants = {p: ch.status() for p, ch in channels}
        cfg, info, canary, by_gen = self.config, self.info, self.canary, dict(self.by_generation)
        worker = self.worker_state()
        return {"daemon": self.id, "uptime_s": round(time.time() - self.started, 3), "backend": cfg.backend,
                "health": worker["health"], "worker": worker,
                "sink_errors": dict(self.sink_errors),
                "model": {**info.identity(), "path": str(info.path), "window": info.window,
                          "hop": cfg.hop, "test_rel_l2": info.test_rel_l2},
                "generation": self.generation, "candidate": self._candidate_status(canary),
                "last_swap": self.last_swap, "estimates_by_generation": {str(g): n for g, n in by_gen.items()},
                "swaps": {k: self.counters[f"swaps_{k}"] for k in ("promoted", "rolled_back", "refused")},
                "admin_requests": self.counters["admin_requests"],
                "observer_step_s_total": round(self.step_seconds, 6),
                "observer_step_us_per_plant": self.step_us_per_plant,
                "histograms": {"latency_s": self.latency.snapshot(), "batch_size": self.batch_sizes.snapshot()},
                "retired": retired,
                "plants": plants, "batch_cap": self.batch_cap(), "plants_refused_frames": self.counters["plants_refused_frames"],
                "plants_unserved": len(self.unserved), "unserved": list(self.unserved)[-20:],
                "evicted": self.counters["evicted"], "stale_after_s": self.stale_after,
                "unknown_keys": self.counters["unknown_key"], "bad_plant_id": self.counters["bad_plant_id"],
                **(self.member.status(len(plants)) if self.member else {}),
                "shadow": cfg.shadow, "assurance": {"threshold": cfg.assurance.threshold, "frames": cfg.assurance.frames,
                                                    "dwell": cfg.assurance.dwell, "warmup": cfg.assurance.warmup,
                                                    "gate": cfg.assurance.gate, "gate_hold": cfg.assurance.gate_hold},
                # a sink with a status of its own (--control's) shows it under its name
                **{s.status_key: s.status() for s in self.sinks if getattr(s, "status_key", None)}}

    # --- model lifecycle (edge_runtime.lifecycle) -----------------------------------------
    def attach_models(self, models) -> None:
        """A `lifecycle.ModelDir` to take swaps from (before `start`: it adds the admin key)."""
        self.models = models

    def propose(self, slot: ModelSlot, source: str, probe_error: float | None = None) -> None:
        """A candidate that passed the gate (any thread): the worker runs its canary from its
        next round on."""
        self._proposed = (slot, source, probe_error)
        log.info("candidate %s (from %s, probe error %s): canary on up to %d plants for %d frames each",
                 slot.info.path.name, source, "n/a" if probe_error is None else f"{probe_error:.3g}",
                 self.config.canary_plants, self.config.canary_frames, extra=fields("candidate"))
        self.wake.set()

    def busy_with_candidate(self) -> bool:
        return self._proposed is not None or self.canary is not None

    def swap_refused(self, name: str, source: str, reason: str) -> None:
        """A candidate the gate refused (any thread): counted, logged, in the status."""
        self._swap_outcome("refused", name, source, reason)

    def _swap_outcome(self, outcome: str, name: str, source: str, reason: str) -> None:
        self.counters[f"swaps_{outcome}"] += 1
        self.last_swap = {"outcome": outcome, "candidate": name, "source": source, "reason": reason,
                          "at": round(time.time(), 3), "generation": self.generation}
        (log.info if outcome == "promoted" else log.warning)("model swap %s: %s (%s): %s", outcome.replace("_", " "),
                                                             name, source, reason, extra=fields(f"swap_{outcome}"))

    def _candidate_status(self, canary) -> dict | None:
        if canary is not None:
            return {"state": "canary", **canary.status()}
        proposed = self._proposed
        if proposed is not None:
            info = proposed[0].info
            return {"state": "proposed", "name": info.path.stem, "sha256": info.sha256, "source": proposed[1],
                    "probe_error": proposed[2]}
        return None

    def _on_admin_model(self, key: str, payload: bytes) -> None:
        """`<prefix>/@admin/<id>/model`: a file name in --model-dir (who may put here is the
        access-control config's to say: the `admin` role)."""
        self.counters["admin_requests"] += 1
        if self.models is not None:
            self.models.request(bytes(payload[:256]).decode("utf-8", "replace").strip())

    def _canary_round(self) -> None:
        """(worker, at a round's start) Start a proposed canary; end a decided or stale one."""
        if self._proposed is not None:
            slot, source, _ = self._proposed
            self._proposed = None
            from edge_runtime.lifecycle import Canary

            self.canary = Canary(slot, self.slot, self.config.canary_frames, self.config.canary_margin,
                                 self.config.canary_plants, source)
            self.canary_deadline = time.monotonic() + max(30.0, 20 * self.config.canary_frames * self.info.h)
        canary = self.canary
        if canary is None:
            return
        decided = canary.decision()
        name = canary.slot.info.path.name
        if decided is None and time.monotonic() > self.canary_deadline:
            decided = (False, f"timed out: {canary.judged} frames judged on {len(canary.plants)} plants")
        if decided is None:
            return
        self.canary = None
        promote, reason = decided
        if promote:
            self._apply_swap(canary.slot)
        elif self.models is not None:  # a restart must not serve what the canary rolled back
            self.models.rolled_back(canary.slot.info, reason)
        self._swap_outcome("promoted" if promote else "rolled_back", name, canary.source, reason)

    # --- worker ----------------------------------------------------------------------
    def swap_model(self, slot: ModelSlot) -> None:
        """Serve `slot` from the worker's next round on (any thread may ask)."""
        self._next_slot = slot
        self.wake.set()

    def _apply_swap(self, slot: ModelSlot) -> None:
        """Worker, between rounds: every plant continues from its last estimate in `slot`."""
        with self.lock:
            channels = list(self.channels.values())
            self.slot = slot
        for ch in channels:
            ch.observer = slot.continue_from(ch.observer)
        self.generation += 1
        log.info("serving %s from now on (generation %d)", slot.info.path.name, self.generation,
                 extra=fields("model_swapped"))

    def work_once(self) -> bool:
        """One frame from every plant that had work when the round began: validated per plant,
        stepped together.  False when no plant had work."""
        if self._next_slot is not None:
            slot, self._next_slot = self._next_slot, None
            self._apply_swap(slot)
        while self.closed_plants:
            plant = self.closed_plants.popleft()
            if plant not in self.channels:  # (not served again meanwhile)
                self._fan("forget", plant)
        if self.canary is not None or self._proposed is not None:
            try:
                self._canary_round()
            except Exception as e:
                canary, self.canary, self._proposed = self.canary, None, None
                if canary is not None:
                    log.exception("the canary failed", extra=fields("canary_failed"))
                    self._swap_outcome("rolled_back", canary.slot.info.path.name, canary.source,
                                       f"the canary failed: {type(e).__name__}: {str(e)[:160]}")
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
                self._fan("measurement", ch.plant, m.frame.seq, m.frame.t, m.frame.values)
            if ch.still_ready():
                self.ready.append(ch)
        if not ready:
            return bool(self.ready)
        start = 0
        while start < len(ready):  # step and publish batch by batch: the first plants need not wait
            cap = self.batch_cap()
            self._step_batch(ready[start:start + cap])
            start += cap
        return True

    def batch_cap(self) -> int:
        """Plants per observer call: at most --max-batch, and no more than the last calls'
        cost per plant lets finish within half a frame interval (`frame_interval`: the model's h
        unless the plants send less often; the worker is never held
        longer than that by one call, whatever the fleet's size)."""
        if self.step_us_per_plant is None:
            return self.config.max_batch
        return max(1, min(self.config.max_batch, int(0.5 * self.frame_interval * 1e6 / self.step_us_per_plant)))

    def _step_batch(self, ready):
        canary = self.canary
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
        except Exception:
            log.exception("observer step failed for %s; observers restarted", [ch.plant for ch, _ in ready][:20],
                          extra=fields("observer_failed"))
            for ch, _ in ready:
                ch.step_failed()
            return
        if canary is not None:
            canary.step([(ch, v) for (ch, _), v, est in zip(ready, values, results) if not isinstance(est, Exception)])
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
                        self._emit(ch, seq, t, est, arrival)
                else:
                    self._assured(ch, v, released)
            except Exception as e:  # noqa: BLE001 - this plant's failure is this plant's
                self._plant_failed(ch, "release", e)

    def _plant_failed(self, ch: PlantChannel, where: str, error: Exception) -> None:
        """One plant's code raised (a defect, never its input: input is validated): the plant's
        observers restart, the others are served on; counted (`internal`) and logged."""
        self.counters["plant_errors"] += 1
        log.error("plant %r: %s failed (%s: %s); its observer restarted", ch.plant, where, type(error).__name__,
                  str(error)[:200], extra=fields("plant_failed", ch.plant))
        try:
            ch.step_failed()
        except Exception:  # noqa: BLE001 - a channel that cannot restart is closed and made anew on its next frame
            with self.lock:
                if self.channels.get(ch.plant) is ch:
                    self._evict(ch, "it failed to restart")

    def _fan(self, method: str, *args, only=None) -> None:
        """Call `method` on every sink in order; a sink that raises is counted (`sink_errors`,
        by its class), logged at its first error and every 1000th, and the next sinks still get
        the call: a broken recorder or viewer never stops the estimates."""
        for sink in self.sinks:
            fn = getattr(sink, method, None)  # (a sink of the protocol's first version lacks `forget`)
            if fn is None or (only is not None and not only(sink)):
                continue
            try:
                fn(*args)
            except Exception:
                name = type(sink).__name__
                self.sink_errors[name] += 1
                n = self.sink_errors[name]
                if n == 1 or n % 1000 == 0:
                    log.exception("sink %s failed in %s (%d so far); the other sinks go on", name, method, n,
                                  extra=fields("sink_failed", counters={"sink_errors": n}))

    def _emit(self, ch, seq, t, est, arrival, flags=0):
        latency = time.perf_counter() - arrival
        self.latency.observe(latency)
        self.by_generation[self.generation] += 1
        self._fan("estimate", ch.plant, seq, t, est, latency, flags)
        ch.published(arrival, seq, t, est)

    def _assured(self, ch, y, released):
        """Run-time assurance for one plant's frame: assurance.Shadow.release decides, this
        only emits (recurrent outside fallback: the neural estimate before the shadow steps)."""
        def monitor(seq, t, d, source, u_nn, u_pde):
            self._fan("monitor", ch.plant, seq, t, d, source, u_nn, u_pde)

        resync_to, switches = ch.shadow.release(y, released, self.info.kind != "recurrent",
                                                lambda seq, t, est, arrival, flags: self._emit(ch, seq, t, est, arrival,
                                                                                              flags), monitor)
        for seq, d, fallback in switches:
            log.warning("plant %r: %s at seq %d (divergence %.3g)", ch.plant,
                        "fallback to the PDE observer" if fallback else "back to the neural observer", seq, d,
                        extra=fields("fallback" if fallback else "fallback_return", ch.plant))
        if resync_to is not None:
            ch.observer.resync(resync_to)

    def tick(self, now: float | None = None) -> None:
        """Where time passes (the worker, every TICK_S): stale states, eviction by --evict-after."""
        now = time.monotonic() if now is None else now
        with self.lock:
            channels = list(self.channels.values())
        for ch in channels:
            began = ch.tick(now)
            if began is not None:
                log.warning("plant %r: two sources fight over its seqs (%d frames out of order, %d accepted in the "
                            "last %.1f s): a second sensor or a forger on its key; health contested", ch.plant,
                            began[0], began[1], CONTEST_WINDOW_S, extra=fields("plant_contested", ch.plant,
                                                                     {"contested": ch.counters["contested"]}))
        stale = sorted((c for c in channels if c.silent_for(now) > self.stale_after), key=lambda c: c.silent_for(now))
        with self.lock:
            self.evictable = stale
        evict_after = self.config.evict_after
        if evict_after is not None:
            with self.lock:
                for ch in [c for c in self.channels.values() if c.silent_for(now) > self.stale_after + evict_after]:
                    self._evict(ch, f"--evict-after {evict_after:g}")
        if self.member is not None:
            self.member.tick(now)

    def _worker(self):
        next_log = time.time() + self.config.log_every
        while True:
            self.worker_round_at = time.monotonic()
            # here, not on a timer: a stuck worker stops the pings; a worker that keeps failing does too
            if self.worker_failing_since is None:
                self.notifier.watchdog()
            try:
                if time.monotonic() >= self.next_tick:
                    self.next_tick = time.monotonic() + TICK_S
                    self.tick()
                busy = self.work_once()
                if time.time() >= next_log:
                    next_log = time.time() + self.config.log_every
                    self.log_counters()
                self.worker_failing_since = None
            except Exception:  # noqa: BLE001 - the worker outlives any one failure; counted, logged, in the status
                self._worker_failed()
                busy = False
            if not busy and not self.ready:
                if self.stopping.is_set():
                    return
                self.wake.wait(0.05)
                self.wake.clear()

    def _worker_failed(self) -> None:
        """A round that raised past every per-plant guard: counted, logged (first of an episode
        and every 1000th), the round's state dropped; after WORKER_FAILING_S of failing rounds
        the daemon is `degraded` and stops the systemd watchdog's pings (a restart may help)."""
        self.counters["worker_errors"] += 1
        n = self.counters["worker_errors"]
        now = time.monotonic()
        if self.worker_failing_since is None:
            self.worker_failing_since = now
        if n == 1 or n % 1000 == 0:
            log.exception("worker round failed (%d so far); serving on", n, extra=fields("worker_failed",
                                                                                          counters={"worker_errors": n}))

    def worker_state(self, now: float | None = None) -> dict:
        """The worker's health, from any thread: `ok`, or `degraded` with the reason (dead,
        stuck past WORKER_STUCK_S in one round, or failing for WORKER_FAILING_S)."""
        now = time.monotonic() if now is None else now
        thread = self.thread
        age = None if self.worker_round_at is None else now - self.worker_round_at
        state = {"alive": thread is not None and thread.is_alive(), "round_age_s": None if age is None else round(age, 3),
                 "errors": self.counters["worker_errors"]}
        reason = None
        if thread is not None and not thread.is_alive() and not self.stopping.is_set():
            reason = "the worker thread has died"
        elif age is not None and age > WORKER_STUCK_S and not self.stopping.is_set():
            reason = f"the worker has been in one round for {age:.1f} s"
        elif self.worker_failing_since is not None and now - self.worker_failing_since > WORKER_FAILING_S:
            reason = f"worker rounds have failed for {now - self.worker_failing_since:.1f} s"
        return {**state, "health": "ok" if reason is None else "degraded", **({"reason": reason} if reason else {})}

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
        handlers = {"y": self._on_y, "reset": self._on_reset, "truth": self._on_truth, "coeffs": self._on_coeffs}
        subs = [(self.keys.subscription(plant, suffix), handlers[suffix])
                for plant in self.config.plants or [None] for suffix in wanted]
        if self.models is not None:
            subs.append((self.keys.admin(self.id, "model"), self._on_admin_model))
        return subs

    def start(self):
        if self.transport.token_exists(self.keys.alive(self.id)):  # two daemons under one id would serve twice
            raise ValueError(f"daemon id {self.id!r} is already in use on this network "
                             f"(its token {self.keys.alive(self.id)} exists): choose another --id")
        for key, handler in self.subscriptions():
            self._declared.append(self.transport.subscribe(key, handler))
        self._declared.append(self.transport.serve(self.keys.status(self.id),
                                                   lambda: json.dumps(self.status()).encode()))
        self._declared.append(self.transport.declare_token(self.keys.alive(self.id)))
        if self.member is not None:
            self.member.join()
        if self.models is not None:
            self.models.start()
        warm_up_s = self.slot.warm_up()  # the first call of a session is the slowest: not on a plant's frame
        self.notifier.ready()  # subscribed, warmed up: systemd may start what depends on it
        self.thread = threading.Thread(target=self._worker, name="observer-worker", daemon=True)
        self.thread.start()
        log.info("serving %s (%s, %s backend) as %s under %s/%s (warm-up step %.1f ms)", self.info.path.name,
                 self.info.kind, self.config.backend, self.id, self.keys.prefix, ",".join(self.config.plants) or "*",
                 warm_up_s * 1e3, extra=fields("serving"))

    def stop(self, timeout: float = 5.0):
        """Stop taking input, finish what is queued, flush the sinks, close the transport."""
        self.notifier.stopping()
        self.stopping.set()
        if self.models is not None:
            self.models.stop()
        if self.member is not None:
            self.member.leave()
        for d in reversed(self._declared):
            d.undeclare()
        self._declared = []
        self.wake.set()
        if self.thread is not None:  # (an in-process daemon driven by hand has no worker thread)
            self.thread.join(timeout)
        self.log_counters()
        self._fan("close")  # each sink closes even if one fails: nothing recorded is lost
        self.transport.close()
        self.notifier.close()


def run_until_signal(daemon: Daemon) -> int:
    done = threading.Event()

    def handler(signum, _frame):
        log.info("signal %d: stopping", signum, extra=fields("stopping"))
        done.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    daemon.start()
    while not done.wait(0.2):
        pass
    daemon.stop()
    return 0
