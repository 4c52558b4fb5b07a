"""Pareto study: model size against test error, step time and fleet throughput.

    python benchmarks/pareto.py [RUN_DIR ...]   (default: runs/<bench>-recurrent, runs/pareto/*)

For each evaluated recurrent run: its width, modes, layers, head, parameters and test error
(eval.json, rollout over the whole horizon), then its ONNX export (parity-checked) timed
with onnxruntime on one thread: the step at batch 1 (p50) and per plant-frame at batch 64;
beside it, in the same run, the classical observer: its step at batch 1 and per plant-frame
batched over the same 64 plants (`Classical.push_batch`).  Writes results/pareto.{json,md}.
"""
from __future__ import annotations

import glob
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from inference import onnx_latency
from edge_runtime.model import read_model
from edge_runtime.observers import Classical, push_many
from export.onnx_export import export
from sim.generate import generate
from train.run import RunDir

GOALS = {"arz": 0.1, "rd-exp": 1.5, "rd-pt": 5.0}  # neural / classical step at batch 1 (models issue)


def classical_us(info, ys, plants):
    """Per plant-frame, the classical observer over `plants` plants stepped together."""
    obs = [Classical(info) for _ in range(plants)]
    frames = [ys[i % len(ys)] for i in range(plants)]
    push_many(obs, [f[1] for f in frames])  # warm: streams and shared propagators
    times = []
    for k in range(2, 12):
        t = time.perf_counter()
        push_many(obs, [f[k] for f in frames])
        times.append(time.perf_counter() - t)
    return float(np.median(times)) / plants * 1e6


def measure(run_dir: Path, onnx_dir: Path, rng) -> dict:
    run = RunDir(run_dir)
    cfg, ev = run.read("config"), run.read("eval")
    m = cfg["profile"]["model"]
    path, _ = export(run_dir, onnx_dir / f"{run_dir.name}.onnx")
    info = read_model(path)
    ys = generate(info.benchmark, 8, seed=9, variant=info.meta["variant"], progress=False).y.astype(np.float32)
    b1, _ = onnx_latency(info, 1, rng, 300)
    b64, _ = onnx_latency(info, 64, rng, 30)
    c1, c64 = classical_us(info, ys, 1), classical_us(info, ys, 64)
    return {"run": str(run_dir), "benchmark": info.benchmark, "width": m["width"], "modes": m["modes"],
            "layers": m["layers"], "head": m["head"], "params": ev["params"], "epochs": ev["epochs"],
            "test_rel_l2": ev["test_rel_l2"], "step_b1_us": b1 * 1e6, "per_plant_b64_us": b64 / 64 * 1e6,
            "classical_b1_us": c1, "classical_b64_us": c64}


def table(rows) -> str:
    out = []
    for bench in sorted({r["benchmark"] for r in rows}):
        out += [f"\n#### {bench} (goal: step <= {GOALS[bench]:g} x classical at batch 1)", "",
                "| width | modes | layers | head | params | epochs | test rel. L2 | step b1 (us) | classical b1 (us) | "
                "ratio b1 | per plant-frame b64 (us) | classical batched b64 (us) | ratio b64 |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in sorted((r for r in rows if r["benchmark"] == bench), key=lambda r: r["step_b1_us"]):
            out.append(f"| {r['width']} | {r['modes']} | {r['layers']} | {r['head']} | {r['params']:,} | {r['epochs']} | "
                       f"{r['test_rel_l2']:.2e} | {r['step_b1_us']:.0f} | {r['classical_b1_us']:.0f} | "
                       f"{r['step_b1_us'] / r['classical_b1_us']:.2f} | {r['per_plant_b64_us']:.1f} | "
                       f"{r['classical_b64_us']:.1f} | {r['per_plant_b64_us'] / r['classical_b64_us']:.2f} |")
    return "\n".join(out)


def main(argv):
    dirs = [Path(a) for a in argv] or [Path(f"runs/{b}-recurrent") for b in GOALS] + \
        [Path(p) for p in sorted(glob.glob("runs/pareto/*-recurrent-*")) if Path(p, "eval.json").exists()]
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for d in dirs:
            rows.append(measure(d, Path(tmp), rng))
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "run"}), flush=True)
    md = table(rows)
    print(md)
    Path("results").mkdir(exist_ok=True)
    Path("results/pareto.json").write_text(json.dumps(rows, indent=1))
    Path("results/pareto.md").write_text(md.lstrip() + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
