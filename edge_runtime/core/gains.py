"""The neural-gains contract (issue 22), its reader and its one runner: onnxruntime only.

A gains model maps a plant's functional coefficients to its backstepping observer's gains:

    coeffs [B, nx, P] (rd-var: P = 1, lam on the grid)  ->  p1 [B, nx], p10 [B]

Metadata: the observer models' format tag with kind "gains", the grid (`nx`, `x`), `eps`,
`coeff_names`, `coeff_range` ({name: [low, high]}: what the model was trained on) and its test
errors.  Gains models are shipped in `edge_runtime/models/gains/`, apart from the observers
(`shipped_models()` lists observers only).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge_runtime.core.model import MODEL_FORMAT, MODELS_DIR, ModelError, make_session, resolve

GAINS_DIR = MODELS_DIR / "gains"
KIND = "gains"
REQUIRED = ("edge_observer.format", "benchmark", "kind", "nx", "x", "eps", "coeff_names", "coeff_range")


def contract_io(nx: int | None = None, p: int | None = None) -> tuple[dict, dict]:
    """The gains contract's inputs and outputs with their shapes (None: any size)."""
    return {"coeffs": [None, nx, p]}, {"p1": [None, nx], "p10": [None]}


@dataclass
class GainsInfo:
    path: Path
    meta: dict
    benchmark: str
    nx: int
    x: np.ndarray
    eps: float
    coeff_names: list[str]
    coeff_range: dict  # name -> [low, high]


def read_gains(name_or_path: str) -> GainsInfo:
    path = resolve(name_or_path, GAINS_DIR, "gains model")
    try:
        session = make_session(path)
    except Exception as e:  # noqa: BLE001 - onnxruntime raises several types for a bad file
        raise ModelError(f"{path}: not a loadable ONNX model ({str(e).splitlines()[0][:160]})") from None
    meta = dict(session.get_modelmeta().custom_metadata_map)
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise ModelError(f"{path}: not a gains model (metadata lacks {', '.join(missing)})")
    if meta["edge_observer.format"] != MODEL_FORMAT or meta["kind"] != KIND:
        raise ModelError(f"{path}: format {meta['edge_observer.format']!r} kind {meta['kind']!r}, expected "
                         f"{MODEL_FORMAT!r} kind {KIND!r}")
    try:
        nx, eps = int(meta["nx"]), float(meta["eps"])
        x = np.asarray(json.loads(meta["x"]), np.float64)
        names, ranges = json.loads(meta["coeff_names"]), json.loads(meta["coeff_range"])
        if x.shape != (nx,) or not names or sorted(ranges) != sorted(names):
            raise ValueError("x, coeff_names or coeff_range do not fit")
        ranges = {k: [float(v[0]), float(v[1])] for k, v in ranges.items()}
    except (ValueError, TypeError, KeyError, json.JSONDecodeError) as e:
        raise ModelError(f"{path}: malformed metadata ({e})") from None
    got_in = {i.name: len(i.shape) for i in session.get_inputs()}
    got_out = {o.name: len(o.shape) for o in session.get_outputs()}
    want_in, want_out = contract_io(nx, len(names))
    if got_in != {k: len(v) for k, v in want_in.items()} or got_out != {k: len(v) for k, v in want_out.items()}:
        raise ModelError(f"{path}: inputs {got_in} / outputs {got_out} do not fit the gains contract")
    return GainsInfo(path, meta, meta["benchmark"], nx, x, eps, names, ranges)


class GainsRunner:
    """`predict(coeffs [B, nx, P]) -> (p1 [B, nx], p10 [B])` in float64, one session."""

    def __init__(self, info: GainsInfo, threads: int = 1):
        self.info = info
        self.session = make_session(info.path, threads)

    def predict(self, coeffs) -> tuple[np.ndarray, np.ndarray]:
        c = np.ascontiguousarray(np.asarray(coeffs, np.float32))
        if c.ndim == 2:
            c = c[None]
        p1, p10 = self.session.run(["p1", "p10"], {"coeffs": c})
        return p1.astype(np.float64), p10.astype(np.float64)
