"""`edge-observer demo`: the whole loop on loopback in one process.

A daemon (peer, listening on a free loopback port) serves a shipped model; a replay
session publishes one freshly simulated instance with its true state; a client collects
the estimates.  Writes demo.rrd and demo.png and prints a summary.
"""
from __future__ import annotations

import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from edge_runtime.model import read_model
from edge_runtime.protocol import decode_frame


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def rel_l2(a, b) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


def demo(model: str, seed: int = 7, out_dir: str = ".", backend: str = "onnx", hop: int | None = None,
         rate: float | None = None) -> dict:
    from edge_runtime.daemon import Daemon, DaemonConfig
    from edge_runtime.replay import replay
    from edge_runtime.rerun_sink import RerunSink
    from edge_runtime.zenoh_session import build_config, open_session
    from sim.dataset import load, save
    from sim.figure import observer_figure
    from sim.generate import generate

    info = read_model(model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = generate(info.benchmark, 1, seed=seed, variant=info.meta["variant"], progress=False)
    with tempfile.TemporaryDirectory() as tmp:  # the dataset round trip the sensor side would use
        save(ds, Path(tmp) / "instance.npz")
        ds = load(Path(tmp) / "instance.npz")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rerun = RerunSink(info, save=str(out / "demo.rrd"), app_id="edge-observer-demo")
    config = DaemonConfig(backend=backend, hop=hop, daemon_id="demo", log_every=3600)
    daemon = Daemon(open_session(build_config(None, [endpoint], [], "peer")), info, config, rerun)
    daemon.start()
    client = open_session(build_config(None, [], [endpoint], "client"))
    got, done = [], threading.Event()
    frames = len(ds.t) - 1
    expected = frames if info.kind == "recurrent" else (frames // (hop or info.window)) * (hop or info.window)

    def collect(sample):
        got.append(decode_frame(sample.payload.to_bytes()))
        if len(got) >= expected:
            done.set()

    sub = client.declare_subscriber("edge-observer/demo/estimate", collect)
    started = time.perf_counter()
    try:
        sent = replay(client, ds, 0, "demo", rate=rate, truth=True)
        idle_since, deadline = None, time.time() + 30
        while not done.wait(0.05) and time.time() < deadline:  # all estimates, or nothing left in flight
            queued = daemon.status()["plants"].get("demo", {}).get("queued", 1)
            idle_since = (idle_since or time.time()) if queued == 0 else None
            if idle_since and time.time() - idle_since > 0.5:
                break
    finally:
        sub.undeclare()
        client.close()
        daemon.stop()
    status = daemon.status()["plants"]["demo"]
    wall = time.perf_counter() - started
    got.sort(key=lambda f: f.seq)
    est = np.stack([f.values.reshape(info.nx, info.states) for f in got])  # frames 1..n
    n = len(est)
    pde, true = ds.u_hat[0, 1:n + 1], ds.u[0, 1:n + 1]
    neural_full = np.concatenate([ds.u_hat[0, :1], est])
    observer_figure(out / "demo.png", ds.x, ds.t[:n + 1], ds.u[0, :n + 1], ds.u_hat[0, :n + 1], neural_full,
                    info.state_names, f"{info.path.stem} served by the daemon ({backend}), fresh instance seed {seed}")
    per_field = lambda a, b: {name: rel_l2(a[..., s], b[..., s]) for s, name in enumerate(info.state_names)}  # noqa: E731
    return {"model": info.path.stem, "backend": backend, "frames_sent": sent["sent"], "estimates": n,
            "rel_l2_vs_pde_observer": per_field(est, pde), "rel_l2_vs_truth_neural": per_field(est, true),
            "rel_l2_vs_truth_pde": per_field(pde, true), "latency_us": status["latency_us"],
            "counters": {k: status[k] for k in ("received", "accepted", "published", "rejected_total", "gaps",
                                                  "dropped_overload", "resets")},
            "wall_s": wall, "recording": str(out / "demo.rrd"), "figure": str(out / "demo.png")}


def summary_text(r: dict) -> str:
    lat = r["latency_us"] or {}
    lines = [f"demo: {r['model']} ({r['backend']} backend), {r['frames_sent']} frames replayed, {r['estimates']} estimates, "
             f"{r['wall_s']:.1f} s",
             "  relative L2 vs the PDE observer: " + ", ".join(f"{k} {v:.3e}" for k, v in r["rel_l2_vs_pde_observer"].items()),
             "  relative L2 vs the true state:   neural " + ", ".join(f"{k} {v:.3e}" for k, v in r["rel_l2_vs_truth_neural"].items())
             + "; PDE observer " + ", ".join(f"{k} {v:.3e}" for k, v in r["rel_l2_vs_truth_pde"].items()),
             f"  latency arrival -> publication: p50 {lat.get('p50', float('nan')):.0f} us, p99 {lat.get('p99', float('nan')):.0f} us",
             "  counters: " + ", ".join(f"{k} {v}" for k, v in r["counters"].items()),
             f"  wrote {r['recording']} (open with: rerun {r['recording']}) and {r['figure']}"]
    return "\n".join(lines)
