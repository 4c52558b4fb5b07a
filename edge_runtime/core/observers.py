"""Per-plant observers for the runtime, one small class each, all with the same face:
    push(y) -> list of estimates [nx, S] for the next frames (possibly none yet)
    reset(u_hat0=None)      start again from u_hat0 (default: the model's initial estimate)

`RecurrentOnnx` advances one frame per measurement; `WindowOnnx` collects W measurements,
runs the feed-forward model from the estimate at the window's start and releases `hop`
frames; `Classical` runs `sim`'s streaming PDE observer; `NeuralGains` runs it with gains
from a gains model.  Time-varying models get the time of their input frame since the plant's
start (or its last reset).

Parameter-varying plants (rd-var, issue 22): `set_coeffs(values [nx, P])` gives a plant its
coefficients; it takes effect at the next frame and keeps the estimate.  The conditioned model
takes them as an input; `Classical` re-solves the kernel (sim) and rebuilds its propagator;
`NeuralGains` predicts the gains and rebuilds it.  Each returns what the update cost, in ms
(`solve_ms` / `predict_ms`, `build_ms`).  Until a plant's first coefficients arrive its
observer `needs_coeffs`.
"""
from __future__ import annotations

import functools
import time

import numpy as np

from edge_runtime.core.channel import Bounds
from edge_runtime.core.model import ModelInfo
from edge_runtime.core.runner import OnnxRunner
from sim import BENCHMARKS, make_benchmark
from sim.base import VALUE_LIMIT
from sim.simulate import StreamingObserver


class _Base:
    def __init__(self, info: ModelInfo):
        self.info = info
        self.frame = 0  # index of the newest estimate released
        self.state = info.initial_estimate()
        self.from_stream = True  # the initial estimate is still to be taken from the stream's first frame
        self.coeffs: np.ndarray | None = None  # [nx, P]: the plant's coefficients (conditioned plants)

    @property
    def needs_coeffs(self) -> bool:
        """A plant of a coefficient-conditioned model whose coefficients have not arrived."""
        return bool(self.info.coeff_names) and self.coeffs is None

    def set_coeffs(self, values: np.ndarray) -> dict:
        """The plant's coefficients from the next frame on; what the update cost (ms)."""
        self.coeffs = self._coeff_array(values)
        return {}

    def _coeff_array(self, values) -> np.ndarray:
        return np.asarray(values, np.float32).reshape(self.info.nx, len(self.info.coeff_names)).copy()

    def reset(self, u_hat0: np.ndarray | None = None) -> None:
        state = self.info.initial_estimate() if u_hat0 is None else np.asarray(u_hat0, dtype=np.float32)
        if state.shape != (self.info.nx, self.info.states):
            raise ValueError(f"reset state has shape {state.shape}, the model wants {(self.info.nx, self.info.states)}")
        self.state, self.frame = state.copy(), 0
        self.from_stream = u_hat0 is None

    def _start(self, y, observer=None) -> None:
        """Before the first frame after a (re)start without a given state: the initial estimate
        of this plant, which may depend on its stream (arz: the equilibrium at its rho*, as the
        training data start; the metadata's default is one rho* for every plant) or on its
        coefficients (arz-var: the equilibrium of its own rho*, v*).  `observer`: the stream's
        sim observer where the caller has built it already."""
        if self.from_stream:
            self.from_stream = False
            self.state = stream_initial_estimate(self.info, y, observer, self.coeffs)

    @classmethod
    def push_batch(cls, observers: list, ys: list) -> list:
        """`push` for several instances of this class (the default: one by one).  An entry is
        the plant's released estimates, or the exception its own step raised."""
        return [_captured(o.push, y) for o, y in zip(observers, ys)]

    def resync(self, state: np.ndarray) -> None:
        """Continue from `state` (run-time assurance: the classical estimate), keeping the
        clock: the next estimate follows the frame `state` belongs to."""
        self.state = np.asarray(state, dtype=np.float32).reshape(self.info.nx, self.info.states).copy()


