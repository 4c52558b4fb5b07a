"""Dataset files, format "edge-observer-dataset/1" (layout in docs/training.md, "Dataset files").

One module writes and reads them.  The reader validates keys, dtypes, shapes, the
format tag and the time grid, and raises `DatasetError` with a one-line reason on
anything else.  Files are written with fixed zip time stamps, so the same data gives
the same bytes (and the same hash).
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass, field, replace

import numpy as np

FORMAT = "edge-observer-dataset/1"
# meta "truth" of a dataset labelled from a recording without the plant's state (observer-sim
# label): its `u` is NaN where no truth was recorded, the only non-finite values a file may hold
TRUTH_ABSENT = "absent (NaN) for some instances"
_FIXED_TIME = (1980, 1, 1, 0, 0, 0)


class DatasetError(ValueError):
    """A file that is not a valid dataset; the message says why, on one line."""


@dataclass
class Dataset:
    x: np.ndarray  # [nx] float64
    t: np.ndarray  # [K+1] float64
    u: np.ndarray  # [N, K+1, nx, S] float32
    u_hat: np.ndarray  # [N, K+1, nx, S] float32
    y: np.ndarray  # [N, K+1, M] float32
    meta: dict
    params: dict[str, np.ndarray] = field(default_factory=dict)  # per-instance, [N] each
    # [N, K+1, P] float32: the boundary inputs held over the interval before each frame (frame 0:
    # 0), named by meta "input_names"; None for the open-loop datasets (U = 0)
    inputs: np.ndarray | None = None
    # [N, nx, P] (or [N, K+1, nx, P] when they drift) float64: functional coefficients per instance
    # (rd-var's lam(x) on the grid), named by meta "coeff_names"; None for the other benchmarks
    coeffs: np.ndarray | None = None
    # [N] float64: each instance's start time, its frame k at t_start + t[k] (a window of a long
    # closed loop, of a time-varying observer); None: every instance starts at 0
    t_start: np.ndarray | None = None

    @property
    def benchmark(self) -> str:
        return self.meta["benchmark"]

    @property
    def n(self) -> int:
        return self.u.shape[0]

    @property
    def h(self) -> float:
        return float(self.meta["h"])

    def head(self, n: int) -> "Dataset":
        """The first n instances: every per-instance array cut, the rest shared."""
        def cut(a):
            return None if a is None else a[:n]
        return replace(self, u=self.u[:n], u_hat=self.u_hat[:n], y=self.y[:n],
                       params={k: v[:n] for k, v in self.params.items()}, inputs=cut(self.inputs),
                       coeffs=cut(self.coeffs), t_start=cut(self.t_start))

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"x": self.x, "t": self.t, "u": self.u, "u_hat": self.u_hat, "y": self.y,
               "meta": np.array(json.dumps(self.meta, sort_keys=True))}
        out.update({f"param_{k}": np.asarray(v, dtype=np.float64) for k, v in self.params.items()})
        if self.inputs is not None:
            out["inputs"] = self.inputs
        if self.coeffs is not None:
            out["coeffs"] = self.coeffs
        if self.t_start is not None:
            out["t_start"] = self.t_start
        return out


def save(ds: Dataset, path) -> None:
    validate(ds, str(path))
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, arr in ds.arrays().items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{key}.npy", date_time=_FIXED_TIME), buf.getvalue())


def concatenate(parts: list[tuple[str, Dataset]]) -> Dataset:
    """One dataset of the instances of `parts` ([(name, dataset)], in order): the same
    benchmark, variant, grid, time grid and per-instance parameters; meta is the first's, with
    `n` and `merged` (each part's name and instance count).  A fine-tune mixes labelled field
    data with the synthetic set this way (`observer-sim merge`)."""
    if not parts:
        raise DatasetError("nothing to merge")
    name0, first = parts[0]
    for name, ds in parts[1:]:
        for what, a, b in (("benchmark", ds.benchmark, first.benchmark), ("variant", ds.meta["variant"], first.meta["variant"]),
                           ("h", ds.h, first.h), ("param keys", sorted(ds.params), sorted(first.params))):
            if a != b:
                raise DatasetError(f"{name}: {what} {a} does not match {name0}'s {b}")
        if ds.x.shape != first.x.shape or not np.array_equal(ds.x, first.x) or ds.t.shape != first.t.shape:
            raise DatasetError(f"{name}: grid ({len(ds.x)} nodes, {len(ds.t)} frames) does not match {name0}'s "
                               f"({len(first.x)} nodes, {len(first.t)} frames)")
    if len({np.shape(ds.coeffs)[1:] for _, ds in parts}) > 1:
        raise DatasetError(f"{name0}: the files' coefficients differ in shape ({[np.shape(ds.coeffs) for _, ds in parts]})")
    if len({tuple(ds.meta.get("input_names") or ()) for _, ds in parts}) > 1:
        raise DatasetError(f"{name0}: the files' inputs differ ({[ds.meta.get('input_names') for _, ds in parts]})")
    cat = [np.concatenate([getattr(ds, key) for _, ds in parts]) for key in ("u", "u_hat", "y")]
    inputs = None if first.inputs is None else np.concatenate([ds.inputs for _, ds in parts])
    meta = dict(first.meta, n=sum(ds.n for _, ds in parts), source="merge",
                merged=[{"name": name, "n": ds.n} for name, ds in parts])
    if any(ds.meta.get("truth") == TRUTH_ABSENT for _, ds in parts):
        meta["truth"] = TRUTH_ABSENT
    params = {k: np.concatenate([ds.params[k] for _, ds in parts]) for k in first.params}
    coeffs = None if first.coeffs is None else np.concatenate([ds.coeffs for _, ds in parts])
    t_start = None if all(ds.t_start is None for _, ds in parts) else \
        np.concatenate([np.zeros(ds.n) if ds.t_start is None else ds.t_start for _, ds in parts])
    out = Dataset(first.x, first.t, *cat, meta, params, inputs, coeffs, t_start)
    validate(out, "merged dataset")
    return out


def file_hash(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load(path) -> Dataset:
    name = str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DatasetError(f"{name}: no such file") from None
    except IsADirectoryError:
        raise DatasetError(f"{name}: is a directory, not a dataset file") from None
    except (zipfile.BadZipFile, ValueError, EOFError, OSError) as e:
        raise DatasetError(f"{name}: not a readable .npz dataset ({type(e).__name__}: {e})".splitlines()[0]) from None
    if not isinstance(data, dict):
        raise DatasetError(f"{name}: a single .npy array, not an .npz dataset")
    missing = [k for k in ("x", "t", "u", "u_hat", "y", "meta") if k not in data]
    if missing:
        raise DatasetError(f"{name}: missing key(s) {', '.join(missing)}")
    meta_arr = data["meta"]
    if meta_arr.shape != () or meta_arr.dtype.kind != "U":
        raise DatasetError(f"{name}: 'meta' must be a 0-d string, got dtype {meta_arr.dtype} shape {meta_arr.shape}")
    try:
        meta = json.loads(str(meta_arr))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{name}: 'meta' is not JSON ({e})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{name}: 'meta' must be a JSON object")
    params = {k[len("param_"):]: v for k, v in data.items() if k.startswith("param_")}
    ds = Dataset(data["x"], data["t"], data["u"], data["u_hat"], data["y"], meta, params, data.get("inputs"),
                 data.get("coeffs"), data.get("t_start"))
    validate(ds, name)
    return ds


def validate(ds: Dataset, name: str = "dataset") -> None:
    meta = ds.meta
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{name}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    bench = meta.get("benchmark")
    from sim import BENCHMARKS

    if bench not in BENCHMARKS:
        raise DatasetError(f"{name}: unknown benchmark {bench!r}")
    for key in ("h", "state_names", "measurement_names", "variant"):
        if key not in meta:
            raise DatasetError(f"{name}: meta lacks {key!r}")
    states, measurements = BENCHMARKS[bench].state_names, BENCHMARKS[bench].measurement_names
    if tuple(meta["state_names"]) != states or tuple(meta["measurement_names"]) != measurements:
        raise DatasetError(f"{name}: state/measurement names {meta['state_names']}/{meta['measurement_names']} "
                           f"do not match benchmark {bench}")
    expect = {"x": np.float64, "t": np.float64, "u": np.float32, "u_hat": np.float32, "y": np.float32}
    for key, dtype in expect.items():
        arr = getattr(ds, key)
        if not isinstance(arr, np.ndarray) or arr.dtype != dtype:
            raise DatasetError(f"{name}: '{key}' must be {np.dtype(dtype).name}, got {getattr(arr, 'dtype', type(arr))}")
    if ds.x.ndim != 1 or ds.t.ndim != 1 or ds.u.ndim != 4 or ds.y.ndim != 3:
        raise DatasetError(f"{name}: wrong ranks: x {ds.x.shape}, t {ds.t.shape}, u {ds.u.shape}, y {ds.y.shape}")
    n, k1, nx, s = ds.u.shape
    want_u = (n, len(ds.t), len(ds.x), len(states))
    if ds.u.shape != want_u:
        raise DatasetError(f"{name}: 'u' has shape {ds.u.shape}, expected {want_u} from t, x and the state names")
    if ds.u_hat.shape != ds.u.shape:
        raise DatasetError(f"{name}: 'u_hat' has shape {ds.u_hat.shape}, 'u' has {ds.u.shape}")
    if ds.y.shape != (n, k1, len(measurements)):
        raise DatasetError(f"{name}: 'y' has shape {ds.y.shape}, expected {(n, k1, len(measurements))}")
    if n == 0 or k1 < 2:
        raise DatasetError(f"{name}: empty dataset ({n} instances, {k1} frames)")
    h = float(meta["h"])
    if ds.t[0] != 0 or not np.allclose(np.diff(ds.t), h, rtol=1e-9, atol=0):
        raise DatasetError(f"{name}: frame times must start at 0 with spacing h = {h}")
    for key, v in ds.params.items():
        if np.shape(v) != (n,):
            raise DatasetError(f"{name}: 'param_{key}' has shape {np.shape(v)}, expected ({n},)")
    names = meta.get("input_names")
    if (ds.inputs is None) != (names is None):
        raise DatasetError(f"{name}: 'inputs' and meta 'input_names' come together (one is missing)")
    if ds.inputs is not None:
        if not isinstance(ds.inputs, np.ndarray) or ds.inputs.dtype != np.float32:
            raise DatasetError(f"{name}: 'inputs' must be float32, got {getattr(ds.inputs, 'dtype', type(ds.inputs))}")
        if ds.inputs.shape != (n, k1, len(names)):
            raise DatasetError(f"{name}: 'inputs' has shape {ds.inputs.shape}, expected {(n, k1, len(names))}")
        if not np.all(np.isfinite(ds.inputs)):
            raise DatasetError(f"{name}: 'inputs' contains NaN or Inf")
    _validate_coeffs(ds, name, n, k1, nx)
    if ds.t_start is not None:
        ts = ds.t_start
        if not isinstance(ts, np.ndarray) or ts.dtype != np.float64 or ts.shape != (n,):
            raise DatasetError(f"{name}: 't_start' must be float64 of shape ({n},), got "
                               f"{getattr(ts, 'dtype', type(ts))} {np.shape(ts)}")
        if not np.all(np.isfinite(ts)) or np.any(ts < 0):
            raise DatasetError(f"{name}: 't_start' must be finite and >= 0")
    for key in ("u", "u_hat", "y") if meta.get("truth") != TRUTH_ABSENT else ("u_hat", "y"):
        a = getattr(ds, key)
        if key == "y" and (meta.get("sensor") or {}).get("lost_frames"):  # a sensor's lost frames: NaN, whole
            lost = np.isnan(a).all(axis=-1)
            if int(lost.sum()) != meta["sensor"]["lost_frames"] or lost[:, 0].any():
                raise DatasetError(f"{name}: 'y' has {int(lost.sum())} lost frames (NaN), its sensor says "
                                   f"{meta['sensor']['lost_frames']} (frame 0 is never lost)")
            a = a[~lost]
        if not np.all(np.isfinite(a)):
            raise DatasetError(f"{name}: '{key}' contains NaN or Inf")


def _validate_coeffs(ds: Dataset, name: str, n: int, k1: int, nx: int) -> None:
    names = ds.meta.get("coeff_names")
    if (ds.coeffs is None) != (names is None):
        raise DatasetError(f"{name}: 'coeffs' and meta 'coeff_names' come together (one is missing)")
    if ds.coeffs is None:
        return
    c = ds.coeffs
    if not isinstance(c, np.ndarray) or c.dtype != np.float64:
        raise DatasetError(f"{name}: 'coeffs' must be float64, got {getattr(c, 'dtype', type(c))}")
    if c.shape not in ((n, nx, len(names)), (n, k1, nx, len(names))):
        raise DatasetError(f"{name}: 'coeffs' has shape {c.shape}, expected {(n, nx, len(names))} or "
                           f"{(n, k1, nx, len(names))} (drifting)")
    if not np.all(np.isfinite(c)):
        raise DatasetError(f"{name}: 'coeffs' contains NaN or Inf")
