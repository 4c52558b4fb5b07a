"""Inference latency: torch eager vs onnxruntime (io_binding) vs the classical observer.

    python benchmarks/inference.py [NAME=RUN_DIR ...]

NAME is a shipped model (`<benchmark>-<kind>`) or an .onnx path, RUN_DIR its training run
(for the torch side).  Without arguments: every shipped model with `runs/<NAME>`.
Per call: a recurrent model per step, a feed-forward model per window; batch 1, one
thread; medians and p99 over repeated calls, and throughput at batch 64.  The classical
observer is `sim`'s streaming form doing the same work (one frame, or one window of frames).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from edge_runtime.core.model import read_model, shipped_models
from edge_runtime.core.runner import OnnxRunner


def _timeit(fn, repeats=200, warm=10):
    for _ in range(warm):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(np.percentile(times, 99))


def _inputs(runner, batch, rng):
    info = runner.info
    u0 = rng.standard_normal((batch, info.nx, info.states)).astype(np.float32) + info.initial_estimate()
    steps = None if info.kind == "recurrent" else info.window
    y_shape = (batch, info.measurements) if steps is None else (batch, steps, info.measurements)
    return runner.feed(u0, (rng.standard_normal(y_shape) * 0.01 + 1).astype(np.float32))


def onnx_latency(info, batch, rng, repeats):
    runner = OnnxRunner(info)
    sess = runner.session
    feed = _inputs(runner, batch, rng)
    out_name = sess.get_outputs()[0].name
    shape = [batch] + [d for d in info.outputs[out_name][1:]]
    out = np.empty(shape, dtype=np.float32)
    binding = sess.io_binding()
    for name, arr in feed.items():
        binding.bind_cpu_input(name, arr)
    binding.bind_output(out_name, "cpu", 0, np.float32, out.shape, out.ctypes.data)
    return _timeit(lambda: sess.run_with_iobinding(binding), repeats)


def torch_latency(info, run_dir, batch, rng, repeats):
    import torch

    from train.fit import load_run

    torch.set_num_threads(1)
    model, _ = load_run(run_dir)
    feed = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in _inputs(OnnxRunner(info), batch, rng).items()}
    args = list(feed.values())
    with torch.no_grad():
        return _timeit(lambda: model(*args), repeats)


def classical_latency(info, rng, repeats):
    from sim import make_benchmark
    from sim.simulate import StreamingObserver

    bench = make_benchmark(info.benchmark, info.meta["variant"])
    frames = 1 if info.kind == "recurrent" else info.window
    obs = StreamingObserver(bench, bench.default_initial_estimate(1))
    y0 = bench.measure(bench.from_frame(bench.default_initial_estimate(1) + 0.0))
    ys = [y0 * (1 + 1e-3 * k) for k in range(frames)]

    def work():
        if obs.frame_index + frames > info.horizon_frames:  # stay inside the horizon, as the other benchmarks
            obs.__init__(bench, bench.default_initial_estimate(1))
        for y in ys:
            obs.step(y)

    return _timeit(work, repeats)


def main(argv):
    pairs = [a.split("=", 1) for a in argv] or [(p.stem, f"runs/{p.stem}") for p in shipped_models()]
    rng = np.random.default_rng(0)
    rows = []
    for name, run in pairs:
        info = read_model(name)
        repeats = 200 if info.kind == "recurrent" else 30
        ort_p50, ort_p99 = onnx_latency(info, 1, rng, repeats)
        t_p50, t_p99 = torch_latency(info, run, 1, rng, repeats) if os.path.isdir(run) else (float("nan"),) * 2
        b64, _ = onnx_latency(info, 64, rng, max(5, repeats // 10))
        c_p50, _ = classical_latency(info, rng, max(5, repeats // 4))
        rows.append((info.path.stem, info.kind, t_p50, t_p99, ort_p50, ort_p99, ort_p50 / t_p50, 64 / b64, c_p50))
    print("inference per call (recurrent: one step; feed-forward: one window), batch 1, one thread")
    print("| model | kind | torch p50 | torch p99 | onnxruntime p50 | onnxruntime p99 | ort / torch | ort batch-64 instances/s | classical p50 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2] * 1e6:.0f} us | {r[3] * 1e6:.0f} us | {r[4] * 1e6:.0f} us | {r[5] * 1e6:.0f} us | "
              f"{r[6]:.2f} | {r[7]:,.0f} | {r[8] * 1e6:.0f} us |")


if __name__ == "__main__":
    main(sys.argv[1:])
