"""Observer-based boundary control of the parabolic benchmarks, simulated (issue 21).

The plant is the benchmark's own discretisation with its boundary input U (`input_matrix`,
`input_feedthrough`: rd-exp Neumann u_x(1) = U, rd-pt Dirichlet u(1) = U); the controller is
the backstepping state feedback U = row . u (`control_row`, kernels from `sim.kernels`) applied
to one of four states:

- `state`: the true plant state (the design's ideal);
- `pde`: the PDE observer's estimate, which is given the applied U;
- `neural`: a neural observer's estimate (any object with `reset(n)` and
  `step(y [B, M], w [B, P]) -> frames [B, nx, S]`; the ONNX runner is the runtime's);
- `open`: U = 0.

Sampling, as an edge loop does it: frame k is measured at t_k = k h (the input held over the
previous interval, which a Dirichlet input's flux measurement sees), the estimate at t_k
gives U_k, saturated at `u_max`, which is applied over [t_{k+d}, t_{k+d+1}) for a delay of d
frames (zero-order hold; d = 0: at once).  Observers see the frames only (between frames the
measurement is interpolated linearly and U is held, as the runtime's classical observer does).

Disturbances (unmodelled: the observer and the controller keep the nominal design):
- `source`: an additive in-domain source f(x, t) = 0.1 |lam|_max max|u0| sin(pi x) sin(2 pi t / T)
  (T: the benchmark's horizon) in the plant;
- `mismatch`: the plant's lam is (1 + delta) lam, delta = +0.2 on even instances and -0.2 on odd.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.base import ParabolicBenchmark
from sim.kernels import trapezoid_weights
from sim.linear import LinearPropagator
from sim.simulate import StreamingObserver

FEEDBACKS = ("state", "pde", "neural", "open")
DISTURBANCES = ("none", "source", "mismatch")
MISMATCH = 0.2
DIVERGED = 1e12  # growth of the state norm over its initial value that counts as divergence
SOURCE_SCALE = 0.1


@dataclass
class LoopResult:
    t: np.ndarray  # [K+1] frame times
    norms: np.ndarray  # [B, K+1] L2 norm of the plant state over x (trapezoid rule)
    inputs: np.ndarray  # [B, K+1] U applied over [t_k, t_{k+1}) (the last: what would follow)
    u: np.ndarray  # [B, K+1, nx] plant frames
    estimates: np.ndarray | None  # [B, K+1, nx] the estimates the feedback used (None: state/open)
    horizon_T: float  # the benchmark's own horizon: the decay rate is fitted after it
    diverged_at: np.ndarray  # [B] the frame at which the state had grown DIVERGED-fold (-1: never)
    pde_estimates: np.ndarray | None = None  # [B, K+1, nx] the PDE observer's (feedback pde, or observe)
    y: np.ndarray | None = None  # [B, K+1, M] the measurements of the frames

    def summary(self) -> list[dict]:
        """Per instance: norm_ratio ||u(t_end)|| / ||u(0)||, decay_rate -d/dt log ||u|| fitted
        (least squares) after the first T, effort int U^2 dt."""
        h = self.t[1] - self.t[0]
        out = []
        for b in range(len(self.norms)):
            last = len(self.t) - 1 if self.diverged_at[b] < 0 else int(self.diverged_at[b])
            fit = (self.t >= self.horizon_T) & (np.arange(len(self.t)) <= last)
            if fit.sum() < 2:  # diverged inside the first T: fit what there is
                fit = np.arange(len(self.t)) <= last
            logn = np.log(np.maximum(self.norms[b], 1e-300))
            slope = np.polyfit(self.t[fit], logn[fit], 1)[0]
            out.append({"norm_ratio": float(self.norms[b, last] / self.norms[b, 0]), "decay_rate": float(-slope),
                        "effort": float(np.sum(self.inputs[b, :last] ** 2) * h),
                        "diverged_at_s": None if self.diverged_at[b] < 0 else float(self.t[last])})
        return out


def actuated_plant(cls, seed: int | None = None, dataset=None, instance: int = 0, disturbance: str = "none"):
    """`Benchmark.loop_plant`'s default: the benchmark's design instance in `ActuatedPlant`, its
    state from the dataset's instance or drawn from the paper's family with `seed`."""
    if dataset is not None and dataset.benchmark != cls.name:
        raise ValueError(f"holds {dataset.benchmark} data, not {cls.name}")
    bench = cls("design")
    u0 = dataset.u[instance, 0] if dataset is not None else \
        bench.sample_initial_state(np.random.default_rng(seed or 0), 1, "paper")[0]
    return ActuatedPlant(bench, np.asarray(u0, np.float64).reshape(1, bench.nx, len(bench.state_names)), disturbance)


def l2_norms(x: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """[...] the L2 norm over x of frames [..., nx] (trapezoid rule)."""
    return np.sqrt(frames**2 @ trapezoid_weights(x))


class ActuatedPlant:
    """B true plants with their boundary input, one frame at a time (the closed-loop simulation
    and the `edge-observer plant` node share it): `frame(held)` and `measure(held)` at the
    current frame (`held`: the input applied over the last interval [B, P]), `step(held)` over
    the next interval with `held` applied (zero-order hold), `zero(mask)` stops instances."""

    input_in_frame = True  # a measurement frame carries the input held over the last interval
    coeffs = None  # no coefficients to publish (a metered road's are its constants)

    def __init__(self, bench: ParabolicBenchmark, u0: np.ndarray, disturbance: str = "none"):
        if disturbance not in DISTURBANCES:
            raise ValueError(f"unknown disturbance {disturbance!r} (choose from {', '.join(DISTURBANCES)})")
        if not bench.input_names:
            raise ValueError(f"{bench.name} has no actuated input")
        self.bench, nb = bench, u0.shape[0]
        a, e = bench.plant_operator(), bench.input_matrix()
        self.c, self.d = bench.measurement_row(), bench.input_feedthrough()
        lam_unknown = bench.reaction()[bench.unknown]
        src = np.sin(np.pi * bench.x[bench.unknown])[:, None]
        deltas = np.where(np.arange(nb) % 2 == 0, MISMATCH, -MISMATCH) if disturbance == "mismatch" else np.zeros(nb)
        # one propagator per mismatch factor; the source enters as a second, known input column
        self.groups = [(np.nonzero(deltas == v)[0], LinearPropagator(a + v * np.diag(lam_unknown), self.c, None,
                                                                     bench.dt, False, inputs=np.hstack([e, src])))
                       for v in np.unique(deltas)]
        self.src_amp = (SOURCE_SCALE * np.abs(bench.reaction()).max() * np.abs(u0).max(axis=(1, 2))
                        if disturbance == "source" else np.zeros(nb))
        self.x = bench.from_frame(u0)
        self.n = 0  # internal steps taken
        self.inputs = len(bench.input_names)  # values in a `u` frame
        self.safe_input = bench.safe_input().reshape(1, self.inputs)  # what the node holds without a fresh U

    def frame(self, held: np.ndarray) -> np.ndarray:
        """[B, nx] the plant's frame now."""
        return self.bench.frame_with_input(self.x, held)[:, :, 0]

    def measure(self, held: np.ndarray) -> np.ndarray:
        """[B] y now (with the input of the last interval: a Dirichlet input's flux sees it)."""
        return self.x @ self.c + held @ self.d

    def step(self, held: np.ndarray) -> None:
        """One frame interval with `held` applied throughout."""
        for _ in range(self.bench.steps_per_frame):
            self.substep(held)

    def substep(self, held: np.ndarray) -> None:
        """One internal step (a real-time plant takes the input it has at each)."""
        b = self.bench
        s = self.src_amp * np.sin(2 * np.pi * (self.n + 0.5) * b.dt / bench_horizon(b))
        w = np.hstack([held, s[:, None]])
        x = self.x.copy()
        for idx, prop in self.groups:
            x[idx] = prop.step(self.x[idx], self.n, b.theta(self.n), w=w[idx])
        self.x = x
        self.n += 1

    def norm(self, held: np.ndarray) -> np.ndarray:
        """[B] the L2 norm of the plant state over x now."""
        return l2_norms(self.bench.x, self.frame(held))

    def zero(self, mask: np.ndarray) -> None:
        self.x[mask] = 0.0


