"""Soak: resident memory of the daemon's own path (`edge_runtime.inprocess`: intake, observers,
shadow, sinks) over a long stream, for the time-varying rd-pt model, well past its horizon.

    python benchmarks/soak.py [--frames 12000] [--plants 4] [--every 1000]

One row per `--every` frames and per configuration (`--backend classical`, onnx with
`--shadow`, plain onnx): RSS in MB and the rd-pt propagator cache's entries.  Flat RSS is the
pass criterion (0.3 grew 59 MB per 3,000 classical steps: one cache entry per step).  The
stream cycles through the frames of fresh rd-pt instances with seq and t running on.
"""
from __future__ import annotations

import argparse
import gc

import numpy as np

from edge_runtime.daemon import DaemonConfig
from edge_runtime.inprocess import InProcessDaemon
from edge_runtime.model import read_model
from edge_runtime.observers import _shared_benchmark
from edge_runtime.protocol import encode_frame
from sim.generate import generate


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12000)
    ap.add_argument("--plants", type=int, default=4)
    ap.add_argument("--every", type=int, default=1000)
    args = ap.parse_args()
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