def anchor_problem(info: ModelInfo, backend: str = "onnx") -> str | None:
    """Why a plant of this model cannot be anchored at its equilibrium, or None."""
    if backend != "onnx" or info.kind != "recurrent" or info.time_varying or not info.coeff_names:
        return (f"anchors a time-invariant recurrent model conditioned on its plant's coefficients (arz-var) on the "
                f"onnx backend, not {info.path.name} on {backend}")
    return None


class RecurrentOnnx(_Base):
    """`anchored`: every step is G(u, y, c) + (u* - G(u*, y*, c)), u* the plant's equilibrium for
    its coefficients (the benchmark's initial estimate: arz-var's (rho*, v*)) and y* what its
    sensors read there, so the equilibrium is a fixed point, as it is of the PDE observer.  A
    loop drives its plant there, where the model's own bias (about 1e-3 of arz-var's field)
    would be all the feedback sees.  The offset is the coefficients' (computed when they
    arrive, one call): nothing is added per frame but a sum."""

    def __init__(self, info: ModelInfo, runner: OnnxRunner, anchored: bool = False):
        super().__init__(info)
        self.runner, self.anchored = runner, anchored
        self.offset: np.ndarray | None = None  # [nx, S]: u* - G(u*, y*, c) of the coefficients in force

    def set_coeffs(self, values: np.ndarray) -> dict:
        out = super().set_coeffs(values)
        if self.anchored:
            t0 = time.perf_counter()
            bench = make_benchmark(self.info.benchmark, self.info.meta["variant"], **coeff_kwargs(self.info, self.coeffs))
            eq = bench.default_initial_estimate(1).astype(np.float32)
            y_eq = bench.predicted_measurement(bench.from_frame(eq.astype(np.float64))).astype(np.float32)
            self.offset = (eq - self.runner.step(eq, y_eq, 0.0, self.coeffs[None]))[0]
            out["anchor_ms"] = (time.perf_counter() - t0) * 1e3
        return out

    def _anchor(self, state: np.ndarray) -> np.ndarray:
        return state if self.offset is None else state + self.offset

    def push(self, y: np.ndarray) -> list[np.ndarray]:
        self._start(y)
        self.state = self._anchor(self.runner.step(self.state[None], np.asarray(y)[None], self.frame * self.info.h,
                                                   None if self.coeffs is None else self.coeffs[None])[0])
        self.frame += 1
        return [self.state]

    @classmethod
    def push_batch(cls, observers: list, ys: list) -> list[list[np.ndarray]]:
        """Plants that share a runner step in one call of the model's batch axis."""
        by_runner: dict = {}
        for i, o in enumerate(observers):
            by_runner.setdefault(id(o.runner), []).append(i)
        out: list = [None] * len(observers)
        for i, (o, y) in enumerate(zip(observers, ys)):
            out[i] = _captured(o._start, y)  # None, or this plant's exception: it sits the batch out
        for idx in by_runner.values():
            idx = [i for i in idx if out[i] is None]
            if not idx:
                continue
            group = [observers[i] for i in idx]
            runner, info = group[0].runner, group[0].info
            coeffs = _stacked([o.coeffs for o in group]) if info.coeff_names else None
            t = np.array([o.frame * info.h for o in group]) if info.time_varying else None
            states = runner.step(_stacked([o.state for o in group]), _stacked([ys[i] for i in idx]), t, coeffs)
            for i, o, state in zip(idx, group, states):
                o.state, o.frame = o._anchor(state), o.frame + 1
                out[i] = [o.state]
        return out


