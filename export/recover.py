"""Rebuild a run directory from a shipped recurrent ONNX model, so that a model whose training run
was not kept can be evaluated and exported again (for instance after a change to the
export's graph) without retraining.

    python -m export.recover edge_runtime/models/rd-exp-recurrent.onnx --out runs/rd-exp-recurrent \
        [--train data/rd-exp-train.npz --test data/rd-exp-test.npz] [--results results]

The model is rebuilt exactly as `observer-train fit` builds it (configuration of the
model's profile, normaliser fitted on the training file: the model's own, or the same data
regenerated, whose bytes and sha256 differ with the package version in its metadata; its
statistics are checked against the file where the export kept them); the weights are read
from the ONNX initializers, by name where the exporter kept the parameter's name and by
(transposed) shape, unique or refused, where it folded a transpose into the constant.  The
result is accepted only if onnxruntime on the shipped file and torch on the rebuilt model
agree to the export's parity tolerance (another training file fails here).
Training history: the epochs from the file's metadata (else results/<benchmark>.json, as the time
and peak memory).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

from edge_runtime.core.model import ModelError, read_model
from export.onnx_export import PARITY_TOLERANCE, parity
from sim.dataset import DatasetError, file_hash
from train.config import profile as get_profile
from train.data import ObserverData
from train.fit import fit_normalizer, make_model, run_config
from train.run import RunDir, RunError
from train.spectral import SpectralConv1d


def _initializers(path) -> dict[str, torch.Tensor]:
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    return {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in graph.initializer}


def sizes_from_file(path) -> dict:
    """The FNO1d's width, head, modes and layers, read off the constants the exporter keeps by
    name (the lift's and the head's biases, the spectral blocks [modes, 2 width, 2 width])."""
    inits = _initializers(path)
    blocks = sorted(k for k in inits if k.startswith("model.net.spectral.") and k.endswith(".block"))
    try:
        return {"width": int(inits["model.net.lift.bias"].shape[0]), "head": int(inits["model.net.head.0.bias"].shape[0]),
                "modes": int(inits[blocks[0]].shape[0]), "layers": len(blocks)}
    except (KeyError, IndexError):
        raise RunError(f"{path}: its sizes cannot be read from its constants (no model_config in its metadata)") from None


def load_weights(model, path) -> list[str]:
    """Copy the ONNX initializers into `model`; returns the names matched by shape."""
    inits = _initializers(path)
    named = {name[len("model."):]: t for name, t in inits.items() if name.startswith("model.")}
    unnamed = {name: t for name, t in inits.items() if not name.startswith("model.")}
    params = dict(model.named_parameters())
    by_shape = []
    with torch.no_grad():
        for name, p in params.items():
            block = named.get(name.removesuffix("weight") + "block") if name.endswith(".weight") else None
            if name not in named and block is not None:  # exported as the frozen block weight
                try:
                    p.copy_(SpectralConv1d.weight_from_block(block))
                except (ValueError, RuntimeError) as e:
                    raise RunError(f"{path}: {name}: {e}") from None
                continue
            if name not in named and name + "_t" in named:  # exported transposed (FNO1d pointwise)
                p.copy_(named[name + "_t"].T.reshape(p.shape))
                continue
            if name in named:
                if named[name].shape != p.shape:
                    raise RunError(f"{path}: {name} has shape {tuple(named[name].shape)}, the model wants {tuple(p.shape)}")
                p.copy_(named[name])
                continue
            # the exporter stores Linear weights pre-transposed under a generated name
            hits = [k for k, t in unnamed.items() if p.dim() == 2 and t.shape == p.T.shape]
            if len(hits) != 1:
                raise RunError(f"{path}: cannot identify {name} {tuple(p.shape)} ({len(hits)} candidate constants)")
            p.copy_(unnamed.pop(hits[0]).T)
            by_shape.append(name)
        for name, buf in model.named_buffers():  # the normaliser: refitted, checked where the file has it
            if name in named and not torch.allclose(named[name].reshape(buf.shape), buf, rtol=1e-6, atol=1e-7):
                raise RunError(f"{path}: {name} differs from the statistics of the training file")
    return by_shape


def recover(model_path, out_dir, train_path=None, test_path=None, results_dir="results") -> dict:
    try:
        info = read_model(str(model_path))
    except ModelError as e:
        raise RunError(str(e)) from None
    bench, kind, meta = info.benchmark, info.kind, info.meta
    if kind != "recurrent":  # the FNO2d's small products get folded beyond recognition by the exporter
        raise RunError(f"{model_path}: only recurrent models can be rebuilt from their ONNX file (this is {kind})")
    train_path = Path(train_path or f"data/{bench}-train.npz")
    test_path = Path(test_path or f"data/{bench}-test.npz")
    # A regenerated training file differs in bytes from the original whenever its metadata does
    # (the package version is in it), so the hash alone would refuse a faithful copy.  What the
    # rebuild needs of the file is its normaliser: checked against the file's own statistics
    # where the export kept them, and by the parity check below in any case.
    same_file = file_hash(train_path) == meta["train_data_sha256"]
    prof = get_profile(meta["profile"], kind, bench)
    if meta.get("model_config"):  # the network's own sizes and options (a -fast or --homogeneous model)
        from train.config import ModelConfig

        prof = replace(prof, model=ModelConfig(**json.loads(meta["model_config"])))
    else:  # an older file: the network's sizes from its named constants (a -fast model is not the profile's size)
        prof = replace(prof, model=replace(prof.model, **sizes_from_file(model_path)))
    train = ObserverData(train_path, bench)
    test = ObserverData(test_path, bench)
    model = make_model(bench, train, prof.model)
    fit_normalizer(model, train)
    by_shape = load_weights(model, model_path)
    model.eval()
    run_meta = run_config(bench, kind, meta["profile"], prof, model, train, test) | {"recovered_from": str(model_path)}
    if not same_file:
        run_meta["model_train_data_sha256"] = meta["train_data_sha256"]
    rows = parity(model, kind, run_meta, Path(model_path), test)
    worst = max(r["rel_l2"] for r in rows)
    if worst > PARITY_TOLERANCE:
        raise RunError(f"{model_path}: rebuilt model differs from the file (rel. L2 {worst:.1e})")
    history = {}
    results = Path(results_dir) / f"{bench}.json"
    if results.exists():
        history = json.loads(results.read_text())["models"].get(kind, {})
    summary = {"status": f"recovered from {Path(model_path).name} (training: {history.get('status', 'unknown')})",
               "epochs": int(meta["epochs"]) if meta.get("epochs") else history.get("epochs"),
               "train_seconds": 3600 * history.get("train_hours", float("nan")),
               "peak_rss_mb": None}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = RunDir(out)
    run.write("config", run_meta)
    run.save_tensors("model", {"model": model.state_dict()})
    run.write("summary", summary)
    return {"out": str(out), "parity": worst, "matched_by_shape": by_shape, "same_train_file": same_file}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model")
    ap.add_argument("--out", required=True)
    ap.add_argument("--train")
    ap.add_argument("--test")
    ap.add_argument("--results", default="results")
    args = ap.parse_args(argv)
    try:
        r = recover(args.model, args.out, args.train, args.test, args.results)
    except (RunError, DatasetError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"rebuilt {r['out']} from {args.model}: parity {r['parity']:.1e} (by shape: {', '.join(r['matched_by_shape'])})"
          + ("" if r["same_train_file"] else "; the training file was regenerated (another sha256), its normaliser "
             "matches"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
