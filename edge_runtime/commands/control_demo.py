"""`edge-observer demo --control`: the closed loop on loopback.  A daemon process serves a
closed-loop model with `--control` (and `--shadow`, when asked); a plant node in this process
(`edge_runtime.control.plant_node`) steps a fresh instance in real time and applies the daemon's U;
the same instance without input gives the open loop.  Writes control-demo.png (state norm
over time, open and closed loop, and U(t)) and control-demo.rrd, and prints a summary."""
from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from edge_runtime.control.sink import control_problem
from edge_runtime.commands.launch import daemon
from edge_runtime.core.model import read_model
from edge_runtime.control.plant_node import PlantNode
from sim import make_benchmark
from sim.closed_loop import ActuatedPlant, simulate_loop


def control_demo(model: str, seed: int = 7, out_dir: str = ".", rate: float | None = None, shadow: bool = False,
                 threshold: float | None = None, horizon: float | None = None) -> dict:
    info = read_model(model)
    problem = control_problem(info)
    if problem:
        raise ValueError(f"--control: {problem}")
    bench = make_benchmark(info.benchmark, info.meta["variant"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    u0 = bench.sample_initial_state(np.random.default_rng(seed), 1, "paper")
    frames = int(round((horizon or bench.closed_loop_horizon) / bench.h))
    flags = ["--control", "--stale-after", "60", "--rerun-save", str(out / "control-demo.rrd"), "--log-every", "3600"]
    flags += (["--shadow"] if shadow else []) + (["--fallback-threshold", str(threshold)] if threshold else [])
    proc = daemon(str(info.path), *flags, daemon_id="demo", stderr=subprocess.PIPE)
    try:
        node = PlantNode(proc.transport, ActuatedPlant(bench, u0), "demo")
        if not proc.transport.wait_matched(node.keys.key("demo", "y"), 20.0):
            raise ConnectionError("the demo daemon did not subscribe")
        traj = node.run(frames, rate or 1.0 / bench.h)
        node.close()
    finally:
        proc.stop(timeout=15)
    opened = simulate_loop(bench, u0, "open", frames)
    t = np.arange(traj["frames"] + 1) * bench.h
    import matplotlib  # only for the figure; the Agg backend before pyplot loads

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (after the backend is chosen)

    fig, (a, b) = plt.subplots(2, 1, figsize=(6.5, 5.5), sharex=True)
    a.semilogy(opened.t, opened.norms[0], label="open loop (U = 0)")
    a.semilogy(t, traj["norms"], label=f"closed loop over zenoh ({info.path.stem})")
    a.set_ylabel("||u(t)||")
    a.legend()
    a.set_title(f"{bench.name}: boundary control from the estimates, fresh instance seed {seed}")
    b.plot(t, traj["inputs"])
    b.set_ylabel("U(t) applied")
    b.set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(out / "control-demo.png", dpi=80)
    plt.close(fig)
    return {"model": info.path.stem, **{k: traj[k] for k in ("frames", "seconds", "norm_ratio", "u_applied",
                                                             "u_refused", "latency_s")},
            "open_loop_norm_ratio": float(opened.norms[0, -1] / opened.norms[0, 0]),
            "figure": str(out / "control-demo.png"), "recording": str(out / "control-demo.rrd")}


def summary_text(r: dict) -> str:
    lat = r["latency_s"] or {}
    return "\n".join([
        f"demo --control: {r['model']}, {r['frames']} frames in {r['seconds']:.1f} s: state norm ratio "
        f"{r['norm_ratio']:.3g} closed loop, {r['open_loop_norm_ratio']:.3g} open loop",
        f"  inputs applied {r['u_applied']}, refused {r['u_refused']}; loop latency p50 "
        f"{lat.get('p50', float('nan')) * 1e3:.2f} ms, p99 {lat.get('p99', float('nan')) * 1e3:.2f} ms",
        f"  wrote {r['figure']} and {r['recording']}"])
