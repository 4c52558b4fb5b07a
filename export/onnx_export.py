"""Checkpoint -> ONNX with the contract's layout and metadata, and a torch-vs-onnxruntime
parity check that runs on every export."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import warnings
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge_runtime.core.model import MODEL_FORMAT, contract_io, read_model
from edge_runtime.core.runner import OnnxRunner
from sim import __version__, make_benchmark
from sim.dataset import file_hash
from train.rollout import recurrent_rollout
from train.data import ObserverData
from train.fit import load_run
from train.run import RunDir, RunError
from train.fno import FNO1d

PARITY_TOLERANCE = 1e-5  # relative L2 of the rollout / window, torch vs onnxruntime
# weights below this magnitude change no float32 output (measured: rollouts bit-identical) but
# their products are denormal numbers, which MLAS's kernels compute ~50x slower: the arz
# recurrent step went 570 -> 184 us once its 60,646 such weights were set to zero
DENORMAL_FLOOR = 1e-12


def flush_tiny_weights(proto, floor: float = DENORMAL_FLOOR) -> int:
    """Set the float32 initialisers with 0 < |w| < floor to exactly 0; how many were."""
    from onnx import numpy_helper

    flushed = 0
    for init in proto.graph.initializer:
        w = numpy_helper.to_array(init)
        if w.dtype != np.float32:
            continue
        tiny = (w != 0) & (np.abs(w) < floor)
        if tiny.any():
            flushed += int(tiny.sum())
            init.CopyFrom(numpy_helper.from_array(np.where(tiny, np.float32(0), w), init.name))
    return flushed
DEFAULT_OPSET = 20  # 20 has Gelu as one op (18 spells it with Erf in five)


# Two wrappers that differ only in their argument names: torch.export takes the ONNX input
# names and the dynamic axes from them, so each contract gets its own signature.
class _Recurrent(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, u_hat, y, t=None):
        return self.model(u_hat, y, t)


class _RecurrentWithInputs(nn.Module):
    """A closed-loop model: the boundary inputs `u` are the network's channels after y."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, u_hat, y, u):
        return self.model(u_hat, torch.cat([y, u], dim=-1), None)


class _TimedRecurrentWithInputs(_RecurrentWithInputs):
    def forward(self, u_hat, y, t, u):
        return self.model(u_hat, torch.cat([y, u], dim=-1), t)


class _RecurrentWithCoeffs(_Recurrent):
    """A coefficient-conditioned model (rd-var): the plant's coefficients `coeffs` [B, nx, P]."""

    def forward(self, u_hat, y, coeffs):
        return self.model(u_hat, y, None, coeffs)


class _Window(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, u_hat0, y, t=None):
        return self.model(u_hat0, y, t)



def _metadata(model, meta: dict, run: Path) -> dict:
    bench = make_benchmark(meta["benchmark"], meta["train_meta"]["variant"])
    evaluation = RunDir(run).read("eval")
    kind = meta["kind"]
    initial_state = bench.default_initial_estimate(1)[0]
    initial = json.dumps(np.round(initial_state, 8).tolist()) if np.any(initial_state) else "zeros"
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    train_path = Path(meta["train"])
    return {
        "edge_observer.format": MODEL_FORMAT, "benchmark": meta["benchmark"], "kind": kind,
        "variant": meta["train_meta"]["variant"], "nx": str(bench.nx), "x": json.dumps(bench.x.tolist()),
        "h": repr(float(meta["h"])), "window": "" if kind == "recurrent" else str(model.config.window or meta["frames"]),
        "horizon_frames": str(meta["frames"]),
        "state_names": json.dumps(meta["train_meta"]["state_names"]),
        "measurement_names": json.dumps(meta["train_meta"]["measurement_names"]),
        "initial_estimate": initial, "time_varying": "true" if model.uses_time else "false",
        "test_rel_l2": repr(evaluation["test_rel_l2"]), "profile": meta["profile_name"],
        "versions": json.dumps({"torch": torch.__version__, "onnx": version("onnx"), "edge-observer": __version__}),
        # a recovered run keeps the digest of the file that trained the model (its own is a regenerated copy)
        "train_data_sha256": meta.get("model_train_data_sha256") or (file_hash(train_path) if train_path.exists() else ""),
        "train_data_seed": str(meta["train_meta"].get("seed")), "source_commit": commit,
        # the zoo's README is rendered from these (models/*.onnx are its only source)
        "params": str(evaluation.get("params", meta.get("params", ""))), "epochs": str(evaluation.get("epochs", "")),
        # the network's sizes (width, modes, layers, head, ...): what a model is, not what its profile said
        "model_config": json.dumps(dataclasses.asdict(model.config)),
        # closed-loop models: the inputs after the measurements, and the state feedback the
        # runtime applies to an estimate (U = gain . u_hat), so that it needs nothing from sim
        **({"input_names": json.dumps(meta["input_names"]),
            "control_gain": json.dumps(np.asarray(bench.control_row(), np.float64).tolist()),
            "control_damping": repr(float(bench.control_damping))} if meta.get("input_names") else {}),
        # noise-trained models (issue 39): the sensor their training data came through, and their label
        **({"sensor": json.dumps({**meta["train_meta"]["sensor"],
                                  "label": meta["profile"]["train"].get("label", "pde")})}
           if meta["train_meta"].get("sensor") else {}),
        # conditioned models: the coefficients fed as `coeffs`, and the range they had in training
        **({"coeff_names": json.dumps(meta["coeff_names"]), "coeff_range": json.dumps(coeff_range(meta))}
           if meta.get("coeff_names") else {}),
    }


