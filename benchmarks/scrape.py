"""The cost of one `--metrics` scrape against the fleet's size: an in-process daemon (the
real intake and status) serving N arz plants that each sent a few frames, scraped with the
daemon's own collector (per-plant series up to `--metrics-plants` 100, sums above).

    python benchmarks/scrape.py [--plants 10 100 1000 5000] [--frames 3]

One row per fleet size: the scrape's time (best of 5), the exposition's size and its series.
The status read behind it is the same one `@status` answers.

    python benchmarks/scrape.py --stall [--plants 1000] [--seconds 10]

`--stall` (issue 34): what scrapes do to the estimates.  The daemon's worker thread in real
time on the in-memory transport, N arz plants each sent a frame every 0.5 s (a fleet at its
native rate), for `--seconds` per row: no scrape, one scraper back to back, four in parallel;
each with the shipped collector (one status build per 0.5 s, shared) and with one that builds
the status at every scrape (`max_age_s=0`).  Per row: arrival-to-publication latency p50/p99
(sensor put to the consumer's callback), estimates received of frames sent, scrapes done.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from prometheus_client import CollectorRegistry, generate_latest

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.core.model import read_model
from edge_runtime.operations.prometheus import DaemonCollector


def stall(n: int, seconds: float, out: str | None) -> None:
    import threading

    from edge_runtime.serve.daemon import Daemon
    from edge_runtime.wire.keys import KeySpace
    from edge_runtime.wire.protocol import encode_frame, frame_seq
    from edge_runtime.core.sinks import EstimatePublisher
    from edge_runtime.testing.memory_bus import MemoryBus

    info = read_model("arz-recurrent-fast")
    rows = ["| scrapers | status build | latency p50 ms | latency p99 ms | published / sent | scrapes |",
            "|---|---|---|---|---|---|"]
    print("\n".join(rows), flush=True)
    for scrapers, max_age in ((0, 0.5), (1, 0.5), (4, 0.5), (1, 0.0), (4, 0.0)):
        bus, keys = MemoryBus(), KeySpace()
        d = Daemon(bus.session(), info, DaemonConfig(daemon_id="s", max_plants=n, stale_after=3600.0, inline=False),
                   [EstimatePublisher(bus.session(), keys)])
        d.start()
        sensor = bus.session()
        plant_keys = [keys.key(f"p{i}", "y") for i in range(n)]
        for key in plant_keys:  # every plant known before the clock starts
            sensor.put(key, encode_frame(1, info.h, [1.35, 11.3, 1.35]))
        time.sleep(1.0)
        reg = CollectorRegistry(auto_describe=False)
        reg.register(DaemonCollector(d, 100, max_age_s=max_age))
        stop, done = threading.Event(), [0]

        def scrape():
            while not stop.is_set():
                generate_latest(reg)
                done[0] += 1

        threads = [threading.Thread(target=scrape, daemon=True) for _ in range(scrapers)]
        sent_at, lat = {}, []

        def on_estimate(key, payload):
            t = sent_at.pop((key.split("/")[1], frame_seq(payload)), None)
            if t is not None:
                lat.append(time.perf_counter() - t)

        consumer = bus.session()
        consumer.subscribe("edge-observer/*/estimate", on_estimate)
        for t in threads:
            t.start()
        sent, k, start = 0, 1, time.perf_counter()
        spacing = 0.5 / n
        while time.perf_counter() - start < seconds:
            k += 1
            for i, key in enumerate(plant_keys):  # one frame per plant every 0.5 s, evenly spread
                due = start + (k - 2) * 0.5 + i * spacing
                while time.perf_counter() < due:
                    time.sleep(spacing / 4)
                sent_at[(f"p{i}", k)] = time.perf_counter()
                sensor.put(key, encode_frame(k, k * info.h, [1.35, 11.3, 1.35]))
                sent += 1
        time.sleep(1.0)
        stop.set()
        for t in threads:
            t.join()
        d.stop()
        published = len(lat)
        p50, p99 = (np.percentile(lat, 50) * 1e3, np.percentile(lat, 99) * 1e3) if lat else (float("nan"),) * 2
        row = (f"| {scrapers} | {'shared, 0.5 s' if max_age else 'every scrape'} | {p50:.2f} | {p99:.2f} | "
               f"{published:,} / {sent:,} | {done[0]:,} |")
        rows.append(row)
        print(row, flush=True)
    if out:
        Path(out).write_text(f"Scrapes against the estimates, {n:,} arz plants at one frame per 0.5 s, "
                             f"{seconds:g} s a row (latency: the sensor's put to the consumer's callback, ms):\n\n"
                             + "\n".join(rows) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, nargs="+", default=[10, 100, 1000, 5000])
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--out", default=None)
    ap.add_argument("--stall", action="store_true", help="what scrapes do to the estimates (one fleet size)")
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    if args.stall:
        stall(args.plants[0] if args.plants != [10, 100, 1000, 5000] else 1000, args.seconds, args.out)
        return
    args.out = args.out or "results/scrape.md"
    info = read_model("arz-recurrent-fast")
    lines = ["`--metrics` scrape of an in-process daemon, arz-recurrent-fast, per-plant series up to 100 plants:", "",
             "| plants | scrape (ms, best of 5) | exposition (kB) | series |", "|---|---|---|---|"]
    for n in args.plants:
        d = InProcessDaemon(info, DaemonConfig(daemon_id="s", max_plants=n, stale_after=3600.0))
        ys = np.tile(np.array([[0.12, 10.0]], np.float32), (n, args.frames, 1))
        d.stream(ys, info.h, [f"p{i}" for i in range(n)])
        d.clear()
        reg = CollectorRegistry(auto_describe=False)
        reg.register(DaemonCollector(d.daemon, 100))
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            body = generate_latest(reg)
            times.append(time.perf_counter() - t0)
        series = sum(1 for line in body.decode().splitlines() if line and not line.startswith("#"))
        lines.append(f"| {n:,} | {min(times) * 1e3:.1f} | {len(body) / 1e3:.1f} | {series:,} |")
        print(lines[-1], flush=True)
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
