"""`edge-observer record`: a plain consumer that writes what goes over a prefix to a
recording (`sim.recording`, MCAP): measurements, estimates (their flags ride in the
frames), monitor frames, resets and true states, bit for bit.

Threads: the transport's callbacks only append (key, payload, arrival) to a bounded queue
(`queue` items; when it is full the newest frame is dropped and counted, never blocking a
zenoh thread); one writer thread owns the `RecordingWriter` and the file.  The loss-free
rate on this machine is measured by `benchmarks/record_rate.py` (`results/record.md`).
"""
from __future__ import annotations

import collections
import json
import threading
import time

from edge_runtime.wire.keys import KeySpace
from sim.frames import frame_seq
from sim.recording import RecordingWriter

RECORDED = ("y", "estimate", "monitor", "reset", "truth")


class Recorder:
    def __init__(self, transport, out, prefix: str = "edge-observer", plants=(), max_bytes: int | None = None,
                 queue: int = 100_000):
        self.transport, self.keys, self.plants = transport, KeySpace(prefix), list(plants)
        self.queue: collections.deque = collections.deque()
        self.queue_limit = queue
        self.counters = collections.Counter()
        self.wake, self.stopping = threading.Event(), threading.Event()
        self.closed = False
        model = self._model_identity()
        self.writer = RecordingWriter(out, {"prefix": self.keys.prefix, "plants": self.plants or "*",
                                            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                            "model": json.dumps(model) if model else ""}, max_bytes)
        self.thread = threading.Thread(target=self._write_loop, name="recording-writer", daemon=True)
        self._declared = []

    def _model_identity(self) -> dict | None:
        """The serving model of the first daemon that answers on the prefix (for `label`)."""
        try:
            for _, payload in self.transport.get(self.keys.all_status(), timeout=1.0):
                return json.loads(payload).get("model")
        except Exception:  # noqa: BLE001 - no daemon yet: the recording says so
            return None
        return None

    def start(self) -> None:
        self.thread.start()
        for suffix in RECORDED:
            for plant in self.plants or [None]:
                self._declared.append(self.transport.subscribe(self.keys.subscription(plant, suffix),
                                                               self._on_sample(suffix)))

    def _on_sample(self, suffix: str):
        def on(key: str, payload: bytes) -> None:
            plant, problem = self.keys.plant_of(key, suffix)
            if problem:
                self.counters[f"refused_{problem}"] += 1
                return
            if self.closed:
                self.counters["after_stop"] += 1
                return
            self.counters["received"] += 1
            if len(self.queue) >= self.queue_limit:
                self.counters["dropped_queue_full"] += 1
                return
            self.queue.append((time.time_ns(), key, plant, suffix, bytes(payload)))
            self.wake.set()
        return on

    def _write_loop(self) -> None:
        while True:
            self._drain()
            if self.stopping.is_set():
                return
            self.wake.wait(0.05)
            self.wake.clear()

    def _drain(self) -> None:
        while self.queue:
            log_time, key, plant, suffix, payload = self.queue.popleft()
            self.writer.write(key, plant, suffix, payload, log_time, frame_seq(payload) if len(payload) >= 16 else 0)
            self.counters["written"] += 1

    def stop(self) -> list:
        """Undeclare, write what is queued, close the file: the recording's files."""
        for d in self._declared:
            d.undeclare()
        self._declared = []
        # callbacks already under way still deliver after the undeclare (a backlog at a high
        # rate): wait until the count holds still, so that nothing received is left unwritten
        deadline, last = time.monotonic() + 5.0, -1
        while self.counters["received"] != last and time.monotonic() < deadline:
            last = self.counters["received"]
            time.sleep(0.2)
        self.stopping.set()
        self.wake.set()
        self.thread.join()
        self._drain()  # what a callback still queued: the writer thread is done, this thread owns the file now
        self.closed = True
        return self.writer.close()