def simulate_loop(bench: ParabolicBenchmark, u0: np.ndarray, feedback: str, frames: int, delay: int = 0,
                  u_max: float | None = None, disturbance: str = "none", neural=None,
                  damping: float | None = None, excitation: np.ndarray | None = None,
                  observe: bool = False, sensor=None) -> LoopResult:
    """B closed loops from the initial states u0 [B, nx, 1] for `frames` frames (module
    docstring).  `excitation` [B, frames + 1]: added to each U_k before the saturation (the
    datasets' probing input); `observe`: run the PDE observer (and keep its estimates) whatever
    the feedback (the datasets' labels).  `sensor(y [B], k) -> [B]`: what the observers are
    delivered of frame k's measurement (`sim.sensors.LiveSensor`; NaN: lost, the PDE observer
    carries it on its model, a neural one is given the last delivered value)."""
    if feedback not in FEEDBACKS:
        raise ValueError(f"unknown feedback {feedback!r} (choose from {', '.join(FEEDBACKS)})")
    if feedback == "neural" and neural is None:
        raise ValueError("the neural feedback needs a neural observer (a model with the input u)")
    if delay < 0 or frames < 1 or (u_max is not None and not u_max > 0):
        raise ValueError("delay must be >= 0, frames >= 1 and u_max > 0")
    nb = u0.shape[0]
    plant = ActuatedPlant(bench, u0, disturbance)
    row = bench.control_row(damping)
    initial = bench.default_initial_estimate(nb)
    if neural is not None:
        neural.reset(nb)
    n_in = len(bench.input_names)
    pending = [np.zeros((nb, n_in)) for _ in range(delay)]  # U computed, not yet applied
    held = np.zeros((nb, n_in))  # the input applied over the last interval
    t = np.arange(frames + 1) * bench.h
    u_frames = np.empty((nb, frames + 1, bench.nx))
    run_pde = feedback == "pde" or observe
    est = np.empty((nb, frames + 1, bench.nx)) if feedback in ("pde", "neural") else None
    pde_est = np.empty((nb, frames + 1, bench.nx)) if run_pde else None
    applied = np.zeros((nb, frames + 1))
    norms = np.empty((nb, frames + 1))
    measured = np.empty((nb, frames + 1, len(bench.measurement_names)))
    stream = None  # the PDE observer (sim's streaming form: frames only, y interpolated, U held)
    norm0 = l2_norms(bench.x, u0[:, :, 0])
    diverged_at = np.full(nb, -1)
    for k in range(frames + 1):
        u_frames[:, k] = plant.frame(held)
        norms[:, k] = l2_norms(bench.x, u_frames[:, k])
        # an instance whose state grew DIVERGED-fold has diverged: it stops at this frame
        # (zeroed from here on, so that the others go on in finite numbers)
        grown = (norms[:, k] > DIVERGED * norm0) & (diverged_at < 0)
        diverged_at[grown] = k
        if grown.any():
            gone = diverged_at >= 0
            plant.zero(gone)
            held[gone] = 0.0
            if stream is not None:
                stream.state[gone] = 0.0
            for p in pending:
                p[gone] = 0.0
        y = plant.measure(held)  # frame k: measured at t_k, with the input of the last interval
        if sensor is not None:
            y = sensor(y, k)
            lost = np.isnan(y)
            y_kept = y if k == 0 else np.where(lost, measured[:, k - 1, 0], y)
        measured[:, k, 0] = y if sensor is None else y_kept
        if run_pde:
            if k == 0:
                stream = StreamingObserver(bench, initial, y0=y[:, None])
                pde_est[:, 0] = bench.frame_with_input(stream.state, held)[:, :, 0]
            elif sensor is not None and lost.any():  # from t_{k-1} to t_k, the lost ones on the model alone
                before = (stream.state.copy(), stream.n, stream.y_prev.copy())
                predicted = stream.predict(held)[0][:, :, 0]
                on_model = (stream.state, stream.y_prev)
                stream.state, stream.n, stream.y_prev = before
                stepped = stream.step(np.where(lost, 0.0, y)[:, None], held)[:, :, 0]
                pde_est[:, k] = np.where(lost[:, None], predicted, stepped)
                stream.state = np.where(lost[:, None], on_model[0], stream.state)
                stream.y_prev = np.where(lost[:, None], on_model[1], stream.y_prev)
            else:  # from t_{k-1} to t_k
                pde_est[:, k] = stream.step(y[:, None], held)[:, :, 0]
        if feedback == "pde":
            est[:, k] = pde_est[:, k]
        elif feedback == "neural":
            est[:, k] = (initial if k == 0 else neural.step(measured[:, k], held))[:, :, 0]
        source = u_frames[:, k] if feedback == "state" else est[:, k] if est is not None else None
        u_k = np.zeros((nb, n_in)) if source is None else np.nan_to_num(source @ row, nan=0.0)[:, None]
        if excitation is not None:
            u_k = u_k + excitation[:, k:k + 1]
        if u_max is not None:
            u_k = np.clip(u_k, -u_max, u_max)
        pending.append(u_k)
        held = pending.pop(0)  # applied over [t_k, t_{k+1})
        applied[:, k] = held[:, 0]
        if k == frames:
            break
        plant.step(held)
    for b in np.nonzero(diverged_at >= 0)[0]:
        norms[b, diverged_at[b] + 1:] = np.nan
        applied[b, diverged_at[b]:] = np.nan
    return LoopResult(t, norms, applied, u_frames, est, bench_horizon(bench), diverged_at, pde_est, measured)


def bench_horizon(bench) -> float:
    return bench.n_frames * bench.h
