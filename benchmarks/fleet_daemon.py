"""Fleet mode of `benchmarks/daemon.py`: many plants on one daemon, at their native rate.

For each backend (onnx recurrent, classical) and plant count: a fresh daemon process with one
inference thread, the load generator (this process) sending every plant's frames at 1/h with
the plants' phases spread evenly over the interval (road segments are not synchronised),
receiving every estimate.  A count is served in real time when every estimate comes back and
the end-to-end p99 stays below h/2.  A parameter-varying model's plants (arz-var, rd-var) each
get their coefficients first, on `<plant>/coeffs` (plant i plays stream i mod N, with its own
coefficients: a heterogeneous fleet).  Reports p50/p99, the daemon's peak RSS and its CPU
seconds per second, and the stage costs of the daemon's path measured in process.
"""
from __future__ import annotations

import os
import time

import numpy as np

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.wire.keys import KeySpace
from edge_runtime.core.sinks import EstimatePublisher, SinkBase
from edge_runtime.wire.protocol import encode_frame, frame_seq
from sim.generate import generate

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S  # utime + stime


def measurements(info, trajectories: int = 8, seed: int = 9) -> tuple[np.ndarray, np.ndarray | None]:
    """(y [N, K, M], coefficients [N, nx * P] or None) of streams from the benchmark's own solver
    (arz's observer needs physical streams: its rho* comes from them).  A conditioned model gets
    64 distinct plants, those of them inside its training range (what the daemon admits)."""
    n = 64 if info.coeff_names else trajectories
    ds = generate(info.benchmark, n, seed=seed, variant=info.meta["variant"], progress=False)
    if not info.coeff_names:
        return ds.y.astype(np.float32), None
    lo = np.array([info.coeff_range[c][0] for c in info.coeff_names])
    hi = np.array([info.coeff_range[c][1] for c in info.coeff_names])
    c = ds.coeffs if ds.coeffs.ndim == 3 else ds.coeffs[:, 0]
    inside = np.all((c >= lo) & (c <= hi), axis=(1, 2))
    return ds.y[inside].astype(np.float32), c[inside].reshape(int(inside.sum()), -1).astype(np.float32)


def send_coefficients(put, keys, names, coeffs, pace: float = 0.0) -> None:
    """Each plant's coefficients (plant i: row i mod N) before its first frame, `pace` s after
    every 100 (zenoh drops a put its full transmission queue cannot take, and a plant whose
    coefficients were dropped waits: a burst of thousands of frames of 1-2 KB overflows it)."""
    if coeffs is None:
        return
    for i, name in enumerate(names):
        put(keys.key(name, "coeffs"), encode_frame(0, 0.0, coeffs[i % len(coeffs)]))
        if pace and i % 100 == 99:
            time.sleep(pace)


class FleetClient:
    """The load generator's receiving side, kept lean so that it does not become the
    bottleneck: one callback for every estimate, no lock (numpy element writes under the
    GIL), the seq read from the frame header alone."""

    def __init__(self, session, plants: int, frames: int):
        self.keys = KeySpace()
        self.index = {f"f{i}-{plants}": i for i in range(plants)}
        self.sent = np.full((plants, frames + 1), np.nan)
        self.back = np.full((plants, frames + 1), np.nan)
        self.extra = 0  # estimates for a (plant, seq) already received: duplicates
        # one subscription for this fleet's plants only (zenoh's `$*` within a chunk)
        self.sub = session.declare_subscriber(self.keys.subscription(f"f$*-{plants}", "estimate"), self._on)

    def _on(self, sample):
        now = time.perf_counter()
        i = self.index.get(self.keys.plant_of(str(sample.key_expr), "estimate")[0])
        seq = frame_seq(sample.payload.to_bytes())
        if i is not None and seq < self.back.shape[1]:
            if self.back[i, seq] == self.back[i, seq]:  # not NaN: seen before
                self.extra += 1
            self.back[i, seq] = now

    def latencies(self) -> np.ndarray:
        lat = self.back - self.sent
        return lat[np.isfinite(lat)]


