"""Soak: resident memory of the daemon's own path (`edge_runtime.testing.inprocess`: intake, observers,
shadow, sinks) over a long stream, for the time-varying rd-pt model, well past its horizon.

    python benchmarks/soak.py [--frames 12000] [--plants 4] [--every 1000]
    python benchmarks/soak.py --field 30 [--out results/soak-field.md]

`--field MINUTES` (issue 34): the daemon as it runs in the field, its worker thread in real
time, for rd-var (a parameter-varying plant: coefficient frames), on the in-memory transport:
4 steady plants at 100 Hz, a new plant id every 0.2 s (each with its coefficients and 20
frames, then silent: `--max-plants 16 --evict-after 1` churns them), a coefficient update on a
steady plant every second, a metrics scrape (the Prometheus exposition, as `--metrics` serves
it) every second, the fallback recorder as a sink (its per-plant buffers), and `--swaps` model
swaps through the gate and the canary (default 2): the first at 30 s (the first gate loads its
probe's machinery once), the others spread over the run.  One row a minute: RSS, plants served, evicted,
the steady plants' frames sent and estimates received.  Pass: RSS flat within 5 MB after the
first minute, every steady plant's frame answered.

One row per `--every` frames and per configuration (`--backend classical`, onnx with
`--shadow`, plain onnx): RSS in MB and the rd-pt propagator cache's entries.  Flat RSS is the
pass criterion (0.3 grew 59 MB per 3,000 classical steps: one cache entry per step).  The
stream cycles through the frames of fresh rd-pt instances with seq and t running on.
"""
from __future__ import annotations

import argparse
import gc

import numpy as np

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import _shared_benchmark
from edge_runtime.wire.protocol import encode_frame
from sim.generate import generate


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