class WindowOnnx(_Base):
    def __init__(self, info: ModelInfo, runner: OnnxRunner, hop: int | None = None):
        super().__init__(info)
        self.runner = runner
        self.hop = hop or info.window
        if not 1 <= self.hop <= info.window:
            raise ValueError(f"--hop must be in 1..{info.window} for this model, got {self.hop}")
        self.pending: list[np.ndarray] = []

    def reset(self, u_hat0=None) -> None:
        super().reset(u_hat0)
        self.pending = []

    def push(self, y: np.ndarray) -> list[np.ndarray]:
        self._start(y)
        self.pending.append(np.asarray(y, dtype=np.float32))
        if len(self.pending) < self.info.window:
            return []
        out = self.runner.window(self.state[None], np.stack(self.pending)[None], self.frame * self.info.h)[0]  # [W, nx, S]
        released = [out[i] for i in range(self.hop)]
        self.state = out[self.hop - 1]
        self.pending = self.pending[self.hop:]
        self.frame += self.hop
        return released


@functools.lru_cache(maxsize=None)
def _shared_benchmark(name: str, variant: str):
    """One benchmark object (and its propagator caches) for every plant of a model."""

    return make_benchmark(name, variant)


def value_bounds(info: ModelInfo):
    """The plausible states and measurements of the model's benchmark (sim's bounds; sim's
    generic limit for a benchmark this install does not have)."""

    try:
        bench = _shared_benchmark(info.benchmark, info.meta["variant"])
        (s_lo, s_hi), (m_lo, m_hi) = bench.state_bounds(), bench.measurement_bounds()
    except Exception:  # noqa: BLE001 - a model of a benchmark this install does not have
        s_lo, s_hi = np.full(info.states, -VALUE_LIMIT), np.full(info.states, VALUE_LIMIT)
        m_lo, m_hi = np.full(info.measurements, -VALUE_LIMIT), np.full(info.measurements, VALUE_LIMIT)
    p = len(info.input_names)  # a closed-loop frame's inputs: sim's generic limit
    m_lo, m_hi = np.concatenate([m_lo, np.full(p, -VALUE_LIMIT)]), np.concatenate([m_hi, np.full(p, VALUE_LIMIT)])
    return Bounds(*(np.asarray(a, np.float64) for a in (s_lo, s_hi, m_lo, m_hi)))


def benchmark_problem(info: ModelInfo) -> str | None:
    """Why the classical observer of this model cannot run here (its benchmark is not
    installed, or does not build), or None."""
    try:
        _shared_benchmark(info.benchmark, info.meta["variant"])
    except Exception as e:  # noqa: BLE001
        return f"the model's benchmark {info.benchmark!r} (variant {info.meta['variant']!r}) is not usable here: " \
               f"{str(e).splitlines()[0][:160] if str(e) else type(e).__name__}"
    return None


def coeff_kwargs(info: ModelInfo, coeffs: np.ndarray) -> dict:
    """A plant's coefficients [nx, P] as sim's keywords for one instance: {name: field [1, nx]}."""
    c = np.asarray(coeffs, dtype=np.float64).reshape(info.nx, len(info.coeff_names))
    return {name: c[None, :, i] for i, name in enumerate(info.coeff_names)}


def stream_initial_estimate(info: ModelInfo, y, observer=None, coeffs=None) -> np.ndarray:
    """The model's initial estimate for a plant whose first measurement is y: the benchmark's
    own default for the stream's observer (`sim`'s observer_for; pass it when already built;
    a parameter-varying plant's is its own benchmark, built from its `coeffs` [nx, P]), or the
    metadata's where the benchmark's observer depends on neither (or sim does not know the
    benchmark)."""
    try:
        bench = _shared_benchmark(info.benchmark, info.meta["variant"])
        own = observer is None and coeffs is not None and bool(info.coeff_names)
        if own:
            bench = observer = make_benchmark(info.benchmark, info.meta["variant"], **coeff_kwargs(info, coeffs))
    except Exception:  # noqa: BLE001 - a model of a benchmark this install does not have (or refuses these coefficients)
        return info.initial_estimate()
    try:
        if observer is None:
            with np.errstate(all="ignore"):
                observer = bench.observer_for(np.asarray(y, dtype=np.float64).reshape(1, -1))
        initial = observer.default_initial_estimate(1)[0]
    except (ValueError, ArithmeticError):  # a first frame the benchmark cannot read (arz: y_v = 0)
        return info.initial_estimate()
    if (observer is bench and not own) or not np.all(np.isfinite(initial)):
        return info.initial_estimate()
    return initial.astype(np.float32).reshape(info.nx, info.states)


