"""The time loop shared by all benchmarks: batched simulation and the streaming observer."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sim.base import Benchmark


class Trajectory(NamedTuple):
    u: np.ndarray  # [B, K+1, nx, S] plant frames
    u_hat: np.ndarray  # [B, K+1, nx, S] observer frames
    y: np.ndarray  # [B, K+1, M] measurements at the frames
    cfl_max: float | None  # largest CFL number seen on plant and observer (hyperbolic only)


def simulate(bench: Benchmark, u0: np.ndarray, u_hat0: np.ndarray, check_every: int | None = None) -> Trajectory:
    """Plant and observer together for B instances, frames in float64.

    u0, u_hat0: [B, nx, S].  The observer consumes the plant's measurement at every
    internal step.  Both states are checked (finite, CFL) every `check_every` internal
    steps, by default at every frame: an explicit scheme past its CFL limit grows by
    orders of magnitude within a few steps, so a frame-rate check still stops it long
    before it turns to NaN, at a twentieth of the cost of a per-step check.
    """
    check_every = check_every or bench.steps_per_frame
    cfl_max = None
    b = u0.shape[0]
    k_frames = bench.n_frames
    plant = bench.from_frame(u0)
    obs = bench.from_frame(u_hat0)
    u = np.empty((b, k_frames + 1, bench.nx, len(bench.state_names)))
    u_hat = np.empty_like(u)
    y = np.empty((b, k_frames + 1, len(bench.measurement_names)))
    u[:, 0], u_hat[:, 0] = bench.to_frame(plant), bench.to_frame(obs)
    y_now = bench.measure(plant)
    y[:, 0] = y_now
    n = 0
    for k in range(1, k_frames + 1):
        for _ in range(bench.steps_per_frame):
            plant = bench.plant_step(plant, n)
            y_next = bench.measure(plant)
            obs = bench.observer_step(obs, n, y_now, y_next)
            y_now = y_next
            n += 1
            if n % check_every == 0:
                for cfl in (bench.check_state(plant, n, "plant"), bench.check_state(obs, n, "observer")):
                    if cfl is not None:
                        cfl_max = cfl if cfl_max is None else max(cfl_max, cfl)
        u[:, k], u_hat[:, k], y[:, k] = bench.to_frame(plant), bench.to_frame(obs), y_now
    return Trajectory(u, u_hat, y, cfl_max)


class StreamingObserver:
    """The classical observer one frame at a time: `step(y_next)` -> estimate at the next frame.

    It runs the benchmark's own `observer_step`; between frames the measurement is
    interpolated linearly (exact when the benchmark takes one internal step per frame).
    Without `y0` the first frame's measurement is held back to t = 0.

    Past the benchmark's horizon (`n_frames`, the length of its datasets) the observer goes
    on with the gains the benchmark gives for later times: constant where they do not
    depend on t (rd-exp, arz); rd-pt's prescribed-time gain is held at its value at
    `freeze * T` (its convergence in prescribed time is over by then; from there on it is
    an exponential observer with that gain).  Memory stays bounded: every step past the
    freeze shares one cached propagator (`gain_step_key`).
    """

    def __init__(self, bench: Benchmark, u_hat0: np.ndarray, y0: np.ndarray | None = None):
        self.bench = bench
        self.state = bench.from_frame(np.asarray(u_hat0, dtype=np.float64))
        self.y_prev = None if y0 is None else np.asarray(y0, dtype=np.float64)
        self.n = 0  # internal step counter: the observer's time is n * dt

    @property
    def frame_index(self) -> int:
        return self.n // self.bench.steps_per_frame

    def step(self, y_next: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
        """`w` [B, P]: an actuated benchmark's input, held since the last frame (None: U = 0)."""
        y_next = np.asarray(y_next, dtype=np.float64)
        y_prev = y_next if self.y_prev is None else self.y_prev
        m = self.bench.steps_per_frame
        whole = None if w is not None else self.bench.observer_frame(self.state, self.n, y_prev, y_next)
        if whole is not None:  # the benchmark composed the frame's steps into one
            self.state, self.n = whole, self.n + m
        else:
            for j in range(m):
                y_a = y_prev + (y_next - y_prev) * (j / m)
                y_b = y_prev + (y_next - y_prev) * ((j + 1) / m)
                extra = () if w is None else (w,)  # only actuated benchmarks take an input
                self.state = self.bench.observer_step(self.state, self.n, y_a, y_b, *extra)
                self.n += 1
        self.bench.check_state(self.state, self.n, "observer")
        self.y_prev = y_next
        # a Dirichlet input is the estimate's boundary value (the closed-loop labels' layout)
        return self.bench.to_frame(self.state) if w is None else self.bench.frame_with_input(self.state, w)

    def predict(self, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One frame of the model alone (`Benchmark.model_step`, no output injection): the
        estimate carried over a frame whose measurement is not taken.  Returns (the frame, the
        measurement predicted at its end, which the next frame's interpolation starts from)."""
        state, n = self.state, self.n
        for _ in range(self.bench.steps_per_frame):
            state = self.bench.model_step(state, n, w)
            n += 1
        self.bench.check_state(state, n, "observer")  # raises before anything changed
        self.state, self.n = state, n
        self.y_prev = self.bench.predicted_measurement(state, w)
        frame = self.bench.to_frame(state) if w is None else self.bench.frame_with_input(state, w)
        return frame, self.y_prev

    @classmethod
    def step_together(cls, streams: list["StreamingObserver"], ys: list, ws: list | None = None) -> list:
        """`step` for many single-instance streams: those whose benchmarks stack (equal
        `stack_key`) and that share an internal step count run as one batch of the
        benchmark's operators, the others alone.  Returns each stream's next frame [nx, S],
        or the exception its step raised (a batch that fails is re-run stream by stream, so
        one diverging instance fails alone and the others' states are untouched).  `ws`: each
        stream's held input [P] (actuated benchmarks; None: U = 0)."""
        groups: dict = {}
        for i, st in enumerate(streams):
            groups.setdefault((st.bench.stack_key(), st.n, st.y_prev is None), []).append(i)
        out: list = [None] * len(streams)
        for idx in groups.values():
            group = [streams[i] for i in idx]
            if len(idx) > 1:
                try:
                    frames = cls._step_stacked(group, [ys[i] for i in idx], None if ws is None else [ws[i] for i in idx])
                    for i, frame in zip(idx, frames):
                        out[i] = frame
                    continue
                except (FloatingPointError, ValueError, ArithmeticError):
                    pass
            for i, st in zip(idx, group):
                try:
                    w = None if ws is None else np.asarray(ws[i], dtype=np.float64).reshape(1, -1)
                    out[i] = st.step(np.asarray(ys[i], dtype=np.float64).reshape(1, -1), *(() if w is None else (w,)))[0]
                except (FloatingPointError, ValueError, ArithmeticError) as e:
                    out[i] = e
        return out

    @classmethod
    def _step_stacked(cls, group: list["StreamingObserver"], ys: list, ws: list | None = None) -> np.ndarray:
        bench = type(group[0].bench).stacked([st.bench for st in group])
        batch = cls.__new__(cls)  # one stream over the group's instances
        batch.bench, batch.n = bench, group[0].n
        batch.state = bench.stack_states([st.state for st in group])
        batch.y_prev = None if group[0].y_prev is None else np.concatenate([st.y_prev for st in group])
        w = None if ws is None else np.stack([np.asarray(v, dtype=np.float64).reshape(-1) for v in ws])
        frames = batch.step(np.stack([np.asarray(y, dtype=np.float64).reshape(-1) for y in ys]), *(() if w is None else (w,)))
        for j, st in enumerate(group):
            st.state, st.y_prev, st.n = bench.instance_state(batch.state, j), batch.y_prev[j:j + 1], batch.n
        return frames


def observe(bench: Benchmark, y: np.ndarray, u_hat0: np.ndarray | None = None,
            inputs: np.ndarray | None = None) -> np.ndarray:
    """The PDE observer over measured frames only (labels for field data, and what a sensor
    delivered: `sim.sensors`): y [N, K+1, M] -> u_hat [N, K+1, nx, S].  Instance i's observer
    is `bench.observer_for` its first frame, started at that observer's default initial estimate
    (or u_hat0[i]) with y[i, 0] as the measurement at t = 0.  Between frames the measurement is
    interpolated linearly: equal to `simulate` where the benchmark takes one internal step per
    frame, otherwise off by what the plant's measurement does inside a frame (measured in
    tests/test_recording.py).  A frame of NaN was lost: it is carried on the model alone
    (`StreamingObserver.predict`); frame 0 must be there.  `inputs` [N, K+1, P]: an actuated
    plant's input held over [t_{k-1}, t_k)."""
    y = np.asarray(y, dtype=np.float64)
    if np.isnan(y[:, 0]).any():
        raise ValueError("frame 0 was lost: the observer has no start")
    out = np.empty((y.shape[0], y.shape[1], bench.nx, len(bench.state_names)))
    for i in range(y.shape[0]):
        observer = bench.observer_for(y[i, :1])
        start = observer.default_initial_estimate(1) if u_hat0 is None else np.asarray(u_hat0[i:i + 1], np.float64)
        stream = StreamingObserver(observer, start, y0=y[i, :1])
        out[i, 0] = stream.bench.to_frame(stream.state)[0]
        for k in range(1, y.shape[1]):
            w = () if inputs is None else (np.asarray(inputs[i, k:k + 1], np.float64),)
            out[i, k] = stream.predict(*w)[0][0] if np.isnan(y[i, k]).any() else stream.step(y[i, k:k + 1], *w)[0]
    return out
