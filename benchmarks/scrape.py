"""The cost of one `--metrics` scrape against the fleet's size: an in-process daemon (the
real intake and status) serving N arz plants that each sent a few frames, scraped with the
daemon's own collector (per-plant series up to `--metrics-plants` 100, sums above).

    python benchmarks/scrape.py [--plants 10 100 1000 5000] [--frames 3]

One row per fleet size: the scrape's time (best of 5), the exposition's size and its series.
The status read behind it is the same one `@status` answers.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from prometheus_client import CollectorRegistry, generate_latest

from edge_runtime.daemon import DaemonConfig
from edge_runtime.inprocess import InProcessDaemon
from edge_runtime.model import read_model
from edge_runtime.prometheus import DaemonCollector


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, nargs="+", default=[10, 100, 1000, 5000])
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--out", default="results/scrape.md")
    args = ap.parse_args()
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
