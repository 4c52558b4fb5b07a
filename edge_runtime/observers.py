"""Per-plant observers for the runtime, one small class each, all with the same face:

    push(y) -> list of estimates [nx, S] for the next frames (possibly none yet)
    reset(u_hat0=None)      start again from u_hat0 (default: the model's initial estimate)

`RecurrentOnnx` advances one frame per measurement; `WindowOnnx` collects W measurements,
runs the feed-forward model from the estimate at the window's start and releases `hop`
frames; `Classical` runs `sim`'s streaming PDE observer.  Time-varying models get the
time of their input frame since the plant's start (or its last reset).
"""
from __future__ import annotations

import numpy as np

from edge_runtime.model import ModelInfo


def make_session(path, threads: int = 1):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


class _Base:
    def __init__(self, info: ModelInfo):
        self.info = info
        self.frame = 0  # index of the newest estimate released
        self.state = info.initial_estimate()

    def reset(self, u_hat0: np.ndarray | None = None) -> None:
        state = self.info.initial_estimate() if u_hat0 is None else np.asarray(u_hat0, dtype=np.float32)
        if state.shape != (self.info.nx, self.info.states):
            raise ValueError(f"reset state has shape {state.shape}, the model wants {(self.info.nx, self.info.states)}")
        self.state, self.frame = state.copy(), 0

    def resync(self, state: np.ndarray) -> None:
        """Continue from `state` (run-time assurance: the classical estimate), keeping the
        clock: the next estimate follows the frame `state` belongs to."""
        self.state = np.asarray(state, dtype=np.float32).reshape(self.info.nx, self.info.states).copy()


class RecurrentOnnx(_Base):
    def __init__(self, info: ModelInfo, session):
        super().__init__(info)
        self.session = session

    def push(self, y: np.ndarray) -> list[np.ndarray]:
        feed = {"u_hat": self.state[None], "y": np.asarray(y, dtype=np.float32)[None]}
        if self.info.time_varying:
            feed["t"] = np.array([self.frame * self.info.h], dtype=np.float32)
        self.state = self.session.run(None, feed)[0][0]
        self.frame += 1
        return [self.state]


class WindowOnnx(_Base):
    def __init__(self, info: ModelInfo, session, hop: int | None = None):
        super().__init__(info)
        self.session = session
        self.hop = hop or info.window
        if not 1 <= self.hop <= info.window:
            raise ValueError(f"--hop must be in 1..{info.window} for this model, got {self.hop}")
        self.pending: list[np.ndarray] = []

    def reset(self, u_hat0=None) -> None:
        super().reset(u_hat0)
        self.pending = []

    def push(self, y: np.ndarray) -> list[np.ndarray]:
        self.pending.append(np.asarray(y, dtype=np.float32))
        if len(self.pending) < self.info.window:
            return []
        feed = {"u_hat0": self.state[None], "y": np.stack(self.pending)[None]}
        if self.info.time_varying:
            feed["t"] = np.array([self.frame * self.info.h], dtype=np.float32)
        out = self.session.run(None, feed)[0][0]  # [W, nx, S]
        released = [out[i] for i in range(self.hop)]
        self.state = out[self.hop - 1]
        self.pending = self.pending[self.hop:]
        self.frame += self.hop
        return released


class Classical(_Base):
    """The PDE observer itself (sim's streaming form), as a backend without a neural model."""

    def __init__(self, info: ModelInfo):
        from sim import make_benchmark
        from sim.simulate import StreamingObserver

        super().__init__(info)
        self.bench = make_benchmark(info.benchmark, info.meta["variant"])
        self._make = StreamingObserver
        self.reset()

    def reset(self, u_hat0=None) -> None:
        super().reset(u_hat0)
        self.stream = self._make(self.bench, self.state[None].astype(np.float64))

    def push(self, y: np.ndarray) -> list[np.ndarray]:
        self.state = self.stream.step(np.asarray(y, dtype=np.float64)[None])[0].astype(np.float32)
        self.frame += 1
        return [self.state]


def make_observer(info: ModelInfo, backend: str = "onnx", hop: int | None = None, session=None, threads: int = 1):
    if backend == "classical":
        return Classical(info)
    session = session or info.session or make_session(info.path, threads)
    if info.kind == "recurrent":
        return RecurrentOnnx(info, session)
    return WindowOnnx(info, session, hop)


def push_many(observers: list, ys: list) -> list[list[np.ndarray]]:
    """One measurement for each of several plants.  Recurrent ONNX observers that share a
    session run as one batch (the model's batch axis), which is what lets one daemon keep
    up with many plants; everything else steps one by one."""
    if len(observers) > 1 and all(type(o) is RecurrentOnnx for o in observers) and \
            len({id(o.session) for o in observers}) == 1:
        info = observers[0].info
        feed = {"u_hat": np.stack([o.state for o in observers]), "y": np.stack(ys).astype(np.float32)}
        if info.time_varying:
            feed["t"] = np.array([o.frame * info.h for o in observers], dtype=np.float32)
        out = observers[0].session.run(None, feed)[0]
        for o, state in zip(observers, out):
            o.state, o.frame = state, o.frame + 1
        return [[state] for state in out]
    return [o.push(y) for o, y in zip(observers, ys)]