class Classical(_Base):
    """The PDE observer itself (sim's streaming form), as a backend without a neural model."""

    def __init__(self, info: ModelInfo):
        super().__init__(info)
        # a parameter-varying plant gets its own benchmark with its first coefficients (set_coeffs)
        self.bench = None if info.coeff_names else _shared_benchmark(info.benchmark, info.meta["variant"])
        self._make = StreamingObserver
        self.reset()

    def set_coeffs(self, values: np.ndarray) -> dict:
        """New gains for the plant's new coefficients (`_gains`), then its propagator for the
        next step; the stream keeps its state, measurement and clock.  Coefficients sim refuses
        (ValueError: a kernel that does not converge, arz-var's field that varies along x)
        change nothing."""

        coeffs = self._coeff_array(values)
        kw = coeff_kwargs(self.info, coeffs)
        t0 = time.perf_counter()
        what, gains = self._gains(kw, coeffs)
        t1 = time.perf_counter()
        bench = make_benchmark(self.info.benchmark, self.info.meta["variant"],
                               **({} if gains is None else {"gains": gains}), **kw)
        bench.prepare(0 if self.stream is None else self.stream.n)  # the matrices of the next step
        self.coeffs, self.bench = coeffs, bench
        if self.stream is not None:
            self.stream.bench = self.bench  # the next frame steps with the new operators
        return {**({} if what is None else {what: (t1 - t0) * 1e3}), "build_ms": (time.perf_counter() - t1) * 1e3}

    def _gains(self, kw: dict, coeffs: np.ndarray):
        """(what the cost is called, (p1 [1, nx], p10 [1])): the kernel solve (sim); (None, None)
        where the gains are closed form in the coefficients (arz-var: the benchmark computes them)."""

        if not BENCHMARKS[self.info.benchmark].kernel_gains:  # decided by the class: nothing built twice
            return None, None
        (g,) = make_benchmark(self.info.benchmark, self.info.meta["variant"], **kw).gains()
        return "solve_ms", (g.p1[None], np.array([g.p10]))

    def reset(self, u_hat0=None) -> None:
        super().reset(u_hat0)
        self.stream = None  # built at the first frame: the observer may depend on the stream (arz's rho*)
        self.last_inputs = None  # the inputs of the last frame stepped (`predicted`)

    def _split(self, values) -> tuple[np.ndarray, np.ndarray | None]:
        """A frame's values -> (y [1, M], the inputs applied [1, P] or None)."""
        v = np.asarray(values, dtype=np.float64).reshape(1, -1)
        m = self.info.measurements
        return (v[:, :m], v[:, m:]) if self.info.input_names else (v, None)

    def _ensure_stream(self, y: np.ndarray) -> None:
        if self.stream is None:  # after every (re)start: its observer serves this stream's plant
            with np.errstate(all="ignore"):  # a hostile first frame fails below with sim's own message
                observer = self.bench.observer_for(y)
            self._start(y[0], observer)
            self.stream = self._make(observer, self.state[None].astype(np.float64))

    def predicted(self, values) -> np.ndarray | None:
        """A frame's values with the measurements replaced by what the sensors read on the
        current estimate: its own measurement at its frame, with the input it was stepped with
        (the new frame's input is not yet in the state: rd-pt's flux sees a Dirichlet input
        75x, and the nodes beside it follow within a frame).  None before the stream started."""
        if self.stream is None:
            return None
        with np.errstate(all="ignore"):
            pred = self.stream.bench.predicted_measurement(self.stream.state, self.last_inputs)
        return self._with_measurements(values, pred)

    def _with_measurements(self, values, y) -> np.ndarray:
        """A frame's values with its measurements replaced by y (its inputs kept)."""
        return np.concatenate([np.reshape(y, -1), np.asarray(values, np.float64).reshape(-1)[self.info.measurements:]])

    def predict(self, values) -> tuple[list[np.ndarray], np.ndarray]:
        """The frame without its measurements: the estimate carried by the model alone
        (`StreamingObserver.predict`, with the frame's inputs).  Returns (the estimates released,
        the frame's values with the measurements the model predicts at its end)."""
        _, w = self._split(values)
        frame, y_pred = self.stream.predict(w)
        self.state = frame[0].astype(np.float32)
        self.last_inputs = w
        self.frame += 1
        return [self.state], self._with_measurements(values, y_pred)

    def push(self, y: np.ndarray) -> list[np.ndarray]:
        y, w = self._split(y)
        self._ensure_stream(y)
        self.state = (self.stream.step(y) if w is None else self.stream.step(y, w))[0].astype(np.float32)
        self.last_inputs = w
        self.frame += 1
        return [self.state]

    @classmethod
    def push_batch(cls, observers: list, ys: list) -> list:
        """Plants whose streams stack (sim's `stack_key`: a shared parabolic benchmark, or arz
        instances that differ only in rho*) and share a step count step as one batch of sim's
        operators (`StreamingObserver.step_together`).  A plant whose step fails gets the
        exception in its place (the daemon restarts that plant alone)."""
        split = [o._split(y) for o, y in zip(observers, ys)]
        out: list = [_captured(o._ensure_stream, yw[0]) for o, yw in zip(observers, split)]
        idx = [i for i, e in enumerate(out) if e is None]  # the plants whose stream started
        if not idx:
            return out
        inputs = ([split[i][1] for i in idx],) if observers[0].info.input_names else ()
        frames = observers[0]._make.step_together([observers[i].stream for i in idx], [split[i][0] for i in idx], *inputs)
        for i, frame in zip(idx, frames):
            o = observers[i]
            if isinstance(frame, Exception):
                out[i] = frame
                continue
            o.state = frame.astype(np.float32)
            o.last_inputs = split[i][1]
            o.frame += 1
            out[i] = [o.state]
        return out


