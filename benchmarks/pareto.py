"""Pareto study: model size against test error, step time and fleet throughput.

    python benchmarks/pareto.py [RUN_DIR_OR_MODEL ...]   (default: the shipped models, runs/pareto/*)

For each evaluated run: its width, modes, layers, head, parameters and test error
(eval.json), then its ONNX export (parity-checked) timed with onnxruntime on one thread: a
call at batch 1 (p50; recurrent: one step, feed-forward: one window) and per plant at batch
64; beside it, in the same run, the classical observer doing the same work (one frame, or
the window's W frames) at batch 1 and batched over the same 64 plants
(`Classical.push_batch`).  Writes results/pareto.{json,md}.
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
from edge_runtime.core.model import read_model, shipped_models
from edge_runtime.core.observers import Classical, push_many
from export.onnx_export import export
from sim.generate import generate
from train.run import RunDir

# neural / classical at batch 1 (models issue): a recurrent step; a feed-forward window: no slower
GOALS = {("arz", "recurrent"): 0.1, ("rd-exp", "recurrent"): 1.5, ("rd-pt", "recurrent"): 5.0,
         ("arz", "feedforward"): 1.0, ("rd-exp", "feedforward"): 1.0, ("rd-pt", "feedforward"): 1.0}


def _classical_pass(info, ys, plants, frames):
    obs = [Classical(info) for _ in range(plants)]
    push_many(obs, [ys[i % len(ys), 1] for i in range(plants)])
    times = []
    for k in range(2, frames + 1):
        t = time.perf_counter()
        push_many(obs, [ys[i % len(ys), k] for i in range(plants)])
        times.append(time.perf_counter() - t)
    return times


def classical_us(info, ys, plants, frames: int = 30):
    """Per plant-frame, the classical observer over `plants` plants stepped together.  A first
    pass over the same frames builds the shared (time-varying) propagators before timing."""
    _classical_pass(info, ys, plants, frames)
    return float(np.median(_classical_pass(info, ys, plants, frames))) / plants * 1e6


def sizes_and_errors(entry: Path, onnx_dir: Path):
    """(onnx path, model sizes, params, epochs, test error) of a run directory (exported here,
    parity-checked) or of a shipped model (sizes from its `model_config` metadata)."""
    if entry.is_dir():
        run = RunDir(entry)
        m, ev = run.read("config")["profile"]["model"], run.read("eval")
        path, _ = export(entry, onnx_dir / f"{entry.name}.onnx")
        return path, m, ev["params"], ev["epochs"], ev["test_rel_l2"]
    import json

    info = read_model(str(entry))
    if "model_config" not in info.meta:  # (the profile's name says nothing of a -fast model's sizes)
        raise SystemExit(f"{entry}: exported before its metadata recorded model_config: pass its run directory")
    m = json.loads(info.meta["model_config"])
    return info.path, m, int(info.meta["params"]), int(info.meta["epochs"]), info.test_rel_l2


def measure(entry: Path, onnx_dir: Path, rng) -> dict:
    path, m, params, epochs, err = sizes_and_errors(entry, onnx_dir)
    info = read_model(str(path))
    ys = generate(info.benchmark, 8, seed=9, variant=info.meta["variant"], progress=False).y.astype(np.float32)
    repeats = 2000 if info.kind == "recurrent" else 20
    # the best of three medians: a fresh session's first thousand calls run slower (measured:
    # 138 then 94 us for the same arz model)
    b1 = min(onnx_latency(info, 1, rng, repeats)[0] for _ in range(3))
    b64 = min(onnx_latency(info, 64, rng, max(5, repeats // 10))[0] for _ in range(3))
    frames = 1 if info.kind == "recurrent" else info.window
    c1, c64 = frames * classical_us(info, ys, 1), frames * classical_us(info, ys, 64)
    return {"model": str(entry), "benchmark": info.benchmark, "kind": info.kind, "width": m["width"],
            "modes": m["modes"], "layers": m["layers"], "head": m["head"], "params": params, "epochs": epochs,
            "test_rel_l2": err, "step_b1_us": b1 * 1e6, "per_plant_b64_us": b64 / 64 * 1e6,
            "classical_b1_us": c1, "classical_b64_us": c64}


# the accuracy bar for a fast variant where it sets one (arz: a test error of at most 1e-2)
FAST_BAR = {"arz": 1e-2}


def fast_picks(rows) -> dict:
    """The rule for `<benchmark>-recurrent-fast.onnx`: the fastest recurrent model (step at
    batch 1; steps within 10% of the fastest count as a tie, won by the lower error) whose
    test error is at most 1.25x the shipped accurate model's, or at most the issue's bar where
    that is looser; none when that is the accurate model itself."""
    picks = {}
    for bench in sorted({r["benchmark"] for r in rows}):
        rec = [r for r in rows if r["benchmark"] == bench and r["kind"] == "recurrent"]
        accurate = next((r for r in rec if r["model"].endswith(f"{bench}-recurrent.onnx")), None)
        if accurate is None:
            continue
        bar = max(1.25 * accurate["test_rel_l2"], FAST_BAR.get(bench, 0.0))
        within = [r for r in rec if r["test_rel_l2"] <= bar]
        floor = min(r["step_b1_us"] for r in within)  # steps within 10% of the fastest are a tie: the more accurate
        best = min((r for r in within if r["step_b1_us"] <= 1.1 * floor), key=lambda r: r["test_rel_l2"])
        picks[bench] = {"bar": bar, "pick": None if best is accurate else best["model"],
                        "step_b1_us": best["step_b1_us"], "test_rel_l2": best["test_rel_l2"]}
    return picks


def table(rows) -> str:
    out = []
    for bench, kind in sorted({(r["benchmark"], r["kind"]) for r in rows}):
        call = "step" if kind == "recurrent" else "window"
        out += [f"\n#### {bench} {kind} (goal: a {call} <= {GOALS[bench, kind]:g} x the classical observer's at batch 1)",
                "", f"| width | modes | layers | head | params | epochs | test rel. L2 | {call} b1 (us) | classical b1 (us) | "
                f"ratio b1 | per plant b64 (us) | classical batched b64 (us) | ratio b64 |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in sorted((r for r in rows if (r["benchmark"], r["kind"]) == (bench, kind)), key=lambda r: r["step_b1_us"]):
            out.append(f"| {r['width']} | {r['modes']} | {r['layers']} | {r['head']} | {r['params']:,} | {r['epochs']} | "
                       f"{r['test_rel_l2']:.2e} | {r['step_b1_us']:.0f} | {r['classical_b1_us']:.0f} | "
                       f"{r['step_b1_us'] / r['classical_b1_us']:.2f} | {r['per_plant_b64_us']:.1f} | "
                       f"{r['classical_b64_us']:.1f} | {r['per_plant_b64_us'] / r['classical_b64_us']:.2f} |")
    return "\n".join(out)


def main(argv):
    entries = [Path(a) for a in argv] or [p for p in shipped_models() if not p.stem.endswith("-fast")] + \
        [Path(p) for p in sorted(glob.glob("runs/pareto/*-*-w*")) if Path(p, "eval.json").exists()]
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for entry in entries:
            rows.append(measure(entry, Path(tmp), rng))
            print(json.dumps(rows[-1]), flush=True)
    md = table(rows)
    picks = fast_picks(rows)
    md += "\n\nFast variants (rule: the fastest recurrent model within 1.25x the accurate model's test error, or within 1e-2 for arz; steps within 10% tie, the lower error wins):\n"
    for bench, p in picks.items():
        md += (f"\n- {bench}: bar {p['bar']:.2e}: " + (f"{p['pick']} ({p['test_rel_l2']:.2e}, {p['step_b1_us']:.0f} us)"
                                                      if p["pick"] else "none faster than the accurate model"))
    print(md)
    Path("results").mkdir(exist_ok=True)
    Path("results/pareto.json").write_text(json.dumps({"rows": rows, "fast": picks}, indent=1))
    Path("results/pareto.md").write_text(md.lstrip() + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