def coeff_range(meta: dict) -> dict:
    """{name: [low, high]} of the coefficients in training: the run's record, or (a run from
    before it kept one) its training file's."""
    if "coeff_range" in meta:
        return meta["coeff_range"]
    c = ObserverData(meta["train"], meta["benchmark"]).coeffs
    return {name: [float(c[..., i].min()), float(c[..., i].max())] for i, name in enumerate(meta["coeff_names"])}


def _example_inputs(model, kind, meta, batch: int, data: ObserverData | None, gen: torch.Generator):
    nx, s, m = meta["shape"]
    w = model.config.window or meta["frames"]
    n = model.norm
    if data is not None:
        idx = torch.arange(min(batch, data.n))
        u0 = data.u_hat[idx, 0]
        y = data.y[idx, 1:] if kind == "recurrent" else data.y[idx, 1:w + 1]
        c = None if data.coeffs is None else data.coeffs[idx, 1:]
    else:  # drawn from the training statistics
        u0 = n.u_mean + n.u_std * torch.randn(batch, nx, s, generator=gen)
        steps = meta["frames"] if kind == "recurrent" else w
        y = n.y_mean + n.y_std * torch.randn(batch, steps, m, generator=gen)
        c = None
        if model.coeffs:  # one smooth coefficient profile per instance, held over the horizon
            c = n.c_mean + n.c_std * torch.rand(batch, 1, 1, model.coeffs, generator=gen) * \
                torch.cos(torch.pi * torch.linspace(0, 1, nx))[None, None, :, None]
            c = c.expand(batch, steps, nx, model.coeffs)
    return u0, y, c


@torch.no_grad()
def _run_torch(model, kind, u0, y, h, coeffs=None):
    """The torch reference of the parity check: the training side's own rollout (recurrent)
    or one window from t = 0 (feed-forward; y holds its W frames)."""
    t0 = torch.zeros(u0.shape[0])
    if kind == "recurrent":
        return recurrent_rollout(model, u0, y, t0, h, coeffs).numpy()
    return model(u0, y, t0).numpy()


def parity(model, kind, meta, path: Path, data: ObserverData | None, batch: int = 8) -> list[dict]:
    """torch against the runtime's own runner (the path the daemon takes), one thread."""
    runner = OnnxRunner(read_model(str(path)))
    gen = torch.Generator().manual_seed(0)
    rows = []
    for b in (batch, 1):
        u0, y, c = _example_inputs(model, kind, meta, b, data, gen)
        ref = _run_torch(model, kind, u0, y, meta["h"], c)
        got = runner.rollout(u0.numpy(), y.numpy(), None if c is None else c.numpy()) if kind == "recurrent" else \
            runner.window(u0.numpy(), y.numpy(), 0.0)
        diff = np.abs(got - ref)
        per = np.sqrt((diff**2).reshape(len(ref), -1).sum(1)) / np.sqrt((ref**2).reshape(len(ref), -1).sum(1)).clip(1e-12)
        rows.append({"batch": int(u0.shape[0]), "what": "rollout over the horizon" if kind == "recurrent" else "window",
                     "max_abs": float(diff.max()), "max_rel": float((diff / np.abs(ref).clip(1e-6)).max()),
                     "rel_l2": float(per.mean())})
    return rows


