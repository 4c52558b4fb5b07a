"""The recurrent models' graph layout: the shipped files against the same models as a baseline
commit shipped them, one step through the runtime's runner (`OnnxRunner.step`), one
onnxruntime thread, batch 1 and batch 1,000, in one run.

    python benchmarks/graph_layout.py [--baseline d39f942] [--repeats 5]

The baseline files come from git (`git show COMMIT:edge_runtime/models/NAME.onnx`), so the
comparison is reproducible from the repository alone.  Each figure is the best of `--repeats`
medians taken in interleaved rounds (old, new, old, new, ...: the machine's drift touches both
alike); the estimates of the two files are compared too: a model the baseline shipped with
other weights (rd-exp-recurrent-control, retrained since) is left out, this compares layouts.
Writes results/graph-layout.md.
"""
from __future__ import annotations

import edge_runtime.one_blas_thread  # noqa: F401 - as `edge-observer run` (before numpy)
import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from edge_runtime.core.model import read_model, shipped_models
from edge_runtime.core.runner import OnnxRunner

BATCHES = (1, 1000)


def inputs(info, batch: int, rng):
    u = rng.standard_normal((batch, info.nx, info.states)).astype(np.float32)
    # positive measurements: a derived channel may divide by one (arz's y_out / y_v)
    y = rng.uniform(0.5, 1.5, (batch, info.measurements + len(info.input_names))).astype(np.float32)
    t = np.full(batch, 0.1 * info.h, np.float32) if info.time_varying else None
    c = None
    if info.coeff_names:
        c = np.stack([rng.uniform(*info.coeff_range[name], (batch, info.nx)) for name in info.coeff_names],
                     axis=-1).astype(np.float32)
    return u, y, t, c


def timed(runner, args, calls: int) -> float:
    runner.step(*args)
    samples = []
    for _ in range(calls):
        t0 = time.perf_counter()
        runner.step(*args)
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="d39f942", help="the commit whose model files are the baseline")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="results/graph-layout.md")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in shipped_models():
            new = read_model(str(path))
            if new.kind != "recurrent":
                continue
            blob = subprocess.run(["git", "show", f"{args.baseline}:edge_runtime/models/{path.name}"],
                                  capture_output=True, check=True).stdout
            (Path(tmp) / path.name).write_bytes(blob)
            old = read_model(str(Path(tmp) / path.name))
            runners = {"old": OnnxRunner(old), "new": OnnxRunner(new)}
            row = {"model": path.stem}
            for batch in BATCHES:
                a = inputs(new, batch, rng)
                calls = 200 if batch == 1 else 5
                best = {k: timed(r, a, calls) for k, r in runners.items()}
                for _ in range(args.repeats - 1):  # interleaved rounds
                    for k, r in runners.items():
                        best[k] = min(best[k], timed(r, a, calls))
                row[batch] = best
                if batch == BATCHES[-1]:
                    out = {k: r.step(*a) for k, r in runners.items()}
                    row["diff"] = float(np.abs(out["new"] - out["old"]).max() / np.abs(out["old"]).max())
            if row["diff"] > 1e-4:  # other weights, not the same model in another layout
                print(f"{path.stem}: the baseline's file is another model ({row['diff']:.1e}); left out", flush=True)
                continue
            rows.append(row)
            print(row, flush=True)
    lines = [f"Recurrent models, one step through `OnnxRunner.step`, one onnxruntime thread: the files as commit "
             f"{args.baseline} shipped them (old) against the shipped ones (new, the same weights); best of "
             f"{args.repeats} interleaved medians.", "",
             "| model | batch 1: old / new (us) | speed-up | batch 1,000: old / new (us a plant) | speed-up | "
             "max difference (rel.) |", "|---|---|---|---|---|---|"]
    for r in rows:
        b1, bn = r[1], r[BATCHES[-1]]
        lines.append(f"| {r['model']} | {b1['old'] * 1e6:.0f} / {b1['new'] * 1e6:.0f} | {b1['old'] / b1['new']:.2f}x | "
                     f"{bn['old'] * 1e6 / BATCHES[-1]:.1f} / {bn['new'] * 1e6 / BATCHES[-1]:.1f} | "
                     f"{bn['old'] / bn['new']:.2f}x | {r['diff']:.1e} |")
    text = "\n".join(lines) + "\n"
    Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