def run_fleet(bench, plants: int, seconds: float, ys: np.ndarray, coeffs: np.ndarray | None = None) -> dict:
    """Every plant sends one frame per h, plant i at phase i/plants of the interval; frames
    that fall due within one tick go out together."""
    h = bench.info.h
    tick = min(0.005, h / 2)
    frames = max(2, int(round(seconds / h)))
    client = FleetClient(bench.session, plants, frames)
    names = [f"f{i}-{plants}" for i in range(plants)]
    keys = [client.keys.key(name, "y") for name in names]  # session puts: no declaration storm
    send_coefficients(bench.session.put, client.keys, names, coeffs, pace=0.01)
    k_max = ys.shape[1] - 1
    payloads = {}  # encoded ahead: the generator's time goes to zenoh, not to encoding
    for k in range(frames):
        for i in range(plants):
            payloads[k, i] = encode_frame(k + 1, (k + 1) * h, ys[i % ys.shape[0], 1 + k % k_max])
    time.sleep(0.5)
    due = sorted((k * h + i * h / plants, k, i) for k in range(frames) for i in range(plants))
    start = time.perf_counter()
    cpu0, own0 = cpu_s(bench.proc.pid), cpu_s(os.getpid())
    j = 0
    while j < len(due):
        now = time.perf_counter() - start
        while j < len(due) and due[j][0] <= now:
            _, k, i = due[j]
            client.sent[i, k + 1] = time.perf_counter()
            bench.session.put(keys[i], payloads[k, i])
            j += 1
        time.sleep(tick)
    elapsed = time.perf_counter() - start
    deadline = time.perf_counter() + max(2.0, h)
    while time.perf_counter() < deadline and np.isnan(client.back[:, 1:]).any():
        time.sleep(0.01)
    wall = time.perf_counter() - start
    cpu, own = (cpu_s(bench.proc.pid) - cpu0) / wall, (cpu_s(os.getpid()) - own0) / wall
    lat = client.latencies()
    client.sub.undeclare()
    return {"plants": plants, "expected": len(due), "received": int(lat.size), "duplicates": client.extra,
            "send_s": elapsed, "cpu_s_per_s": cpu, "generator_cpu_s_per_s": own,
            "p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else float("nan"),
            "p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else float("nan")}


class TimedSink(SinkBase):
    """The estimate publisher, timed: the seconds its estimate puts took (the daemon's own
    sink list, no patching of its internals)."""

    def __init__(self, inner):
        self.inner, self.seconds = inner, 0.0

    def wrapping(self, transport, keys):
        self.inner = EstimatePublisher(transport, keys)
        return self

    def estimate(self, *args):
        t = time.perf_counter()
        self.inner.estimate(*args)
        self.seconds += time.perf_counter() - t


def stage_costs(info, backend: str, plants: int, ys: np.ndarray, frames: int = 3, coeffs: np.ndarray | None = None) -> dict:
    """Microseconds per plant-frame of each stage of the daemon's own path, in process (no
    zenoh): intake (decode + validation + queue), batch assembly, the observer call
    (onnxruntime, or sim's batched operators), publication (encode + put)."""
    publish = TimedSink(None)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="stages", backend=backend, max_plants=plants + 1,
                                           max_batch=10 ** 6), publisher=publish.wrapping)
    keys = d.daemon.keys
    send_coefficients(d.put, keys, [f"s{i}" for i in range(plants)], coeffs)
    intake = work = step0 = 0.0
    for k in range(frames + 1):
        if k == 1:  # frame 0 warms caches and creates the channels
            intake = work = publish.seconds = 0.0
            step0 = d.daemon.step_seconds
        payloads = [(keys.key(f"s{i}", "y"), encode_frame(k + 1, (k + 1) * info.h, ys[i % ys.shape[0], 1 + k]))
                    for i in range(plants)]
        t = time.perf_counter()
        for key, p in payloads:
            d.put(key, p)
        intake += time.perf_counter() - t
        t = time.perf_counter()
        d.drain()
        work += time.perf_counter() - t
    timers = {"observer step": d.daemon.step_seconds - step0, "publish": publish.seconds}
    n = plants * frames
    assembly = work - timers["observer step"] - timers["publish"]
    return {"intake": intake / n * 1e6, "batch assembly + release": assembly / n * 1e6,
            "observer step": timers["observer step"] / n * 1e6, "publish": timers["publish"] / n * 1e6}
