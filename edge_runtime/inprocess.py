"""The daemon without a network: the real intake, observers, run-time assurance and sinks,
with zenoh's session replaced by a recorder of what would be published where.  Used by the
hostile-input tests and the run-time assurance study, so both exercise the daemon's own
path frame by frame, deterministically."""
from __future__ import annotations

import collections

import numpy as np

from edge_runtime.daemon import Daemon, DaemonConfig
from edge_runtime.protocol import decode_frame, encode_frame


class _Payload:
    def __init__(self, data: bytes):
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class Sample:
    """What a zenoh subscriber callback receives: `.key_expr` and `.payload.to_bytes()`."""

    def __init__(self, key: str, payload: bytes):
        self.key_expr, self.payload = key, _Payload(payload)


class RecordingSession:
    """Stands in for a zenoh session: records every put by key, in order."""

    def __init__(self):
        self.puts: list[tuple[str, bytes]] = []
        self.declared: list[str] = []

    def declare_publisher(self, key):
        self.declared.append(key)
        return _Publisher(self, key)

    def put(self, key, payload):
        self.puts.append((str(key), payload))


class _Publisher:
    def __init__(self, session, key):
        self.session, self.key = session, key

    def put(self, payload):
        self.session.puts.append((self.key, payload))

    def undeclare(self):
        pass


class InProcessDaemon:
    """`put(key, payload)` hands a sample to the daemon's handler for its suffix; `drain()`
    runs the worker until nothing is queued; `frames(plant, suffix)` decodes what went out."""

    def __init__(self, info, config: DaemonConfig | None = None):
        self.daemon = Daemon(RecordingSession(), info, config or DaemonConfig(daemon_id="inprocess"))
        d = self.daemon
        self.handlers = {"y": d._on_y, "reset": d._on_reset, "truth": d._on_truth}

    def put(self, key: str, payload: bytes) -> None:
        self.handlers[key.rsplit("/", 1)[-1]](Sample(key, payload))

    def drain(self) -> None:
        """The worker's work until nothing is queued, then its clock (`tick`)."""
        d = self.daemon
        while d.work_once() or d.ready:
            pass
        d.tick()

    def frames(self, plant: str, suffix: str = "estimate") -> list:
        key = self.daemon.keys.key(plant, suffix)
        return [decode_frame(p) for k, p in self.daemon.session.puts if k == key]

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