def export(run_dir, out, verify=None, opset: int = DEFAULT_OPSET) -> tuple[Path, list[dict]]:
    import onnx

    run = Path(run_dir)
    RunDir(run).read("eval")  # refuses a run that was not evaluated
    if not 18 <= opset <= onnx.defs.onnx_opset_version():
        raise RunError(f"opset {opset} is not supported (choose 18..{onnx.defs.onnx_opset_version()})")
    out = Path(out)
    if not out.parent.is_dir() or not os.access(out.parent, os.W_OK):
        raise RunError(f"{out}: cannot write there (no such directory or not writable)")
    model, meta = load_run(run)
    kind = meta["kind"]
    data = ObserverData(verify, meta["benchmark"]) if verify else None
    for layer in model.modules():
        if isinstance(layer, FNO1d):
            layer.freeze_for_export()
    n_inputs, n_coeffs = len(meta.get("input_names") or []), len(meta.get("coeff_names") or [])
    if (n_inputs or n_coeffs) and kind != "recurrent":
        raise RunError(f"{run}: a {kind} model with inputs or coefficients has no ONNX contract (they are recurrent)")
    if n_coeffs and (n_inputs or model.uses_time):
        raise RunError(f"{run}: a conditioned model with inputs or a time channel has no ONNX contract yet")
    if n_coeffs:
        wrapper = _RecurrentWithCoeffs(model).eval()
    elif n_inputs:
        wrapper = (_TimedRecurrentWithInputs if model.uses_time else _RecurrentWithInputs)(model).eval()
    else:
        wrapper = (_Recurrent if kind == "recurrent" else _Window)(model).eval()
    gen = torch.Generator().manual_seed(0)
    u0, y, c = _example_inputs(model, kind, meta, 2, None, gen)
    y = y[:, 0] if kind == "recurrent" else y
    m = y.shape[-1] - n_inputs
    args = (u0, y[..., :m]) + ((torch.zeros(2),) if model.uses_time else ()) + ((y[..., m:],) if n_inputs else ()) + \
        ((c[:, 0].contiguous(),) if n_coeffs else ())
    inputs, outputs = (list(names) for names in contract_io(kind, time_varying=model.uses_time, n_inputs=n_inputs,
                                                              n_coeffs=n_coeffs))
    batch = torch.export.Dim("batch", min=1)
    dynamic = {name: {0: batch} for name in inputs}  # the wrappers' argument names are the contract's
    tmp = out.with_suffix(".tmp.onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(wrapper, args, input_names=inputs, output_names=outputs, dynamic_shapes=dynamic,
                                    opset_version=opset, dynamo=True, verbose=False)
    proto = program.model_proto
    flushed = flush_tiny_weights(proto)  # before the checks: parity is measured on the file as shipped
    for key, value in {**_metadata(model, meta, run), "flushed_weights": str(flushed)}.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, tmp)
    onnx.checker.check_model(str(tmp), full_check=True)
    read_model(str(tmp))  # the runtime's own loader accepts it
    rows = parity(model, kind, meta, tmp, data)
    entry = proto.metadata_props.add()  # the graph is the one just checked; only the record grows
    entry.key, entry.value = "parity_rel_l2", repr(max(r["rel_l2"] for r in rows))
    onnx.save(proto, tmp)
    os.replace(tmp, out)
    return out, rows


def format_rows(rows) -> str:
    lines = ["| batch | compared | max abs diff | max rel diff | rel. L2 |", "|---|---|---|---|---|"]
    lines += [f"| {r['batch']} | {r['what']} | {r['max_abs']:.2e} | {r['max_rel']:.2e} | {r['rel_l2']:.2e} |" for r in rows]
    return "\n".join(lines)
