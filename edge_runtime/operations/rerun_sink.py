"""Streaming estimates to Rerun: a file (--rerun-save) or a viewer (--rerun-connect).

Logging runs on its own thread behind a bounded queue, off the estimate path: encoding a
profile costs a few hundred microseconds, as much as a model step.  When the queue is
full, entries are dropped and counted (`dropped`), never the estimates themselves.
"""
from __future__ import annotations

import json
import logging
import queue
import threading
import time

import numpy as np

from edge_runtime.core.errors import rel_l2_global


CLOSE_TIMEOUT_S = 5.0  # a stop waits at most this long for Rerun (a viewer that is not there never answers)
# the SDK's batcher (issue 37: recordings of thousands of small chunks): a chunk at most every
# half second or 4,096 rows, so a live viewer lags by half a second at most
BATCH_FLUSH_S, BATCH_ROWS = 0.5, 4096
# each profile's colour (RGB): the truth grey, the published estimate blue, the neural observer
# orange and the PDE observer green
PROFILE_COLORS = {"truth": (140, 140, 140), "estimate": (31, 119, 180), "neural": (255, 127, 14), "pde": (44, 160, 44)}
log = logging.getLogger("edge-observer")


class RerunSink:
    wants_truth = True  # it draws the true state beside the estimates

    def __init__(self, info, save: str | None = None, connect: str | None = None, app_id: str = "edge-observer",
                 max_pending: int = 20000, control: bool = False):
        """`control`: the daemon runs a control sink (`--control`), whose commanded U is drawn."""
        self.control = control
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

    def monitor(self, *args):
        self._submit(self._monitor, *args)

    def command(self, *args):
        self._submit(self._command, *args)

    def _init(self, info, save, connect, app_id):
        import rerun as rr  # only when a Rerun sink is asked for (the SDK takes ~0.6 s to import)

        self.rr, self.info = rr, info
        self.rec = rr.RecordingStream(app_id, batcher_config=rr.ChunkBatcherConfig(flush_tick=BATCH_FLUSH_S,
                                                                                  flush_num_rows=BATCH_ROWS))
        if save:
            self.rec.save(save)
        if connect:
            log.info("Rerun: streaming to %s (a viewer must listen there: rerun --serve-web --bind 127.0.0.1; the "
                     "SDK waits a few seconds for it at start and at stop)", connect)
            self.rec.connect_grpc(connect)
        self.rec.log("model", rr.TextDocument(json.dumps(info.meta, indent=1)), static=True)
        self.rec.log("grid", rr.AnyValues(x=info.x.tolist()), static=True)
        self.x32 = np.asarray(info.x, np.float32)
        self.truth: dict = {}
        self.plants: list[str] = []
        self.rec.send_blueprint(self._blueprint())

    def _blueprint(self):
        """The layout first: per plant (the first 8; then one view over all), the profiles of
        truth, published estimate, neural and PDE observer (a plot over x per state field), the
        measurements and the latency over time, and over time the divergence,
        the estimate's source (0 neural, 1 PDE observer) and the errors; in a closed loop, U: as applied (the
        frame's inputs, a closed-loop model's) and as commanded (`--control`'s)."""
        import rerun.blueprint as rrb  # (as above)

        def plant_views(origin, name):
            # profiles over x in a plot view per state field (issue 37: a 2-D spatial view scales its
            # axes equally, so a field of hundreds over x in [0, 1] drew as a vertical line)
            profiles = [rrb.BarChartView(origin=origin, name=f"{name}: {field} over x (truth, estimate, neural, PDE)",
                                         contents=[f"$origin/{who}/{field}" for who in PROFILE_COLORS])
                        for field in self.info.state_names]
            return rrb.Vertical(*profiles,
                                rrb.Horizontal(rrb.TimeSeriesView(origin=origin, name=f"{name}: measurements y",
                                                                  contents=["$origin/y/**"]),
                                               rrb.TimeSeriesView(origin=origin, name=f"{name}: latency (us)",
                                                                  contents=["$origin/latency_us"])),
                                rrb.TimeSeriesView(origin=origin, name=f"{name}: divergence, source, errors",
                                                   contents=["$origin/divergence", "$origin/source",
                                                             "$origin/error_vs_truth"]),
                                *([rrb.TimeSeriesView(origin=origin, name=f"{name}: boundary input U",
                                                      contents=["$origin/input/**", "$origin/command/**"])]
                                  if self.info.input_names or self.control else []),
                                name=name)

        tabs = [plant_views(f"/plants/{p}", p) for p in self.plants[:8]] or [plant_views("/plants", "plants")]
        return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=True)

    def _time(self, seq: int, t: float):
        self.rec.set_time("seq", sequence=int(seq))
        self.rec.set_time("frame_time", duration=float(t))

    def _profiles(self, path: str, state: np.ndarray):
        color = PROFILE_COLORS[path.rsplit("/", 1)[1]]
        for s, name in enumerate(self.info.state_names):
            self.rec.log(f"{path}/{name}", self.rr.BarChart(np.asarray(state[:, s], np.float32), abscissa=self.x32,
                                                            color=color))

    def _measurement(self, plant: str, seq: int, t: float, values: np.ndarray):
        self._time(seq, t)
        for name, v in zip(self.info.measurement_names, values):
            self.rec.log(f"plants/{plant}/y/{name}", self.rr.Scalars(float(v)))
        m = len(self.info.measurement_names)  # a closed-loop frame: the inputs applied follow
        for name, v in zip(self.info.input_names, values[m:]):
            self.rec.log(f"plants/{plant}/input/{name}", self.rr.Scalars(float(v)))

    def _command(self, plant: str, seq: int, t: float, values):
        self._time(seq, t)
        for v in values:
            self.rec.log(f"plants/{plant}/command/U", self.rr.Scalars(float(v)))

    def _estimate(self, plant: str, seq: int, t: float, state: np.ndarray, latency_s: float, flags: int = 0):
        if plant not in self.plants:
            self.plants.append(plant)
            if len(self.plants) <= 8:
                self.rec.send_blueprint(self._blueprint())
        self._time(seq, t)
        self._profiles(f"plants/{plant}/estimate", state)
        self.rec.log(f"plants/{plant}/latency_us", self.rr.Scalars(latency_s * 1e6))
        truth = self.truth.get((plant, seq))
        if truth is not None:
            err = rel_l2_global(state, truth)
            self.rec.log(f"plants/{plant}/error_vs_truth", self.rr.Scalars(float(err)))

    def _monitor(self, plant: str, seq: int, t: float, d: float, source: int, u_nn, u_pde):
        self._time(seq, t)
        self.rec.log(f"plants/{plant}/divergence", self.rr.Scalars(float(d)))
        # which observer the published estimate came from (0 neural, 1 PDE): its source, not the plant's health
        self.rec.log(f"plants/{plant}/source", self.rr.Scalars(float(source)))
        if source:  # outside fallback the neural profile is the published estimate: logged once
            self._profiles(f"plants/{plant}/neural", u_nn)
        if u_pde is not None:
            self._profiles(f"plants/{plant}/pde", u_pde)

    def _truth_frame(self, plant: str, seq: int, t: float, state: np.ndarray):
        self._time(seq, t)
        self._profiles(f"plants/{plant}/truth", state)
        self.truth[(plant, seq)] = state
        if len(self.truth) > 4096:  # keep the lookup bounded
            self.truth.pop(next(iter(self.truth)))

    def close(self, timeout: float = CLOSE_TIMEOUT_S):
        """Log what is still queued, then flush and write the footer, within `timeout` s in
        all: a viewer that never connected (--rerun-connect to nobody) costs a stop that
        much, not forever; what could not be delivered is logged, never raised."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.pending.put(None, timeout=0.1)
                break
            except queue.Full:
                if time.monotonic() > deadline:
                    break
        self.thread.join(max(0.0, deadline - time.monotonic()))
        left = self.pending.qsize()
        try:
            self.rec.flush(timeout_sec=max(0.1, deadline - time.monotonic()))
        except Exception as e:  # noqa: BLE001 - rerun raises RuntimeError for a sink that never connected
            log.warning("Rerun: not everything was delivered at stop (%s); %d entries were still queued",
                        str(e).splitlines()[0][:160], left)
        try:
            self.rec.disconnect()
        except Exception:  # noqa: BLE001 - already reported above
            pass