class NeuralGains(Classical):
    """The PDE observer with gains predicted by a gains model (`edge_runtime.core.gains`): the
    observer's structure, the gains approximated."""

    def __init__(self, info: ModelInfo, gains_runner):
        super().__init__(info)
        self.gains_runner = gains_runner

    def _gains(self, kw: dict, coeffs: np.ndarray):
        return "predict_ms", self.gains_runner.predict(coeffs[None])


def _stacked(arrays: list) -> np.ndarray:
    """np.stack, without its cost for the one-plant batch of a plant at its own pace."""
    return np.asarray(arrays[0])[None] if len(arrays) == 1 else np.stack(arrays)


def _captured(fn, *args):
    """fn(*args), or the exception it raised: one plant's failure stays that plant's."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - whatever a hostile stream makes sim or onnxruntime raise
        return e


def make_observer(info: ModelInfo, backend: str = "onnx", hop: int | None = None, runner: OnnxRunner | None = None,
                  threads: int = 1, gains_runner=None, anchor: bool = False):
    """One plant's observer; plants that share `runner` are stepped together."""
    if backend == "classical":
        return Classical(info)
    if backend == "neural-gains":
        return NeuralGains(info, gains_runner)
    runner = runner or OnnxRunner(info, threads=threads)
    if info.kind == "recurrent":
        return RecurrentOnnx(info, runner, anchor)
    return WindowOnnx(info, runner, hop)


def push_many(observers: list, ys: list) -> list[list[np.ndarray]]:
    """One measurement for each of several plants, in order.  Each observer class steps its
    own instances together (`push_batch`): recurrent ONNX plants share one batched call,
    which is what lets one daemon keep up with many plants.  An entry is the list of
    estimates a plant released, or the exception its own step raised."""
    groups: dict = {}
    for i, o in enumerate(observers):
        groups.setdefault(type(o), []).append(i)
    out: list = [None] * len(observers)
    for cls, idx in groups.items():
        for i, released in zip(idx, cls.push_batch([observers[i] for i in idx], [ys[i] for i in idx])):
            out[i] = released
    return out
