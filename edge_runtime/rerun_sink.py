"""Streaming estimates to Rerun: a file (--rerun-save) or a viewer (--rerun-connect).

Logging runs on its own thread behind a bounded queue, off the estimate path: encoding a
profile costs a few hundred microseconds, as much as a model step.  When the queue is
full, entries are dropped and counted (`dropped`), never the estimates themselves.
"""
from __future__ import annotations

import json
import queue
import threading

import numpy as np


class RerunSink:
    def __init__(self, info, save: str | None = None, connect: str | None = None, app_id: str = "edge-observer",
                 max_pending: int = 20000):
        self.pending: queue.Queue = queue.Queue(max_pending)
        self.dropped = 0
        self.thread = threading.Thread(target=self._drain, name="rerun-sink", daemon=True)
        self._init(info, save, connect, app_id)
        self.thread.start()

    def _submit(self, method, *args):
        try:
            self.pending.put_nowait((method, args))
        except queue.Full:
            self.dropped += 1

    def _drain(self):
        while True:
            item = self.pending.get()
            if item is None:
                return
            method, args = item
            try:
                method(*args)
            except Exception:  # noqa: BLE001 - a visualisation problem must not stop the daemon
                self.dropped += 1

    def measurement(self, *args):
        self._submit(self._measurement, *args)

    def estimate(self, *args):
        self._submit(self._estimate, *args)

    def truth_frame(self, *args):
        self._submit(self._truth_frame, *args)

    def _init(self, info, save, connect, app_id):
        import rerun as rr

        self.rr, self.info = rr, info
        self.rec = rr.RecordingStream(app_id)
        if save:
            self.rec.save(save)
        if connect:
            self.rec.connect_grpc(connect)
        self.rec.log("model", rr.TextDocument(json.dumps(info.meta, indent=1)), static=True)
        self.rec.log("grid", rr.AnyValues(x=info.x.tolist()), static=True)
        self.truth: dict = {}

    def _time(self, seq: int, t: float):
        self.rec.set_time("seq", sequence=int(seq))
        self.rec.set_time("frame_time", duration=float(t))

    def _profiles(self, path: str, state: np.ndarray):
        for s, name in enumerate(self.info.state_names):
            self.rec.log(f"{path}/{name}", self.rr.LineStrips2D([np.stack([self.info.x, state[:, s]], axis=1)]))

    def _measurement(self, plant: str, seq: int, t: float, values: np.ndarray):
        self._time(seq, t)
        for name, v in zip(self.info.measurement_names, values):
            self.rec.log(f"plants/{plant}/y/{name}", self.rr.Scalars(float(v)))

    def _estimate(self, plant: str, seq: int, t: float, state: np.ndarray, latency_s: float):
        self._time(seq, t)
        self._profiles(f"plants/{plant}/estimate", state)
        self.rec.log(f"plants/{plant}/latency_us", self.rr.Scalars(latency_s * 1e6))
        truth = self.truth.get((plant, seq))
        if truth is not None:
            err = np.linalg.norm(state - truth) / max(np.linalg.norm(truth), 1e-12)
            self.rec.log(f"plants/{plant}/error_vs_truth", self.rr.Scalars(float(err)))

    def _truth_frame(self, plant: str, seq: int, t: float, state: np.ndarray):
        self._time(seq, t)
        self._profiles(f"plants/{plant}/truth", state)
        self.truth[(plant, seq)] = state
        if len(self.truth) > 4096:  # keep the lookup bounded
            self.truth.pop(next(iter(self.truth)))

    def close(self):
        """Log everything still queued, then flush and write the footer."""
        self.pending.put(None)
        self.thread.join()
        self.rec.flush()
        self.rec.disconnect()
