"""`edge-observer demo`: the whole loop on loopback in one process.

A daemon in its own process (peer, listening on a free loopback port) serves a shipped
model, optionally with the PDE observer as its shadow; a replay session publishes one
freshly simulated instance with its true state (optionally scaled: a fault); a client
collects the estimates and the monitor frames.  Writes demo.rrd and demo.png and prints a
summary.
"""
from __future__ import annotations

import json
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from edge_runtime.core.errors import rel_l2_global
from edge_runtime.wire.keys import KeySpace
from edge_runtime.commands.launch import daemon
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import Classical
from edge_runtime.wire.protocol import decode_frame
from edge_runtime.commands.replay import Faults, replay
from sim.dataset import load, save
from sim.figure import observer_figure
from sim.generate import generate

KEYS = KeySpace()
PLANT, DAEMON_ID = "demo", "demo"


def _status(client, daemon_id=DAEMON_ID):
    for _, payload in client.get(KEYS.status(daemon_id), timeout=2.0):
        return json.loads(payload)
    return None


def _through_the_daemon(info, ds, out: Path, backend, hop, rate, shadow, threshold, scale):
    """The daemon in its own process on loopback, the instance replayed to it: (estimate frames,
    {seq: monitor values}, the plant's status, the replay's counts, wall seconds)."""


    flags = ["--backend", backend, "--rerun-save", str(out / "demo.rrd"), "--log-every", "3600", "--stale-after", "60"]
    flags += (["--hop", str(hop)] if hop else []) + (["--shadow"] if shadow else [])
    flags += ["--fallback-threshold", str(threshold)] if threshold is not None else []
    try:
        proc = daemon(str(info.path), *flags, daemon_id=DAEMON_ID, stderr=subprocess.PIPE)
    except ConnectionError as e:
        raise ConnectionError(f"the demo daemon did not start: {str(e).replace(chr(10), ' ')[-300:]}") from None
    client = proc.transport
    try:
        got, monitor, done = [], {}, threading.Event()
        frames = len(ds.t) - 1
        expected = frames if info.kind == "recurrent" else (frames // (hop or info.window)) * (hop or info.window)

        def collect(_key, payload):
            got.append(decode_frame(payload))
            if len(got) >= expected:
                done.set()

        def collect_monitor(_key, payload):
            f = decode_frame(payload)
            monitor[f.seq] = f.values

        subs = [client.subscribe(KEYS.key(PLANT, "estimate"), collect),
                client.subscribe(KEYS.key(PLANT, "monitor"), collect_monitor)]
        started = time.perf_counter()
        sent = replay(client, ds, 0, PLANT, rate=rate, truth=True, faults=Faults(scale=scale))
        idle_since, deadline = None, time.time() + 30
        while not done.wait(0.05) and time.time() < deadline:  # all estimates, or nothing left in flight
            queued = ((_status(client) or {}).get("plants", {}).get(PLANT) or {}).get("queued", 1)
            idle_since = (idle_since or time.time()) if queued == 0 else None
            if idle_since and time.time() - idle_since > 0.5:
                break
        time.sleep(0.1)  # the last monitor frames
        status = _status(client)["plants"][PLANT]
        wall = time.perf_counter() - started
        for sub in subs:
            sub.undeclare()
    finally:
        proc.stop(timeout=15)
    return got, monitor, status, sent, wall


def demo(model: str, seed: int = 7, out_dir: str = ".", backend: str = "onnx", hop: int | None = None,
         rate: float | None = None, shadow: bool = False, threshold: float | None = None, scale: float = 1.0) -> dict:
    """The daemon runs in its own process (`edge-observer run`, stopped by its PID), as it is
    deployed: sharing a process and its GIL with the simulator and the replay made the
    latency look 4x worse than it is."""

    info = read_model(model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = generate(info.benchmark, 1, seed=seed, variant=info.meta["variant"], progress=False)
    with tempfile.TemporaryDirectory() as tmp:  # the dataset round trip the sensor side would use
        save(ds, Path(tmp) / "instance.npz")
        ds = load(Path(tmp) / "instance.npz")
    got, monitor, status, sent, wall = _through_the_daemon(info, ds, out, backend, hop, rate, shadow, threshold, scale)
    got.sort(key=lambda f: f.seq)
    seqs = np.array([f.seq for f in got])  # frames that got an estimate (a dropped frame has none)
    est = np.stack([f.values.reshape(info.nx, info.states) for f in got])
    n = len(est)
    true_full, pde_full = scale * ds.u[0], scale * ds.u_hat[0]
    if scale != 1.0:  # the PDE observer on the scaled stream (exactly linear only for rd-exp and rd-pt)

        obs = Classical(info)
        pde_full = np.concatenate([pde_full[:1], [obs.push(scale * ds.y[0, k])[0] for k in range(1, len(ds.t))]])
    published_full = np.full_like(true_full, np.nan)
    published_full[0], published_full[seqs] = pde_full[0], est
    pde, true = pde_full[seqs], true_full[seqs]
    mon = None
    if shadow:
        mon = np.full((len(ds.t) - 1, 2), np.nan)
        for k, v in monitor.items():
            if 1 <= k < len(ds.t):
                mon[k - 1] = v
    title = f"{info.path.stem} served by the daemon ({backend}{', shadow' if shadow else ''}" + \
        (f", fallback at {threshold:g}" if threshold is not None else "") + \
        (f", measurements x{scale:g}" if scale != 1.0 else "") + f"), fresh instance seed {seed}" + \
        (f"; {sent['sent'] - n} frames without an estimate (dropped: see the summary)" if sent["sent"] > n else "")
    observer_figure(out / "demo.png", ds.x, ds.t, true_full, pde_full, published_full, info.state_names, title,
                    monitor=None if mon is None else (ds.t[1:], mon, threshold),
                    neural_label="published estimate" if shadow else "neural observer")
    per_field = lambda a, b: {name: rel_l2_global(a[..., s], b[..., s]) for s, name in enumerate(info.state_names)}  # noqa: E731
    return {"model": info.path.stem, "backend": backend, "frames_sent": sent["sent"], "estimates": n,
            "rel_l2_vs_pde_observer": per_field(est, pde), "rel_l2_vs_truth_neural": per_field(est, true),
            "rel_l2_vs_truth_pde": per_field(pde, true), "latency_us": status["latency_us"],
            "counters": {k: status[k] for k in ("received", "accepted", "published", "rejected_total", "gaps",
                                                  "dropped_overload", "resets")},
            "monitor": status.get("monitor"), "classical_frames": int(sum(f.flags & 1 for f in got)),
            "wall_s": wall, "recording": str(out / "demo.rrd"), "figure": str(out / "demo.png")}


def summary_text(r: dict) -> str:
    lat = r["latency_us"] or {}
    lines = [f"demo: {r['model']} ({r['backend']} backend), {r['frames_sent']} frames replayed, {r['estimates']} estimates, "
             f"{r['wall_s']:.1f} s",
             "  relative L2 vs the PDE observer: " + ", ".join(f"{k} {v:.3e}" for k, v in r["rel_l2_vs_pde_observer"].items()),
             "  relative L2 vs the true state:   neural " + ", ".join(f"{k} {v:.3e}" for k, v in r["rel_l2_vs_truth_neural"].items())
             + "; PDE observer " + ", ".join(f"{k} {v:.3e}" for k, v in r["rel_l2_vs_truth_pde"].items()),
             f"  latency arrival -> publication: p50 {lat.get('p50', float('nan')):.0f} us, p99 {lat.get('p99', float('nan')):.0f} us",
             "  counters: " + ", ".join(f"{k} {v}" for k, v in r["counters"].items())]
    if r["monitor"]:
        m = r["monitor"]
        lines.append(f"  run-time assurance: divergence p50 {m['divergence_p50']:.3g}, max {m['divergence_max']:.3g}; "
                     f"alarms {m['alarms']}, returns {m['returns']}, estimates from the PDE observer {r['classical_frames']}")
    lines += missing_text(r)
    lines += [
              f"  wrote {r['recording']} (open with: rerun {r['recording']}) and {r['figure']}"]
    return "\n".join(lines)


def missing_text(r: dict) -> list[str]:
    """What a figure with a white band and a jump means, said (issue 37): frames that got no
    estimate, and why (the daemon's own counters)."""
    c, missing = r["counters"], r["frames_sent"] - r["estimates"]
    if missing <= 0:
        return []
    return [f"  NOTE: {missing} of {r['frames_sent']} frames got no estimate: {c.get('dropped_overload', 0)} dropped "
            f"by overload (the daemon fell behind), {c.get('rejected_total', 0)} rejected, {c.get('gaps', 0)} gaps "
            f"(each restarts the observer from its initial estimate: the band and the jump in the figure); a slower "
            f"--rate or a quieter machine avoids them"]
