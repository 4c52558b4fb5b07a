"""The `edge-observer run` daemon: Zenoh measurement source -> per-plant observer -> sinks.

Wiring only; the pieces are `PlantChannel` (validation, counters, queue, observer),
the observers of `edge_runtime.observers`, `RerunSink`, and zenoh's own publishers,
queryable and liveliness token.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
import uuid

import numpy as np

from edge_runtime.model import ModelInfo
from edge_runtime.observers import make_observer, make_session, push_many
from edge_runtime.plant import PlantChannel
from edge_runtime.protocol import FrameError, decode_frame, encode_frame

log = logging.getLogger("edge-observer")


class Daemon:
    def __init__(self, session, info: ModelInfo, prefix: str = "edge-observer", plants=(), backend: str = "onnx",
                 hop: int | None = None, threads: int = 1, rerun=None, max_plants: int = 64, queue_limit: int = 64,
                 daemon_id: str | None = None, log_every: float = 5.0):
        self.session, self.info, self.prefix = session, info, prefix.rstrip("/")
        self.backend, self.hop, self.rerun = backend, hop, rerun
        self.fixed_plants = list(plants)
        self.max_plants, self.queue_limit = max_plants, queue_limit
        self.id = daemon_id or f"{os.uname().nodename}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.log_every = log_every
        self.onnx_session = None if backend == "classical" else make_session(info.path, threads)
        self.channels: dict[str, PlantChannel] = {}
        self.publishers: dict = {}
        self.refused_plants = 0
        self.unknown_keys = 0
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.stopping = threading.Event()
        self.started = time.time()
        self._subs = []

    # --- zenoh side ------------------------------------------------------------------
    def _plant_of(self, key: str, suffix: str) -> str | None:
        head, tail = self.prefix + "/", "/" + suffix
        if not (key.startswith(head) and key.endswith(tail)):
            return None
        plant = key[len(head):-len(tail)]
        return plant if plant and "/" not in plant else None

    def channel(self, plant: str) -> PlantChannel | None:
        with self.lock:
            ch = self.channels.get(plant)
            if ch is None:
                if len(self.channels) >= self.max_plants:
                    self.refused_plants += 1
                    if self.refused_plants == 1 or self.refused_plants % 1000 == 0:
                        log.warning("plant limit %d reached: refusing plant %r (%d frames refused so far)",
                                    self.max_plants, plant, self.refused_plants)
                    return None
                obs = make_observer(self.info, self.backend, self.hop, session=self.onnx_session)
                ch = self.channels[plant] = PlantChannel(plant, obs, self.info.measurements, self.queue_limit)
                log.info("new plant %r", plant)
            return ch

    def _on_y(self, sample):
        try:  # zenoh only logs what a callback raises: never let it escape
            arrival = time.perf_counter()
            plant = self._plant_of(str(sample.key_expr), "y")
            if plant is None or self.stopping.is_set():
                self.unknown_keys += plant is None
                return
            ch = self.channel(plant)
            if ch is not None:
                ch.offer(sample.payload.to_bytes(), arrival)
                self.wake.set()
        except Exception:  # noqa: BLE001
            log.exception("measurement handler failed")

    def _on_reset(self, sample):
        try:
            plant = self._plant_of(str(sample.key_expr), "reset")
            ch = self.channel(plant) if plant else None
            if ch is None:
                return
            data = sample.payload.to_bytes()
            state = None
            if data:
                try:
                    state = decode_frame(data).values.reshape(-1)
                except FrameError as e:
                    ch.rejected[e.reason] += 1
                    return
                if state.size != self.info.nx * self.info.states:
                    ch.rejected["reset_shape"] += 1
                    return
                state = state.reshape(self.info.nx, self.info.states)
            ch.offer_reset(state)
            self.wake.set()
        except Exception:  # noqa: BLE001
            log.exception("reset handler failed")

    def _on_truth(self, sample):
        try:
            plant = self._plant_of(str(sample.key_expr), "truth")
            if plant and self.rerun is not None:
                f = decode_frame(sample.payload.to_bytes())
                if f.values.size == self.info.nx * self.info.states:
                    self.rerun.truth_frame(plant, f.seq, f.t, f.values.reshape(self.info.nx, self.info.states))
        except Exception:  # noqa: BLE001
            log.debug("truth frame ignored", exc_info=True)

    def _on_status(self, query):
        try:
            query.reply(query.key_expr, json.dumps(self.status()))
        except Exception:  # noqa: BLE001
            log.exception("status query failed")

    def status(self) -> dict:
        with self.lock:
            plants = {p: ch.status() for p, ch in self.channels.items()}
        return {"daemon": self.id, "uptime_s": round(time.time() - self.started, 3), "backend": self.backend,
                "model": {"path": str(self.info.path), "benchmark": self.info.benchmark, "kind": self.info.kind,
                          "window": self.info.window, "hop": self.hop, "test_rel_l2": self.info.test_rel_l2},
                "plants": plants, "plants_refused_frames": self.refused_plants, "unknown_keys": self.unknown_keys}

    # --- worker ----------------------------------------------------------------------
    def _publish(self, ch: PlantChannel, seq, t, est, arrival):
        pub = self.publishers.get(ch.plant)
        if pub is None:
            pub = self.publishers[ch.plant] = self.session.declare_publisher(f"{self.prefix}/{ch.plant}/estimate")
        pub.put(encode_frame(seq, t, est))
        ch.counters["published"] += 1
        ch.record_latency(arrival)
        if self.rerun is not None:
            self.rerun.estimate(ch.plant, seq, t, est, time.perf_counter() - arrival)

    def work_once(self) -> bool:
        """One frame from every plant that has one: validated per plant, stepped together."""
        with self.lock:
            channels = list(self.channels.values())
        ready = []
        for ch in channels:
            item = ch.take()
            if item is None:
                continue
            if item[0] == "reset":
                ch.reset(item[1])
            elif ch.admit(*item):
                ready.append((ch, item[0]))
            if item[0] != "reset" and self.rerun is not None:
                self.rerun.measurement(ch.plant, item[0].seq, item[0].t, item[0].values)
        if not ready:
            return any(ch.pending() for ch in channels)
        try:
            results = push_many([ch.observer for ch, _ in ready], [f.values for _, f in ready])
        except Exception:  # noqa: BLE001 - a failing step must not stop the daemon
            log.exception("observer step failed for %s; observers restarted", [ch.plant for ch, _ in ready])
            for ch, _ in ready:
                ch.rejected["internal"] += 1
                ch.reset(None)
            return True
        for (ch, _), estimates in zip(ready, results):
            for seq, t, est, arr in ch.release(estimates):
                self._publish(ch, seq, t, est, arr)
        return True

    def _worker(self):
        next_log = time.time() + self.log_every
        while True:
            if not self.work_once() and not any(ch.pending() for ch in list(self.channels.values())):
                if self.stopping.is_set():
                    return
                self.wake.wait(0.05)
                self.wake.clear()
            if time.time() >= next_log:
                next_log = time.time() + self.log_every
                self.log_counters()

    def log_counters(self):
        for plant, s in self.status()["plants"].items():
            lat = s["latency_us"] or {}
            log.info("plant %s: received %d accepted %d published %d rejected %d %s gaps %d dropped %d resets %d "
                     "latency p50 %.0f us p99 %.0f us", plant, s["received"], s["accepted"], s["published"],
                     s["rejected_total"], s["rejected"], s["gaps"], s["dropped_overload"], s["resets"],
                     lat.get("p50", float("nan")), lat.get("p99", float("nan")))

    # --- life cycle ------------------------------------------------------------------
    def start(self):
        keys = [f"{self.prefix}/{p}" for p in self.fixed_plants] or [f"{self.prefix}/*"]
        for key in keys:
            self._subs.append(self.session.declare_subscriber(f"{key}/y", self._on_y))
            self._subs.append(self.session.declare_subscriber(f"{key}/reset", self._on_reset))
            self._subs.append(self.session.declare_subscriber(f"{key}/truth", self._on_truth))
        self.queryable = self.session.declare_queryable(f"{self.prefix}/@status/{self.id}", self._on_status)
        self.token = self.session.liveliness().declare_token(f"{self.prefix}/@alive/{self.id}")
        self.thread = threading.Thread(target=self._worker, name="observer-worker", daemon=True)
        self.thread.start()
        log.info("serving %s (%s, %s backend) as %s on %s", self.info.path.name, self.info.kind, self.backend,
                 self.id, ", ".join(keys))

    def stop(self, timeout: float = 5.0):
        """Stop taking input, finish what is queued, flush Rerun, close zenoh."""
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        self.stopping.set()
        self.wake.set()
        self.thread.join(timeout)
        self.log_counters()
        if self.rerun is not None:
            self.rerun.close()
        self.token.undeclare()
        self.queryable.undeclare()
        self.session.close()


def run_until_signal(daemon: Daemon) -> int:
    done = threading.Event()

    def handler(signum, _frame):
        log.info("signal %d: stopping", signum)
        done.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    daemon.start()
    while not done.wait(0.2):
        pass
    daemon.stop()
    return 0
