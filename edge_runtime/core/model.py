"""Loading an observer model for the runtime: onnxruntime only (no torch, no onnx package).

`read_model(name_or_path)` resolves a shipped name (`<benchmark>-<kind>`, from
`edge_runtime/models/`) or a path, reads the contract's metadata and checks the graph's
inputs and outputs against it.  Anything that does not fit raises `ModelError` with a
message that names what is wrong.  `ModelInfo` is the contract's description only: it holds
no session (the runner that runs a model opens its own, with its own thread settings).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MODEL_FORMAT = "edge-observer-model/1"
MODELS_DIR = Path(__file__).parents[1] / "models"  # edge_runtime/models
REQUIRED_KEYS = ("edge_observer.format", "benchmark", "kind", "variant", "nx", "x", "h", "window", "state_names",
                 "measurement_names", "initial_estimate", "time_varying", "test_rel_l2", "versions")
KINDS = ("feedforward", "recurrent", "lstm")


class ModelError(ValueError):
    """A model file the runtime cannot use; one-line message."""


@dataclass
class ModelInfo:
    path: Path
    meta: dict  # raw metadata_props (strings)
    benchmark: str
    kind: str
    nx: int
    x: np.ndarray
    h: float
    window: int | None
    state_names: list[str]
    measurement_names: list[str]
    time_varying: bool
    test_rel_l2: float
    inputs: dict  # name -> shape
    outputs: dict
    input_names: list[str] = field(default_factory=list)  # boundary inputs (closed-loop models); [] for none
    control_gain: np.ndarray | None = None  # [nx]: U = gain . estimate (the state feedback), closed-loop models
    # coefficient-conditioned models (rd-var, issue 22): the plant's functional coefficients fed as
    # `coeffs` [B, nx, P], and the range of values each had in training ({name: [low, high]})
    coeff_names: list[str] = field(default_factory=list)
    coeff_range: dict = field(default_factory=dict)
    # the file's bytes as read once at load (issue 34): every session of this model is opened from
    # them, so what runs is what `sha256` names, whatever happens to the file afterwards
    model_bytes: bytes = field(default=b"", repr=False, compare=False)
    sha256: str = ""

    @property
    def frame_width(self) -> int:
        """Values in a measurement frame: the measurements, then the inputs applied (issue 21)."""
        return len(self.measurement_names) + len(self.input_names)

    @property
    def sensor(self) -> dict | None:
        """A noise-trained model's sensor (issue 39): the spec its training data came through
        (`spec`, sim.sensors), what it resolved to (`sigma`, ...) and the `label` it learned
        (truth or pde); None for a model trained on clean measurements."""
        text = self.meta.get("sensor")
        if not text:
            return None
        try:
            return json.loads(text)
        except ValueError:
            raise ModelError(f"{self.path}: metadata `sensor` is not JSON") from None

    @property
    def states(self) -> int:
        return len(self.state_names)

    @property
    def measurements(self) -> int:
        return len(self.measurement_names)

    @property
    def horizon_frames(self) -> int:
        """Frames of the training streams (the benchmark's horizon): inside it the model saw
        data; the one answer for code that must stay inside it (benchmarks restart there)."""
        try:
            return int(self.meta["horizon_frames"])
        except (KeyError, ValueError):
            raise ModelError(f"{self.path}: metadata lacks horizon_frames") from None

    def identity(self) -> dict:
        """What a consumer checks before it trusts the estimates: which model, which plant
        family, which layout.  `sha256` is the model file's digest."""
        return {"name": self.path.stem, "sha256": self.sha256,
                "benchmark": self.benchmark, "kind": self.kind, "variant": self.meta["variant"], "nx": self.nx,
                "h": self.h, "state_names": self.state_names, "measurement_names": self.measurement_names,
                "input_names": self.input_names, "coeff_names": self.coeff_names, "train_data_sha256": self.meta.get("train_data_sha256", "")}

    def initial_estimate(self) -> np.ndarray:
        """[nx, S] float32 from the `initial_estimate` metadata ("zeros" or a JSON state)."""
        spec = self.meta["initial_estimate"]
        if spec == "zeros":
            return np.zeros((self.nx, self.states), dtype=np.float32)
        arr = np.asarray(json.loads(spec), dtype=np.float32)
        return arr.reshape(self.nx, self.states)


def shipped_models() -> list[Path]:
    return sorted(MODELS_DIR.glob("*.onnx"))


def resolve(name_or_path: str, folder: Path = MODELS_DIR, what: str = "model") -> Path:
    """A path as given, or the shipped `<name>.onnx` in `folder` (the observers', or
    `models/gains` for the gains models)."""
    p = Path(name_or_path)
    if p.suffix == ".onnx" or p.exists():
        if not p.is_file():
            raise ModelError(f"{name_or_path}: no such {what} file")
        return p
    shipped = folder / f"{name_or_path}.onnx"
    if shipped.is_file():
        return shipped
    names = ", ".join(m.stem for m in sorted(folder.glob("*.onnx"))) or "none shipped"
    raise ModelError(f"{name_or_path}: neither a file nor a shipped {what} ({names})")


def contract_io(kind: str, nx: int | None = None, s: int | None = None, m: int | None = None, window=None,
                time_varying: bool = False, n_inputs: int = 0, n_coeffs: int = 0) -> tuple[dict, dict]:
    """The ONNX contract, its one definition: input and output names with their shapes
    (None: any size; the batch axis always).  A closed-loop model (recurrent) also takes the
    boundary inputs applied since the last frame, `u` [B, n_inputs], after `t`; a
    coefficient-conditioned one (recurrent) the plant's coefficients `coeffs` [B, nx, n_coeffs]."""
    if kind == "recurrent":
        inputs = {"u_hat": [None, nx, s], "y": [None, m]}
        outputs = {"u_hat_next": [None, nx, s]}
    else:
        inputs = {"u_hat0": [None, nx, s], "y": [None, window, m]}
        outputs = {"u_hat": [None, window, nx, s]}
    if time_varying:
        inputs["t"] = [None]
    if n_inputs:
        if kind != "recurrent":
            raise ModelError(f"a {kind} model cannot take inputs (closed-loop models are recurrent)")
        inputs["u"] = [None, n_inputs]
    if n_coeffs:
        if kind != "recurrent":
            raise ModelError(f"a {kind} model cannot take coefficients (conditioned models are recurrent)")
        inputs["coeffs"] = [None, nx, n_coeffs]
    return inputs, outputs


def _shape(node_arg) -> list:
    return [d if isinstance(d, int) else None for d in node_arg.shape]


def make_session(source, threads: int = 1):
    """An onnxruntime CPU session with `threads` intra-op threads (one inter-op).  `source`: a
    ModelInfo (opened from the bytes read at load: the weights its sha256 names), bytes or a path."""
    import onnxruntime as ort  # only where a session is made: reading a model's metadata needs onnx alone

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    if isinstance(source, ModelInfo):
        source = source.model_bytes or source.path
    model = source if isinstance(source, bytes) else str(source)
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def read_model(name_or_path: str) -> ModelInfo:
    """The model's contract, checked (from a session opened to read it, then let go)."""
    path = resolve(name_or_path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ModelError(f"{path}: cannot read it ({e.strerror})") from None
    try:
        # from the bytes, not the path: a model whose weights live in external data files beside
        # it cannot load this way, and is refused: its identity would not name every weight
        session = make_session(data)
    except Exception as e:  # noqa: BLE001 - onnxruntime raises several types for a bad file
        why = str(e).splitlines()[0][:160]
        if "external" in why.lower() or "model_path must not be empty" in why:
            raise ModelError(f"{path}: its weights are in external data files; the runtime serves self-contained "
                             f"models only (its sha256 must name every weight)") from None
        raise ModelError(f"{path}: not a loadable ONNX model ({why})") from None
    meta = dict(session.get_modelmeta().custom_metadata_map)
    if meta.get("kind") == "gains":
        raise ModelError(f"{path}: a gains model (kind gains), not an observer: --backend neural-gains --gains takes it")
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ModelError(f"{path}: metadata lacks {', '.join(missing)}")
    if meta["edge_observer.format"] != MODEL_FORMAT:
        raise ModelError(f"{path}: edge_observer.format is {meta['edge_observer.format']!r}, expected {MODEL_FORMAT!r}")
    try:
        kind = meta["kind"]
        if kind not in KINDS:
            raise ValueError(f"kind {kind!r}")
        nx = int(meta["nx"])
        x = np.asarray(json.loads(meta["x"]), dtype=np.float64)
        states, measurements = json.loads(meta["state_names"]), json.loads(meta["measurement_names"])
        window = None if meta["window"] in ("", "null", "none") else int(meta["window"])
        time_varying = meta["time_varying"] == "true"
        h, test_err = float(meta["h"]), float(meta["test_rel_l2"])
        input_names = json.loads(meta.get("input_names") or "[]")
        gain = np.asarray(json.loads(meta["control_gain"]), np.float32) if meta.get("control_gain") else None
        if not isinstance(input_names, list) or (gain is not None and gain.shape != (nx,)):
            raise ValueError("input_names must be a list and control_gain nx values")
        coeff_names = json.loads(meta.get("coeff_names") or "[]")
        coeff_range = json.loads(meta.get("coeff_range") or "{}")
        if not isinstance(coeff_names, list) or sorted(coeff_range) != sorted(coeff_names) or any(
                len(v) != 2 or not float(v[0]) <= float(v[1]) for v in coeff_range.values()):
            raise ValueError("coeff_names must be a list and coeff_range a [low, high] for each")
    except (ValueError, TypeError, json.JSONDecodeError) as e:
        raise ModelError(f"{path}: malformed metadata ({e})") from None
    if x.shape != (nx,):
        raise ModelError(f"{path}: metadata x has {x.size} nodes, nx says {nx}")
    if kind != "recurrent" and window is None:
        raise ModelError(f"{path}: a {kind} model needs a window in its metadata")
    got_in = {i.name: _shape(i) for i in session.get_inputs()}
    got_out = {o.name: _shape(o) for o in session.get_outputs()}
    want_in, want_out = contract_io(kind, nx, len(states), len(measurements), window, time_varying, len(input_names),
                                    len(coeff_names))
    for label, got, want in (("input", got_in, want_in), ("output", got_out, want_out)):
        if set(got) != set(want):
            raise ModelError(f"{path}: {label}s are {sorted(got)}, the {kind} contract wants {sorted(want)}")
        for name, shape in want.items():
            if len(got[name]) != len(shape) or any(w is not None and g != w for g, w in zip(got[name], shape)):
                raise ModelError(f"{path}: {label} {name} has shape {got[name]}, the contract wants {shape}")
    return ModelInfo(path, meta, meta["benchmark"], kind, nx, x, h, window, states, measurements, time_varying,
                     test_err, got_in, got_out, input_names, gain, coeff_names,
                     {k: [float(v[0]), float(v[1])] for k, v in coeff_range.items()}, data,
                     hashlib.sha256(data).hexdigest())
