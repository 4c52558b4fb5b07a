"""int8 and fp16 study of the shipped models: accuracy and speed of each variant, measured
in one run against the float32 model and the classical observer's step.

    python benchmarks/quantize.py [--models rd-exp-recurrent,...] [--n 20] [--out results/quantize.json]

(a run over some models replaces their entries in --out and keeps the others')

Variants (onnxruntime's own tools):
- `int8 dynamic`: quantize_dynamic, int8 weights of every MatMul/Gemm, activations quantised
  per call (per-channel scales fail there: the spectral layers' per-mode blocks are 3-D);
- `int8 dynamic lift+head+pointwise` (per tensor, and per channel): only the products with a
  2-D weight, the spectral layers stay float32;
- `int8 static`: quantize_static (QDQ), activations calibrated on 8 training-like instances;
- `fp16`: float16 weights and activations (inputs and outputs stay float32).
Accuracy: the paper's metric of the rollout (recurrent) or the chained windows (feed-forward)
against the PDE observer on fresh instances (seed 31), both started from each plant's own
initial estimate (as the daemon starts them); speed: one step (recurrent) or one window
(feed-forward) at batch 1 on one thread, the best of three medians taken in interleaved
rounds over the variants (the machine's drift then touches every variant alike), and the
classical observer's same work.  A variant is kept only where its error stays within 1.1x
the float32 model's.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import per_model_results  # sibling modules (python puts benchmarks/ first on sys.path)
from inference import _timeit
from edge_runtime.core.errors import rel_l2_paper
from edge_runtime.core.model import make_session, read_model, shipped_models
from edge_runtime.core.observers import Classical, stream_initial_estimate
from edge_runtime.core.runner import OnnxRunner
from sim.generate import generate

ROUNDS = 3


def _p50(fn, repeats=200, warm=20):
    return _timeit(fn, repeats, warm)[0]


class _Calibration:
    def __init__(self, runner, ds):
        self.feeds = []
        info = runner.info
        for i in range(min(8, ds.n)):
            if info.kind == "recurrent":
                for k in range(1, len(ds.t), 10):
                    self.feeds.append(runner.feed(ds.u_hat[i:i + 1, k - 1], ds.y[i:i + 1, k], (k - 1) * info.h))
            else:
                self.feeds.append(runner.feed(ds.u_hat[i:i + 1, 0], ds.y[i:i + 1, 1:1 + info.window]))
        self.it = iter(self.feeds)

    def get_next(self):
        return next(self.it, None)


def gemm_as_matmul(model):
    """Each Gemm (alpha = beta = 1, transA = 0, a constant B) as MatMul by B (transposed where
    transB = 1) and Add of its C: the same function in the layout the quantisers know."""
    from onnx import helper, numpy_helper

    inits = {i.name: i for i in model.graph.initializer}
    nodes = []
    for node in model.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type != "Gemm" or attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0 or \
                attrs.get("beta", 1.0) != 1.0 or node.input[1] not in inits:
            nodes.append(node)
            continue
        weight = node.input[1]
        if attrs.get("transB", 0):
            t = numpy_helper.to_array(inits[weight]).T.copy()
            weight = f"{node.input[1]}_t_{node.name}"
            model.graph.initializer.append(numpy_helper.from_array(t, weight))
        product = f"{node.output[0]}_matmul"
        nodes.append(helper.make_node("MatMul", [node.input[0], weight], [product if len(node.input) > 2 else node.output[0]],
                                      name=f"{node.name}_matmul"))
        if len(node.input) > 2:
            nodes.append(helper.make_node("Add", [product, node.input[2]], [node.output[0]], name=f"{node.name}_add"))
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    used = {i for n in nodes for i in n.input}
    kept = [i for i in model.graph.initializer if i.name in used]  # the transposed weights replace theirs
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)
    return model


def variants(info, tmp: Path, calib_ds):
    from onnxruntime.quantization import QuantType, quantize_dynamic, quantize_static
    from onnxruntime.transformers.float16 import convert_float_to_float16
    import onnx

    yield "float32", str(info.path)
    # the quantisers' inputs: Gemm as MatMul + Add (onnxruntime's dynamic quantiser has MatMul
    # in its integer-op registry, not Gemm); the float32 row runs the shipped file itself
    src = str(tmp / "matmul.onnx")
    onnx.save(gemm_as_matmul(onnx.load(str(info.path))), src)
    out = tmp / "dyn.onnx"
    quantize_dynamic(src, str(out), weight_type=QuantType.QInt8)
    yield "int8 dynamic", str(out)
    model = onnx.load(src)
    weights = {i.name: len(i.dims) for i in model.graph.initializer}
    # the lift, pointwise and head products: a 2-D weight on the right; the spectral layers'
    # DFT bases (constants on the left) and per-mode blocks (3-D) stay float32
    outer = [n.name for n in model.graph.node if n.op_type in ("MatMul", "Gemm") and weights.get(n.input[1]) == 2]
    out = tmp / "dyn-outer.onnx"
    quantize_dynamic(src, str(out), weight_type=QuantType.QInt8, nodes_to_quantize=outer)
    yield "int8 dynamic lift+head+pointwise", str(out)
    out = tmp / "dyn-outer-pc.onnx"
    quantize_dynamic(src, str(out), weight_type=QuantType.QInt8, nodes_to_quantize=outer, per_channel=True)
    yield "int8 dynamic lift+head+pointwise, per channel", str(out)
    out = tmp / "static.onnx"
    quantize_static(src, str(out), _Calibration(OnnxRunner(info), calib_ds))
    yield "int8 static", str(out)
    out = tmp / "fp16.onnx"
    onnx.save(convert_float_to_float16(onnx.load(src), keep_io_types=True), str(out))
    yield "fp16", str(out)


def study(name, n):
    info = read_model(name)
    ds = generate(info.benchmark, n, seed=31, variant=info.meta["variant"], progress=False)
    calib = generate(info.benchmark, 8, seed=32, variant=info.meta["variant"], progress=False)
    u0 = np.stack([stream_initial_estimate(info, ds.y[i, 1].astype(np.float32)) for i in range(n)])
    ref = np.stack([np.stack([obs.push(y)[0] for y in ds.y[i, 1:].astype(np.float32)])
                    for i, obs in enumerate(Classical(info) for _ in range(n))])
    classical = Classical(info)
    y1 = ds.y[0, 1].astype(np.float32)
    frames = 1 if info.kind == "recurrent" else info.window

    def classical_work():  # inside the horizon, where the observer's propagators are cached (rd-pt's vary in t)
        if classical.frame + frames > info.horizon_frames:
            classical.reset()
        for _ in range(frames):
            classical.push(y1)

    for _ in range(len(ds.t)):  # one pass over the horizon first: the propagators are built once
        classical_work()
    t_classical = min(_p50(classical_work, repeats=50 if frames > 1 else 200) for _ in range(ROUNDS))
    rows, timed = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for label, path in variants(info, Path(tmp), calib):
            runner = OnnxRunner(info, make_session(path))
            try:
                pred = runner.rollout(u0, ds.y[:, 1:])
                err = rel_l2_paper(pred, ref[:, :pred.shape[1]])
            except Exception as e:  # noqa: BLE001 - a variant onnxruntime cannot run is reported, not fatal
                rows.append({"variant": label, "error": str(e).splitlines()[0][:100]})
                continue
            feed = runner.feed(u0[:1], ds.y[:1, 1] if info.kind == "recurrent" else ds.y[:1, 1:1 + info.window])
            rows.append({"variant": label, "rel_l2": err, "size_mb": Path(path).stat().st_size / 1e6})
            timed.append((rows[-1], lambda s=runner.session, f=feed: s.run(None, f)))
        repeats = 2000 if frames == 1 else 30
        for _ in range(ROUNDS):
            for row, call in timed:
                row["p50_us"] = min(row.get("p50_us", np.inf), _p50(call, repeats) * 1e6)
    base = rows[0]
    for r in rows:
        if "rel_l2" in r:
            r["vs_float32_error"] = r["rel_l2"] / base["rel_l2"]
            r["speedup"] = base["p50_us"] / r["p50_us"]
            r["vs_classical"] = r["p50_us"] / (t_classical * 1e6)
            r["keep"] = r["rel_l2"] <= 1.1 * base["rel_l2"]
    return {"model": name, "classical_p50_us": t_classical * 1e6, "rows": rows}


def table(res) -> str:
    lines = [f"### {res['model']} (classical observer, same work: {res['classical_p50_us']:.0f} us)", "",
             "| variant | test rel. L2 | x float32 error | p50 (us) | speed-up | x classical | size (MB) | keep |",
             "|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        if "rel_l2" not in r:
            lines.append(f"| {r['variant']} | failed: {r['error']} | | | | | | no |")
            continue
        lines.append(f"| {r['variant']} | {r['rel_l2']:.3e} | {r['vs_float32_error']:.2f} | {r['p50_us']:.0f} | "
                     f"{r['speedup']:.2f} | {r['vs_classical']:.2f} | {r['size_mb']:.1f} | {'yes' if r['keep'] else 'no'} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(p.stem for p in shipped_models()))
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--out", default="results/quantize.json")
    args = ap.parse_args()
    results = []
    for name in args.models.split(","):
        results.append(study(name, args.n))
        print(table(results[-1]), "\n", flush=True)
    per_model_results.update(args.out, results)


if __name__ == "__main__":
    main()
