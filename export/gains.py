"""A neural-gains run (train.gains) -> ONNX with the gains contract (edge_runtime.core.gains) and a
torch-vs-onnxruntime parity check on the run's held-out lam."""
from __future__ import annotations

import json
import os
import warnings
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge_runtime.core.gains import GainsRunner, contract_io, read_gains
from edge_runtime.core.model import MODEL_FORMAT
from export.onnx_export import DEFAULT_OPSET, flush_tiny_weights
from sim import __version__
from train.fno import FNO1d
from train.gains import load_gains_run, test_error
from train.run import RunDir, RunError


class _Gains(nn.Module):  # the argument name is the contract's input name
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, coeffs):
        return self.model(coeffs)


def parity(model, path: Path, lam: np.ndarray) -> list[dict]:
    """torch against the runtime's runner on held-out lam: p1's relative L2 per instance."""
    runner = GainsRunner(read_gains(str(path)))
    rows = []
    for batch in (len(lam), 1):
        c = torch.tensor(lam[:batch], dtype=torch.float32)[..., None]
        with torch.no_grad():
            ref1, ref10 = (a.numpy().astype(np.float64) for a in model(c))
        got1, got10 = runner.predict(c.numpy())
        rel = np.linalg.norm(got1 - ref1, axis=1) / np.linalg.norm(ref1, axis=1)
        rows.append({"batch": batch, "what": "p1, p10", "max_abs": float(np.abs(got1 - ref1).max()),
                     "max_rel": float(np.abs(got10 - ref10).max() / np.abs(ref10).max()), "rel_l2": float(rel.max())})
    return rows


def export_gains(run_dir, out, opset: int = DEFAULT_OPSET) -> tuple[Path, list[dict]]:
    import onnx

    model, config = load_gains_run(run_dir)
    run = RunDir(run_dir)
    with np.load(run.file("gains_data")) as z:
        data = {k: z[k] for k in z.files}
    errors = test_error(model, data)
    for layer in model.modules():
        if isinstance(layer, FNO1d):
            layer.freeze_for_export()
    out = Path(out)
    if not out.parent.is_dir() or not os.access(out.parent, os.W_OK):
        raise RunError(f"{out}: cannot write there (no such directory or not writable)")
    inputs, outputs = contract_io()
    example = torch.tensor(data["test_lam"][:2], dtype=torch.float32)[..., None]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(_Gains(model).eval(), (example,), input_names=list(inputs),
                                    output_names=list(outputs), dynamic_shapes={"coeffs": {0: torch.export.Dim("batch", min=1)}},
                                    opset_version=opset, dynamo=True, verbose=False)
    proto = program.model_proto
    flushed = flush_tiny_weights(proto)
    lam = data["train_lam"]
    meta = {
        "edge_observer.format": MODEL_FORMAT, "benchmark": config["benchmark"], "kind": "gains",
        "nx": str(config["nx"]), "x": json.dumps(np.linspace(0, 1, config["nx"]).tolist()), "eps": repr(config["eps"]),
        "coeff_names": json.dumps(["lam"]), "coeff_range": json.dumps({"lam": [float(lam.min()), float(lam.max())]}),
        "family": json.dumps({"n_train": config["n_train"], "seed": config["seed"], "lam_mean": [
            float(lam.mean(axis=1).min()), float(lam.mean(axis=1).max())]}),
        "test_p1_rel_l2": json.dumps(errors), "sizes": json.dumps(config["sizes"]),
        "params": str(sum(p.numel() for p in model.parameters())), "flushed_weights": str(flushed),
        "versions": json.dumps({"torch": torch.__version__, "onnx": version("onnx"), "edge-observer": __version__}),
    }
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    tmp = out.with_suffix(".tmp.onnx")
    onnx.save(proto, tmp)
    onnx.checker.check_model(str(tmp), full_check=True)
    rows = parity(model, tmp, data["test_lam"])
    entry = proto.metadata_props.add()
    entry.key, entry.value = "parity_rel_l2", repr(max(r["rel_l2"] for r in rows))
    onnx.save(proto, tmp)
    os.replace(tmp, out)
    return out, rows
