"""The daemon without a network: the real intake, observers, run-time assurance and sinks
on an in-memory transport (`edge_runtime.testing.memory_bus.MemoryBus`), with a recorder session that
keeps every put by key, in order.  Timing assurance is off unless the config sets `deadline`
(the test drives the worker by hand: arrival-to-publication times are the harness's), and so
is inline stepping unless `inline=True` (a put then only queues, as the tests expect).  Used by the hostile-input tests, the run-time assurance
study and the soak benchmark, so each exercises the daemon's own path frame by frame,
deterministically, without sockets."""
from __future__ import annotations

import collections
import dataclasses

import numpy as np

from edge_runtime.serve.daemon import LIMITS, Daemon, DaemonConfig
from edge_runtime.wire.keys import KeySpace
from edge_runtime.wire.protocol import decode_frame, encode_frame
from edge_runtime.core.sinks import EstimatePublisher
from edge_runtime.testing.memory_bus import MemoryBus


class Recorder:
    """A session on the bus that keeps every put it sees (`puts`: [(key, payload)]), except the
    one put `skip` names (the test's own sensor put, however the bus orders its deliveries; an
    inline daemon publishes while that put is delivered)."""

    def __init__(self, bus: MemoryBus, key_expr: str = "**"):
        self.session = bus.session()
        self.puts: list[tuple[str, bytes]] = []
        self.skip: tuple[str, bytes] | None = None
        self.session.subscribe(key_expr, self._on)

    def _on(self, key: str, payload: bytes) -> None:
        if self.skip is not None and self.skip[0] == key and self.skip[1] is payload:
            self.skip = None
            return
        self.puts.append((key, payload))


class InProcessDaemon:
    """`put(key, payload)` is a sensor's put on the bus (the daemon's subscriptions take it on
    this thread); `drain()` runs the worker until nothing is queued, then its clock;
    `frames(plant, suffix)` decodes what went out.  `extra_sinks` follow the estimate
    publisher on the bus in the daemon's sink list; `publisher(transport, keys)` builds that
    publisher (a benchmark's timed one); `notifier`: the daemon's systemd notifier.  Its
    subscriptions are declared here, so `daemon.start()` (the worker thread) is optional."""

    def __init__(self, info, config: DaemonConfig | None = None, extra_sinks=(), runner=None, publisher=None,
                 notifier=None, inline: bool = False):
        self.bus = MemoryBus()
        self.recorder = Recorder(self.bus)
        config = config or DaemonConfig(daemon_id="inprocess")
        if config.deadline is None:  # the test drives the worker: its latencies are the harness's, not the daemon's
            config = dataclasses.replace(config, deadline=LIMITS["deadline"][1])
        config = dataclasses.replace(config, inline=inline)
        transport = self.bus.session()
        sinks = [(publisher or EstimatePublisher)(transport, KeySpace(config.prefix)), *extra_sinks]
        self.daemon = Daemon(transport, info, config, sinks, runner, notifier)
        self.sensor = self.bus.session()
        for key, handler in self.daemon.subscriptions():
            self.daemon.transport.subscribe(key, handler)

    def __getattr__(self, name):
        # the daemon's own face (status(), channels, work_once(), tick(), ...) on this object
        return getattr(self.__dict__["daemon"], name)

    @property
    def puts(self) -> list[tuple[str, bytes]]:
        """Everything the daemon published, in order."""
        return self.recorder.puts

    def put(self, key: str, payload: bytes) -> None:
        self.recorder.skip = (key, payload)  # (delivery is synchronous: not the sensor's own put)
        try:
            self.sensor.put(key, payload)
        finally:
            self.recorder.skip = None

    def start_worker(self) -> None:
        """The daemon's own worker thread, in real time (its subscriptions are this harness's,
        declared once: `daemon.start()` would declare them again and every frame would arrive
        twice).  Stop it with `daemon.stop()`."""
        self.daemon.worker.start()

    def drain(self) -> None:
        """The worker's work until nothing is queued, then its clock (`tick`)."""
        d = self.daemon
        while d.work_once() or d.ready:
            pass
        d.tick()

    def frames(self, plant: str, suffix: str = "estimate") -> list:
        key = self.daemon.keys.key(plant, suffix)
        return [decode_frame(p) for k, p in self.recorder.puts if k == key]

    def clear(self) -> None:
        """Forget what was recorded (a long run must not grow the recorder)."""
        self.recorder.puts.clear()

    def stream(self, ys: np.ndarray, h: float, plants: list[str]) -> dict:
        """ys [P, K, M]: frame k (seq k, t = k h) of every plant, then the worker, frame by
        frame (so plants are batched as the daemon batches them).  Returns, per plant, the
        published estimates [K', nx, S], their flags and the monitor frames [K', 2]."""
        keys = [self.daemon.keys.key(p, "y") for p in plants]
        for k in range(ys.shape[1]):
            for key, y in zip(keys, ys[:, k]):
                self.put(key, encode_frame(k + 1, (k + 1) * h, y))
            self.drain()
        out = collections.OrderedDict()
        for p in plants:
            est, mon = self.frames(p), self.frames(p, "monitor")
            out[p] = {"estimates": np.stack([f.values for f in est]) if est else np.zeros((0,)),
                      "flags": np.array([f.flags for f in est]), "seq": np.array([f.seq for f in est]),
                      "monitor": np.stack([f.values for f in mon]) if mon else np.zeros((0, 2))}
        return out
