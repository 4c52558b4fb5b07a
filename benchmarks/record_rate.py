"""The recorder's loss-free rate: `edge-observer record` (its own process, a client of an
`edge-observer router` on loopback) while this script publishes measurement frames of
`--plants` plants at a paced rate; after each run the recording is read back and counted.

    python benchmarks/record_rate.py [--plants 100] [--seconds 5] [--rates 1000 5000 10000 20000 40000]

One row per rate: frames sent (and the rate reached), frames in the recording, lost, the
recorder's own count of frames dropped at its full queue, MB written.
"""
from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from edge_runtime.wire.keys import KeySpace
from edge_runtime.commands.launch import Process, loopback_endpoint
from edge_runtime.wire.protocol import encode_frame
from sim import recording


def one_rate(rate: float, plants: int, seconds: float, folder: Path) -> str:
    endpoint = loopback_endpoint()
    router = Process("router", "-l", endpoint)
    try:
        pub = router.client(endpoint)
        out = folder / f"r{int(rate)}.mcap"
        rec = Process("record", "--out", str(out), "-e", endpoint, stdout=subprocess.DEVNULL)
        try:
            time.sleep(2.0)  # the recorder is subscribed
            keys = [KeySpace().key(f"p{i}", "y") for i in range(plants)]
            y = np.array([0.3], np.float32)
            sent, start = 0, time.perf_counter()
            while time.perf_counter() - start < seconds:
                due = int((time.perf_counter() - start) * rate)
                while sent < due:
                    pub.put(keys[sent % plants], encode_frame(sent // plants + 1, 0.0, y))
                    sent += 1
                time.sleep(0.0005)
            reached = sent / (time.perf_counter() - start)
            time.sleep(1.0)
        finally:
            rec.stop()
            pub.close()
    finally:
        router.stop()
    got = recording.read(out)
    n = sum(1 for m in got.messages if m[3] == "y")
    mb = sum(p.stat().st_size for p in recording.parts(out)) / 1e6
    return f"| {rate:,.0f} | {sent:,} ({reached:,.0f}/s) | {n:,} | {sent - n:,} | {mb:.1f} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[1000, 5000, 10000, 20000, 30000, 40000])
    ap.add_argument("--out", default="results/record.md")
    args = ap.parse_args()
    lines = [f"`edge-observer record` behind a router on loopback, {args.plants} plants, {args.seconds:g} s per rate "
             f"(publisher, router and recorder on this 2-core machine):", "",
             "| target frames/s | sent (reached) | recorded | lost | MB |", "|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for rate in args.rates:
            lines.append(one_rate(rate, args.plants, args.seconds, Path(tmp)))
            print(lines[-1], flush=True)
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
