"""Footprint: the daemon's resident memory per shipped model, as an operator sees it (the
`process_resident_memory_bytes` of its own `--metrics` endpoint), idle and after serving
plants; and the runtime's install size (a venv holding only the wheel's dependencies).

    python benchmarks/footprint.py [--plants 4] [--frames 50] [--venv DIR] [--out results/footprint.md]

Each daemon runs in its own process on loopback (`edge-observer run --model NAME
--metrics`), with and without `--shadow`; a client sends `--frames` frames to each of
`--plants` plants (constant measurements: memory, not accuracy, is measured here).
`--venv`: a runtime-only venv to size (e.g. one made by `pip install edge_observer-*.whl`).
"""
from __future__ import annotations

import argparse
import re
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np

from edge_runtime.wire.keys import KeySpace
from edge_runtime.commands.launch import daemon, free_port
from edge_runtime.core.model import read_model, shipped_models
from edge_runtime.wire.protocol import encode_frame


def scrape_rss(port: int) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return float(re.search(r"^process_resident_memory_bytes (\S+)$", text, re.M).group(1)) / 1e6


def published(port: int) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return float(re.search(r"^edge_observer_estimates_published_total (\S+)$", text, re.M).group(1))


def measure(name: str, plants: int, frames: int, shadow: bool) -> tuple[float, float]:
    info = read_model(name)
    port = free_port()
    proc = daemon(name, "--metrics", f"127.0.0.1:{port}", *(["--shadow"] if shadow else []), stderr=subprocess.DEVNULL)
    client = proc.transport
    try:
        time.sleep(0.5)
        idle = scrape_rss(port)
        keys = KeySpace()
        y = np.full(info.measurements, 0.1 if info.benchmark != "arz" else 0.12, np.float32)
        for k in range(1, frames + 1):
            for p in range(plants):
                client.put(keys.key(f"p{p}", "y"), encode_frame(k, k * info.h, y))
            time.sleep(0.002)
        want = plants * (frames if info.window is None else (frames // info.window) * info.window)
        deadline = time.time() + 60
        while published(port) < want and time.time() < deadline:
            time.sleep(0.2)
        return idle, scrape_rss(port)
    finally:
        proc.stop()


def venv_size(venv: Path) -> list[tuple[str, float]]:
    site = next(venv.glob("lib/python3*/site-packages"))
    sizes = {}
    for child in site.iterdir():
        total = sum(f.stat().st_size for f in child.rglob("*") if f.is_file()) if child.is_dir() else child.stat().st_size
        key = re.split(r"[-.]", child.name)[0].lower().replace("_libs", "")
        sizes[key] = sizes.get(key, 0) + total
    return sorted(((k, v / 1e6) for k, v in sizes.items()), key=lambda kv: -kv[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=4)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--venv", type=Path, default=None)
    ap.add_argument("--out", default="results/footprint.md")
    args = ap.parse_args()
    lines = [f"Daemon RSS (MB, its own `--metrics`), idle and after {args.frames} frames to each of {args.plants} plants:",
             "", "| model | size (MB) | idle | serving | idle, --shadow | serving, --shadow |", "|---|---|---|---|---|---|"]
    for path in shipped_models():
        name = path.stem
        plain, shadowed = measure(name, args.plants, args.frames, False), measure(name, args.plants, args.frames, True)
        lines.append(f"| {name} | {path.stat().st_size / 1e6:.1f} | {plain[0]:.0f} | {plain[1]:.0f} | "
                     f"{shadowed[0]:.0f} | {shadowed[1]:.0f} |")
        print(lines[-1], flush=True)
    if args.venv is not None:
        sizes = venv_size(args.venv)
        total = sum(v for _, v in sizes)
        lines += ["", f"Runtime install size: {total:.0f} MB in a fresh venv's site-packages (the wheel and its "
                      f"dependencies, no torch); the largest:", "",
                  "| package | MB |", "|---|---|"] + [f"| {k} | {v:.0f} |" for k, v in sizes[:12]]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