def field(minutes: float, out: str | None, swaps: int = 2) -> None:
    import shutil
    import tempfile
    import threading
    import time
    from pathlib import Path

    from prometheus_client import CollectorRegistry, generate_latest

    from edge_runtime.serve.daemon import Daemon
    from edge_runtime.operations.fallback_recorder import FallbackRecorder
    from edge_runtime.wire.keys import KeySpace
    from edge_runtime.lifecycle.gate import gate
    from edge_runtime.operations.prometheus import DaemonCollector
    from edge_runtime.core.sinks import EstimatePublisher
    from edge_runtime.core.slot import ModelSlot
    from edge_runtime.testing.memory_bus import MemoryBus, intersects

    info = read_model("rd-var-recurrent")
    ds = generate("rd-var", 8, seed=61, progress=False)
    ys, coeffs = ds.y[:, 1:].astype(np.float32), ds.coeffs.astype(np.float32)
    folder = Path(tempfile.mkdtemp(prefix="soak-"))
    bus = MemoryBus()
    keys = KeySpace()
    config = DaemonConfig(daemon_id="soak", max_plants=16, stale_after=0.5, evict_after=1.0, frame_interval=0.01,
                          inline=False)  # (its figures since 0.4 are the worker thread's)
    daemon = Daemon(bus.session(), info, config, [EstimatePublisher(bus.session(), keys), FallbackRecorder(folder, keys)])
    got = {}
    lock = threading.Lock()

    def on_estimate(key, payload):
        plant = key.split("/")[1]
        if plant.startswith("steady"):
            with lock:
                got[plant] = got.get(plant, 0) + 1

    consumer = bus.session()
    consumer.subscribe("edge-observer/*/estimate", on_estimate)
    sensor = bus.session()
    registry = CollectorRegistry(auto_describe=False)
    registry.register(DaemonCollector(daemon))
    daemon.start()
    steady = [f"steady{i}" for i in range(4)]
    sent = dict.fromkeys(steady, 0)
    for i, p in enumerate(steady):
        sensor.put(keys.key(p, "coeffs"), encode_frame(0, 0.0, coeffs[i].reshape(-1)))
    time.sleep(0.3)
    print("| minute | RSS MB | plants served | evicted | steady frames sent | steady estimates back | scrapes | swap |")
    print("|---|---|---|---|---|---|---|---|")
    rows, start, k, churn, scrapes, swapped = [], time.monotonic(), 0, 0, 0, "none"
    swaps_done = 0
    swap_at = [start + 30] + [start + 60 * minutes * (i + 1) / swaps for i in range(swaps - 1)]
    next_churn = next_scrape = next_coeff = start
    next_row = start + 60
    end = start + 60 * minutes
    while time.monotonic() < end:
        now = time.monotonic()
        k += 1
        for i, p in enumerate(steady):
            sensor.put(keys.key(p, "y"), encode_frame(k, k * info.h, ys[i, (k - 1) % ys.shape[1]]))
            sent[p] += 1
        if now >= next_churn:  # a new plant id: its coefficients and 20 frames, then silence
            churn += 1
            p, c = f"churn{churn}", coeffs[4 + churn % 4]
            sensor.put(keys.key(p, "coeffs"), encode_frame(0, 0.0, c.reshape(-1)))
            for j in range(1, 21):
                sensor.put(keys.key(p, "y"), encode_frame(j, j * info.h, ys[4 + churn % 4, j - 1]))
            next_churn += 0.2
        if now >= next_coeff:  # a steady plant's coefficients change (one of the eight fields)
            i = int(now - start) % 4
            sensor.put(keys.key(steady[i], "coeffs"), encode_frame(k, k * info.h, coeffs[(i + k) % 4].reshape(-1)))
            next_coeff += 1.0
        if now >= next_scrape:
            generate_latest(registry)
            scrapes += 1
            next_scrape += 1.0
        # swaps: one in the first minute (the first gate loads the probe's machinery, sim's
        # generator and a second session: ~34 MB once, not per swap), the others spread over the
        # rest (does a swap leak?)
        if swaps_done < swaps and now > swap_at[swaps_done] and not daemon.swaps.busy():
            cand, runner, err = gate(info.path, info)
            daemon.swaps.propose(ModelSlot.build(cand, runner=runner), "soak", err)
            del cand, runner
            swaps_done += 1
        if now >= next_row:
            # the in-memory bus's match cache (a test harness's, bounded at 65,536 pairs) fills with
            # the churned ids' keys: emptied before each reading, so RSS measures the daemon's path
            intersects.cache_clear()
            gc.collect()
            s = daemon.status()
            swapped = f"{s['swaps']['promoted']} promoted, generation {s['generation']}"
            with lock:
                back = sum(got.values())
            row = (len(rows) + 1, rss_mb(), len(s["plants"]), s["evicted"], sum(sent.values()), back, scrapes, swapped)
            rows.append(row)
            print("| %d | %.1f | %d | %d | %d | %d | %d | %s |" % row, flush=True)
            next_row += 60
        time.sleep(max(0.0, start + k * 0.01 - time.monotonic()))
    time.sleep(1.0)
    daemon.stop()
    shutil.rmtree(folder, ignore_errors=True)
    with lock:
        back = dict(got)
    lost = {p: sent[p] - back.get(p, 0) for p in steady}
    rss = [r[1] for r in rows[1:]] or [r[1] for r in rows]
    verdict = (f"RSS after the first minute: {min(rss):.1f}..{max(rss):.1f} MB (spread {max(rss) - min(rss):.1f} MB); "
               f"steady plants' frames not answered: {lost}; {churn} churned plant ids; swap {swapped}")
    print(verdict)
    if out:
        head = ("| minute | RSS MB | plants served | evicted | steady frames sent | steady estimates back | scrapes | swap |\n"
                "|---|---|---|---|---|---|---|---|\n")
        Path(out).write_text(head + "".join("| %d | %.1f | %d | %d | %d | %d | %d | %s |\n" % r for r in rows)
                             + "\n" + verdict + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12000)
    ap.add_argument("--plants", type=int, default=4)
    ap.add_argument("--every", type=int, default=1000)
    ap.add_argument("--field", type=float, default=None, metavar="MINUTES",
                    help="the field soak (churn, coefficients, scrapes, a swap) for MINUTES")
    ap.add_argument("--out", default=None, help="--field: write the table here")
    ap.add_argument("--swaps", type=int, default=2, help="--field: model swaps (the first at 30 s, the rest spread)")
    args = ap.parse_args()
    if args.field is not None:
        field(args.field, args.out, args.swaps)
        return
    info = read_model("rd-pt-recurrent")
    ys = generate("rd-pt", args.plants, seed=31, progress=False).y[:, 1:].astype(np.float32)
    bench = _shared_benchmark(info.benchmark, info.meta["variant"])
    plants = [f"s{i}" for i in range(args.plants)]
    print("| configuration | frames per plant | RSS MB | propagator cache entries |\n|---|---|---|---|")
    for name, cfg in (("classical", {"backend": "classical"}), ("onnx --shadow", {"shadow": True}),
                      ("onnx", {})):
        d = InProcessDaemon(info, DaemonConfig(daemon_id="soak", stale_after=3600.0, **cfg))
        keys = [d.daemon.keys.key(p, "y") for p in plants]
        for k in range(1, args.frames + 1):
            for i, key in enumerate(keys):
                d.put(key, encode_frame(k, k * info.h, ys[i, (k - 1) % ys.shape[1]]))
            d.drain()
            d.clear()  # the recorder stands in for the network: it must not be what grows
            if k % args.every == 0 or k == 1:
                gc.collect()
                print(f"| {name} | {k} | {rss_mb():.1f} | {len(bench._observer._cache)} |", flush=True)
        s = d.daemon.status()["plants"][plants[0]]
        assert s["published"] == args.frames, s


if __name__ == "__main__":
    main()
